"""The airframe stress test of the VLN stack: one instruction flown by thousands of airframes.

:func:`run_vln_sweep` samples ``airframes`` quadrotors from RAPTOR's domain-randomisation
distribution and flies each of them through ``layouts`` randomised layouts of one scene, every
episode through the whole onboard stack (:func:`jaxfly.sim.vln.run_vln`: camera, fusion, oracle
grounding, supervisor, EGO-Planner, the policy, l2f dynamics) in one jitted program.

Episode ``e = i * layouts + j`` is airframe ``i`` in layout ``j``, whose seed is
:func:`layout_seed` ``(seed, j) = seed * 1_000_003 + j``. Every airframe flies the *same* K layouts
(and the same depth-model and oracle noise streams, which are seeded by the layout seed): the
design is paired, so a difference in outcome between two airframes comes from the airframes, not
from a luckier layout. The airframes are the ones ``jaxfly sweep --seed S`` draws for the same
count (the first half of ``split(key(S))``), so a VLN failure can be looked up in the hover and
tracking sweeps of the same airframe.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any

import jax
import numpy as np

from jaxfly.bench.common import device_description
from jaxfly.dynamics import Airframe, sample_airframes, validate_airframe
from jaxfly.grounding.oracle import OracleParams
from jaxfly.policy.registry import POLICIES
from jaxfly.sim import vln
from jaxfly.sim.episode import referent_of
from jaxfly.sim.episode_metrics import FAILURES

Progress = Callable[[int, int], None]  # (camera periods done, periods total)
# Scenes with the instruction's referents (the forest generator has none).
SCENES = ("lab", "lab_clutter")
ORACLES = ("paper", "perfect")
SEED_STRIDE = 1_000_003  # a prime above any layout count, so two --seed values never share a layout
_INT32_MAX = 2**31 - 1


def oracle_params(name: str) -> OracleParams:
    """The oracle of :data:`ORACLES`: the paper's Table IV rates, or always right when in view.

    Raises:
        ValueError: For an unknown name (the message lists the choices).
    """
    if name == "paper":
        return OracleParams()
    if name == "perfect":  # never "not visible" when in view, always the true cell
        return OracleParams(p_not_visible_present=0.0, p_modal_region=1.0)
    raise ValueError(f"unknown oracle {name!r}; choose from {', '.join(ORACLES)}")


def layout_seed(seed: int, layout: int) -> int:
    """The episode seed of layout ``layout`` under sweep seed ``seed`` (same for every airframe)."""
    return seed * SEED_STRIDE + layout


@dataclasses.dataclass(frozen=True)
class VlnSweepConfig:
    """What to sweep (the CLI's arguments for ``--scenario vln``).

    Attributes:
        scene: Scene generator, one of :data:`SCENES`.
        policy: A ``jaxfly.policy`` registry name.
        airframes: Number of sampled airframes.
        layouts: Layouts (episodes) per airframe (the CLI's ``--initial-states``).
        seed: Seeds the airframes and, through :func:`layout_seed`, the layouts.
        duration_s: Episode timeout [s].
        instruction: The instruction every episode flies; it must name one referent.
        oracle: The grounding oracle, one of :data:`ORACLES`. ``perfect`` takes grounding out
            of the outcome, so that what fails is the airframe's flight (the paired design gives
            every airframe the same answers with ``paper`` as well, but a layout whose answers
            never agree then fails for every airframe alike).
    """

    scene: str = "lab"
    policy: str = "raptor"
    airframes: int = 4096
    layouts: int = 1
    seed: int = 0
    duration_s: float = 30.0
    instruction: str = "go to the trash bin"
    oracle: str = "paper"

    def __post_init__(self) -> None:
        if self.scene not in SCENES:
            raise ValueError(f"unknown scene {self.scene!r}; choose from {', '.join(SCENES)}")
        if self.policy not in POLICIES:
            raise ValueError(
                f"unknown policy {self.policy!r}; choose one of: {', '.join(POLICIES)}"
            )
        if self.airframes < 1:
            raise ValueError(f"--airframes must be >= 1, got {self.airframes}")
        if not 1 <= self.layouts < SEED_STRIDE:
            raise ValueError(f"--initial-states must be in [1, {SEED_STRIDE}), got {self.layouts}")
        if not self.duration_s > 0:
            raise ValueError(f"--duration must be > 0 s, got {self.duration_s}")
        # Episode seeds are int32 and the planner's key is seed + 1 (jaxfly.sim.vln.Episodes).
        top = (_INT32_MAX - 1 - self.layouts) // SEED_STRIDE
        if not 0 <= self.seed <= top:
            raise ValueError(
                f"--seed must be in [0, {top}] so that the layout seeds fit int32, got {self.seed}"
            )
        referent_of(self.instruction)  # an instruction naming no referent fails here
        oracle_params(self.oracle)

    @property
    def episodes(self) -> int:
        """Episodes flown: airframes x layouts."""
        return self.airframes * self.layouts

    def vln_config(self) -> vln.VlnConfig:
        """The batch settings of :func:`jaxfly.sim.vln.run_vln` (its defaults otherwise)."""
        return vln.VlnConfig(scene=self.scene, policy=self.policy, duration_s=self.duration_s)


@dataclasses.dataclass
class VlnSweepResult:
    """Everything a VLN sweep produced, on the host.

    Attributes:
        config: The sweep's configuration.
        summary: The ``summary.json`` dictionary.
        airframes: The sampled airframes (host NumPy, leading axis ``airframes``).
        airframe_index: (E,) the airframe of each episode.
        layout_index: (E,) the layout (0 ... layouts - 1) of each episode.
        layout_seed: (E,) the episode seed of each episode's layout.
        out: :func:`jaxfly.sim.vln.run_vln`'s per-episode arrays (leading axis E).
        records: :func:`jaxfly.sim.vln.records` of ``out``, one dict per episode.
    """

    config: VlnSweepConfig
    summary: dict[str, Any]
    airframes: Airframe
    airframe_index: np.ndarray
    layout_index: np.ndarray
    layout_seed: np.ndarray
    out: dict[str, Any]
    records: list[dict]


def sample_sweep_airframes(seed: int, n: int) -> Airframe:
    """The ``n`` airframes of sweep seed ``seed``, as validated host arrays.

    The key is the first half of ``split(key(seed))``, as in :func:`jaxfly.sim.sweep.sample_problem`
    (whose second half draws initial states, which a VLN episode does not use: it takes off from
    a hover at the layout's take-off pose).
    """
    key_airframes, _ = jax.random.split(jax.random.key(seed))
    airframes = jax.tree.map(np.asarray, sample_airframes(key_airframes, n))
    return validate_airframe(airframes)


def _median(x: np.ndarray) -> float | None:
    finite = x[np.isfinite(x)]
    return float(np.median(finite)) if finite.size else None


def _mean(x: np.ndarray) -> float | None:
    finite = x[np.isfinite(x)]
    return float(np.mean(finite)) if finite.size else None


def _p90(x: np.ndarray) -> float | None:
    finite = x[np.isfinite(x)]
    return float(np.percentile(finite, 90)) if finite.size else None


def failure_rates(failure: np.ndarray) -> dict[str, float]:
    """Share of episodes per label of :data:`FAILURES` (``failure``: indices, -1 = success)."""
    failure = np.asarray(failure)
    return {label: float(np.mean(failure == i)) for i, label in enumerate(FAILURES)}


def summarize(config: VlnSweepConfig, out: dict[str, Any], device: str) -> dict[str, Any]:
    """The ``summary.json`` dictionary of a sweep's :func:`run_vln` output.

    Error statistics are over the episodes that have one (a goal error needs the referent in
    the layout; a tracking error needs a tracked trajectory); over none they are ``None``.
    ``wall_s`` is the run after compilation, as in ``jaxfly sweep``.
    """
    n = config.episodes
    success = np.asarray(out["success"], bool)
    run_s = float(out["run_s"])
    return {
        "scenario": "vln",
        "scene": config.scene,
        "policy": config.policy,
        "instruction": config.instruction,
        "oracle": config.oracle,
        "airframes": config.airframes,
        "layouts_per_airframe": config.layouts,
        "episodes": n,
        "seed": config.seed,
        "duration_s": config.duration_s,
        "success_rate": float(success.mean()),
        "crash_rate": float(np.mean(out["collision"])),
        "failure_rates": failure_rates(out["failure"]),
        "goal_error_median_m": _median(np.asarray(out["goal_error_m"], float)),
        "goal_error_p90_m": _p90(np.asarray(out["goal_error_m"], float)),
        "tracking_error_mean_m": _mean(np.asarray(out["tracking_error_mean_m"], float)),
        "tracking_error_p90_m": _p90(np.asarray(out["tracking_error_p90_m"], float)),
        "time_to_goal_median_s": _median(np.asarray(out["time_to_goal_s"], float)),
        "periods": int(out["periods"]),
        "device": device,
        "compile_s": float(out["compile_s"]),
        "programs_loaded": bool(out["programs_loaded"]),
        "wall_s": run_s,
        "episodes_per_s": n / run_s,
        "sim_s_per_wall_s": float(np.sum(out["flight_time_s"])) / run_s,
    }


def run_vln_sweep(config: VlnSweepConfig, progress: Progress | None = None) -> VlnSweepResult:
    """Runs the sweep; see the module docstring.

    Args:
        config: What to sweep.
        progress: Called with (camera periods done, periods total) after every compiled segment.

    Returns:
        The summary, the airframes and every episode's metrics.
    """
    k = config.layouts
    airframes = sample_sweep_airframes(config.seed, config.airframes)
    airframe_index = np.repeat(np.arange(config.airframes), k)
    layout_index = np.tile(np.arange(k), config.airframes)
    seeds = np.asarray([layout_seed(config.seed, j) for j in range(k)])[layout_index]
    per_episode = jax.tree.map(lambda x: x[airframe_index], airframes)
    episodes = vln.make_episodes(seeds.tolist(), config.instruction, per_episode)
    oracle = oracle_params(config.oracle)
    out = vln.run_vln(config.vln_config(), episodes, oracle, progress=progress)
    summary = summarize(config, out, device_description())
    return VlnSweepResult(
        config=config,
        summary=summary,
        airframes=airframes,
        airframe_index=airframe_index,
        layout_index=layout_index,
        layout_seed=seeds,
        out=out,
        records=vln.records(out),
    )
