"""The sweep scenarios, one plain registry: ``recover``, ``step``, ``figure8``.

A :class:`Scenario` is a frozen dataclass (a static jit argument): duration, reference, how the
episode starts, which states count as a crash, and what counts as success.
"""

from __future__ import annotations

import dataclasses

from jaxfly.dynamics.termination import CrashLimits
from jaxfly.sim.initial_state import L2F_INIT, InitialStateDistribution
from jaxfly.sim.references import Hold, Lissajous, Step

SUCCESS_METRICS = ("final", "track")


@dataclasses.dataclass(frozen=True)
class Scenario:
    """One evaluation task.

    Attributes:
        name: Registry key.
        description: One line for reports.
        duration_s: Episode length [s].
        reference: Time -> setpoint (:mod:`jaxfly.sim.references`).
        initial: Random initial-state distribution around the reference's start, or ``None`` to
            start level and at rest at the reference's start with the motors at hover.
        limits: Crash predicates (:mod:`jaxfly.dynamics.termination`); a NaN state always crashes.
        success_metric: ``"final"`` (position error at the end) or ``"track"`` (mean tracking
            error from ``track_from_s`` on).
        success_radius_m: Success if not crashed and the metric is below this [m].
        track_from_s: Start of the window the tracking error is averaged over [s].
    """

    name: str
    description: str
    duration_s: float
    reference: Hold | Step | Lissajous
    initial: InitialStateDistribution | None
    limits: CrashLimits
    success_metric: str = "final"
    success_radius_m: float = 0.2
    track_from_s: float = 0.0

    def __post_init__(self) -> None:
        if self.success_metric not in SUCCESS_METRICS:
            raise ValueError(f"success_metric must be one of {SUCCESS_METRICS}")
        if not 0.0 <= self.track_from_s < self.duration_s:
            raise ValueError("track_from_s must lie inside the episode")

    def n_steps(self, control_rate_hz: int) -> int:
        """Number of control steps at ``control_rate_hz``."""
        return int(round(self.duration_s * control_rate_hz))


RECOVER = Scenario(
    name="recover",
    description=(
        "recover and hover at the origin from l2f's random initial states (<= 0.5 m, "
        "90 deg, 1 m/s, 1 rad/s); success: within 0.2 m and not crashed after 5 s"
    ),
    duration_s=5.0,
    reference=Hold((0.0, 0.0, 0.0)),
    initial=L2F_INIT,
    # l2f has no floor; a drone that leaves a 4 m cube or spins faster than l2f's 35 rad/s
    # termination threshold is lost.
    limits=CrashLimits(max_angular_speed=35.0, bounds_half_extent=(2.0, 2.0, 2.0)),
)

STEP = Scenario(
    name="step",
    description=(
        "hover at (0, 0, 1) m, setpoint step to (1, 1, 1.5) m at t = 1 s; success: within "
        "0.2 m and not crashed after 6 s (floor at z = 0)"
    ),
    duration_s=6.0,
    reference=Step(start=(0.0, 0.0, 1.0), end=(1.0, 1.0, 1.5), t_step=1.0),
    initial=None,
    limits=CrashLimits(
        floor_z=0.0,
        max_angular_speed=35.0,
        bounds_half_extent=(3.0, 3.0, 3.0),
        bounds_center=(0.5, 0.5, 1.25),
    ),
)

FIGURE8 = Scenario(
    name="figure8",
    description=(
        "figure eight (2 m x 1 m, 6 s period) at 1 m height with velocity feedforward, "
        "2 s ramp; success: not crashed and mean tracking error from t = 3 s below 0.2 m"
    ),
    duration_s=12.0,
    reference=Lissajous(
        center=(0.0, 0.0, 1.0),
        amplitude=(1.0, 0.5, 0.0),
        harmonics=(1.0, 2.0, 0.0),
        period_s=6.0,
        ramp_s=2.0,
    ),
    initial=None,
    limits=CrashLimits(
        floor_z=0.0,
        max_angular_speed=35.0,
        bounds_half_extent=(3.0, 3.0, 2.0),
        bounds_center=(0.0, 0.0, 1.0),
    ),
    success_metric="track",
    track_from_s=3.0,
)

SCENARIOS: dict[str, Scenario] = {s.name: s for s in (RECOVER, STEP, FIGURE8)}


def get_scenario(name: str) -> Scenario:
    """Returns the named scenario.

    Raises:
        ValueError: For an unknown name, listing the known ones.
    """
    if name not in SCENARIOS:
        raise ValueError(f"unknown scenario {name!r}; choose one of: {', '.join(SCENARIOS)}")
    return SCENARIOS[name]
