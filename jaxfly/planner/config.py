"""Planner configuration and status codes (defaults: EGO-Planner's launch files)."""

from __future__ import annotations

import dataclasses
import enum
from typing import ClassVar

from jaxfly.planner.lbfgs import LbfgsConfig
from jaxfly.planner.numerics import banded


class Status(enum.IntEnum):
    """Outcome of one plan.

    OK: collision-free over the checked span and within the limits after reallocation.
    GOAL_IN_OBSTACLE: the target lies in the inflated map, outside it, or beyond ground/ceiling.
    INFEASIBLE: no plan can exist from this request: start within 0.2 m of the target (EGO's
        "close to goal"), the start already in collision (EGO's "first 3 control points in
        obstacles"), non-finite input, or limits still violated after time reallocation.
    FAILED: the optimiser ran out of rebounds/restarts, the end of the trajectory stayed in an
        obstacle, or the refined trajectory collides.
    """

    OK = 0
    GOAL_IN_OBSTACLE = 1
    INFEASIBLE = 2
    FAILED = 3


class InitMode(enum.IntEnum):
    """How the initial control points are built (EGO ``reboundReplan``'s three paths)."""

    POLYNOMIAL = 0
    RANDOM_POLYNOMIAL = 1
    PREVIOUS = 2


# EGO-Planner's constants (in its code, not its launch files): fixed here, not settings.
ENOUGH_INTERVAL = 2  # segment debouncing, in samples (``ENOUGH_INTERVAL``)
MIN_DISTANCE_M = 0.2  # start-target distance below which planning is refused ("close to goal")
MIN_WAYPOINTS = 7  # least waypoints of the initial path
MAX_DT_HALVINGS = 8  # cap on the "step too long, divide dt by 1.5" loop
REBOUND_SMOOTHNESS = 0.1  # per-point smoothness below which new obstacles are checked
REBOUND_MIN_EVALUATIONS = 3  # evaluations after which new obstacles are checked (EGO: > 3)


@dataclasses.dataclass(frozen=True)
class EgoParameters:
    """EGO-Planner's parameters, as its launch files name and set them.

    Attributes:
        ctrl_pt_dist: Target spacing of control points [m] (``control_points_distance``).
        max_vel: Per-axis velocity limit [m/s].
        max_acc: Per-axis acceleration limit [m/s^2].
        feasibility_tolerance: Slack of the feasibility check (5 %).
        planning_horizon: Local-target distance [m] (also bounds the PREVIOUS initial path).
        lambda_smooth: Weight of the jerk term.
        lambda_collision: Initial weight of the collision term (doubled on each restart).
        lambda_feasibility: Weight of the feasibility term.
        lambda_fitness: Weight of the fitting term (refinement).
        clearance: EGO's ``dist0``, the collision-cost margin [m].
        check_fraction: Fraction of the trajectory checked for collisions (EGO: 2/3).
        max_rebounds: Rebound cap (EGO's ``rebound_times <= 20``).
        max_restarts: Restart cap (EGO's ``MAX_RESART_NUMS_SET``).
    """

    ctrl_pt_dist: float = 0.4
    max_vel: float = 2.0
    max_acc: float = 3.0
    feasibility_tolerance: float = 0.05
    planning_horizon: float = 7.5
    lambda_smooth: float = 1.0
    lambda_collision: float = 0.5
    lambda_feasibility: float = 0.1
    lambda_fitness: float = 1.0
    clearance: float = 0.5
    check_fraction: float = 2.0 / 3.0
    max_rebounds: int = 20
    max_restarts: int = 3

    def validate(self) -> EgoParameters:
        """Raises ValueError on a limit, spacing or margin the planner cannot use."""
        if not 0.0 < self.check_fraction <= 1.0:
            raise ValueError(f"check_fraction must be in (0, 1], got {self.check_fraction}")
        if min(self.max_vel, self.max_acc, self.ctrl_pt_dist, self.clearance) <= 0.0:
            raise ValueError("max_vel, max_acc, ctrl_pt_dist and clearance must be positive")
        if self.max_rebounds < 0 or self.max_restarts < 0:
            raise ValueError("max_rebounds and max_restarts must be >= 0")
        return self


@dataclasses.dataclass(frozen=True)
class Capacities:
    """The fixed shapes a plan works in (jit needs them; padded entries are masked).

    Attributes:
        control_points: Control-point capacity N.
        pairs_per_point: {p, v} pair slots per control point (oldest overwritten when full).
        max_segments: Colliding segments handled per detection round.
        search_window: Guide-path window in search cells (x, y, z), centred on the segment.
        search_steps: Wavefront step cap (also the guide-path length cap).
        samples_per_interval: Polyline samples per control-point interval in segment detection.
        march_steps: Steps when marching from the guide path back to a control point.
        check_samples: Samples of the final collision check over the checked span.
    """

    control_points: int = 32
    pairs_per_point: int = 4
    max_segments: int = 4
    search_window: tuple[int, int, int] = (32, 32, 16)
    search_steps: int = 64
    samples_per_interval: int = 12
    march_steps: int = 80
    check_samples: int = 192

    def validate(self) -> Capacities:
        """Raises ValueError on shapes a plan cannot be held in."""
        if self.control_points < 10:
            raise ValueError(f"control_points must be >= 10, got {self.control_points}")
        if self.pairs_per_point < 1 or self.max_segments < 1:
            raise ValueError("pairs_per_point and max_segments must be >= 1")
        if min(self.search_window) < 3:
            raise ValueError(f"the search window must be >= 3 cells, got {self.search_window}")
        if self.search_window[2] > 32:
            raise ValueError(f"search_window z must be <= 32 cells, got {self.search_window[2]}")
        if min(self.search_steps, self.samples_per_interval, self.march_steps) < 1:
            raise ValueError("search_steps, samples_per_interval and march_steps must be >= 1")
        if self.check_samples < 1:
            raise ValueError(f"check_samples must be >= 1, got {self.check_samples}")
        return self


@dataclasses.dataclass(frozen=True)
class SolverOptions:
    """How the optimisation runs: EGO's L-BFGS settings and where jaxfly departs from EGO.

    Attributes:
        rebound: L-BFGS settings of the rebound stage.
        refine: L-BFGS settings of the refinement (only its g_epsilon differs; one solver runs
            both stages).
        gradient_scale: Convergence is ``|g| < g_epsilon * gradient_scale``. LBFGS-Lite uses
            ``max(1, |x|)`` with x the control points in world coordinates, so the tolerance
            depends on where the origin is; in EGO's simulator (start at x = -18 in a 40 m map)
            ``|x|`` is about 50-90. A fixed 50 keeps that tolerance and makes plans independent
            of the origin; None restores the C++ rule exactly.
        max_refines: Time reallocations + refinements before a plan is INFEASIBLE (EGO runs
            one and flies whatever it gives; more rounds bring short hops within the limits).
        rebound_newton_steps: Newton steps on a rebound round's objective before its L-BFGS
            run (:mod:`jaxfly.planner.newton`): the objective is convex, so the run starts at
            (nearly) its minimiser and usually stops at its first evaluation (300 mid forests:
            mean evaluations per plan 239 -> ~25, ``docs/planner.md``). 0 is EGO's start, where
            the previous round stopped.
        refine_newton_steps: The same for a refinement round (a convex piecewise quadratic;
            300 mid forests: mean evaluations per plan 321 -> 239). 0 is EGO's start, the
            refitted curve.
        newton_solve: The Newton step's linear solve (``banded.SOLVES``): ``"banded"``, a loop
            over the unknowns that suits a CPU; ``"dense"``, a batched Cholesky factorisation,
            a few kernels where a GPU pays per kernel; ``"auto"`` picks banded on a CPU and
            dense elsewhere.
        rebound_keeps_memory: After a rebound (new obstacle) the next L-BFGS run keeps the
            correction pairs of the stopped one. EGO restarts with an empty memory; the
            objective has only gained terms for the new obstacle's points, so the old pairs
            still describe it (200 mid forests: mean evaluations per plan 343 -> 323, statuses
            within noise, 179 vs 176 OK; False is EGO's rule).
        search_stride: Guide-path grid cell = this many map voxels.
        search_unroll: Guarded wavefront (and path read-back) steps per loop iteration; the
            result is the same for any value. 1 suits a CPU; on a GPU a batched loop waits
            for the host at every iteration, and a few steps per iteration pay that less often.
    """

    rebound: LbfgsConfig = LbfgsConfig(memory=16, max_iterations=200, g_epsilon=0.01)
    refine: LbfgsConfig = LbfgsConfig(memory=16, max_iterations=200, g_epsilon=0.001)
    gradient_scale: float | None = 50.0
    max_refines: int = 4
    rebound_newton_steps: int = 3
    refine_newton_steps: int = 3
    newton_solve: str = "auto"
    rebound_keeps_memory: bool = True
    search_stride: int = 2
    search_unroll: int = 1

    def validate(self) -> SolverOptions:
        """Raises ValueError on an option the solver does not have."""
        if min(self.rebound_newton_steps, self.refine_newton_steps) < 0:
            raise ValueError(
                "rebound_newton_steps and refine_newton_steps must be >= 0, got "
                f"{self.rebound_newton_steps} and {self.refine_newton_steps}"
            )
        banded.solve_for(self.newton_solve, "cpu")  # raises for an unknown name
        if self.search_unroll < 1:
            raise ValueError(f"search_unroll must be >= 1, got {self.search_unroll}")
        if self.search_stride < 1:
            raise ValueError(f"search_stride must be >= 1, got {self.search_stride}")
        if self.max_refines < 0:
            raise ValueError(f"max_refines must be >= 0, got {self.max_refines}")
        self.rebound.validate()
        self.refine.validate()
        return self


@dataclasses.dataclass(frozen=True)
class EgoConfig:
    """Everything the optimiser needs, in three groups; hashable, so a static jit argument.

    ``EgoConfig()`` is EGO-Planner's launch-file defaults; e.g. an indoor vehicle:
    ``EgoConfig(parameters=EgoParameters(max_vel=1.0, max_acc=2.0))``.

    Attributes:
        parameters: EGO-Planner's own parameters (limits, weights, margins, round caps).
        capacities: The fixed shapes (control points, pair slots, search window, samples).
        solver: The optimiser's settings and jaxfly's departures from EGO's rules.
    """

    parameters: EgoParameters = EgoParameters()
    capacities: Capacities = Capacities()
    solver: SolverOptions = SolverOptions()
    # Not a setting: plan_batch turns it on for its lanes (SelectingEgoConfig, selecting()).
    select_branches: ClassVar[bool] = False

    @property
    def knot_interval(self) -> float:
        """EGO's initial dt = ctrl_pt_dist / max_vel * 1.2."""
        return self.parameters.ctrl_pt_dist / self.parameters.max_vel * 1.2

    @property
    def max_waypoints(self) -> int:
        """Waypoint capacity of the initial path (control points = waypoints + 2)."""
        return self.capacities.control_points - 2

    def validate(self) -> EgoConfig:
        """Raises ValueError on settings the fixed shapes or the solver cannot hold."""
        for group, kind in (
            (self.parameters, EgoParameters),
            (self.capacities, Capacities),
            (self.solver, SolverOptions),
        ):
            if not isinstance(group, kind):
                raise ValueError(f"expected a {kind.__name__}, got {type(group).__name__}")
            group.validate()
        return self


@dataclasses.dataclass(frozen=True)
class SelectingEgoConfig(EgoConfig):
    """An :class:`EgoConfig` whose rounds' conditionals compute both branches and select.

    What ``vmap`` makes of a ``lax.cond`` anyway, without broadcasting the maps that the lanes
    of ``plan_batch`` share (:mod:`jaxfly.planner.numerics.branches`); a single plan keeps
    :class:`EgoConfig` and runs only the branch taken.
    """

    select_branches: ClassVar[bool] = True


def selecting(cfg: EgoConfig) -> SelectingEgoConfig:
    """``cfg``'s settings in a :class:`SelectingEgoConfig` (how ``plan_batch`` plans)."""
    return SelectingEgoConfig(**{f.name: getattr(cfg, f.name) for f in dataclasses.fields(cfg)})
