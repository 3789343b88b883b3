"""The flights behind the paper's tables, flown in simulation through the batched runner.

Three sets, as the paper flew them:

* ``lab``: N flights to each of the three referents (trash bin, chair, fire extinguisher), one
  take-off pose per layout; layout ``seed + i`` is shared by the three referents' i-th flights,
  so the referents are compared on the same rooms (Table I, failure attribution).
* ``replay``: N flights to the trash bin in the same layouts with the fire extinguisher left
  out (the paper's replay scene: chair on the left, bin in the centre, extinguisher absent).
  Their grounding frames are logged (sensed depth, instance image, camera pose) and replayed
  offline, as the paper replays its flight logs (Tables III and IV).
* ``clutter``: N trash-bin flights on ``lab_clutter`` (obstacles between take-off and the bin;
  Table V, failure attribution).

``lab`` and ``replay`` fly in one batch (one compiled program); ``clutter`` in a second.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import numpy as np

from jaxfly.dynamics import get_preset
from jaxfly.grounding.oracle import OracleParams
from jaxfly.sim import vln, vln_profile, vln_trace
from jaxfly.world.scene import REFERENTS

TABLES = ("I", "II", "III", "IV", "V")
REPLAY_ABSENT = ("fire extinguisher",)
REPLAY_REFERENT = "trash bin"


@dataclasses.dataclass(frozen=True)
class EvalConfig:
    """What ``jaxfly eval paper`` flies.

    Attributes:
        tables: The tables to produce (a subset of :data:`TABLES`).
        episodes: Flights per referent (Table I), per replay set and per clutter set.
        airframe: A ``jaxfly.dynamics`` preset.
        seed: The first layout seed (flight i flies layout ``seed + i``).
        duration_s: Timeout of every flight [s].
        oracle: The oracle's noise model (the paper's Table IV rates by default).
        frames_per_flight: Grounding frames logged per replay flight (0.5 Hz: 15 in 30 s).
        figures: Keep the full trace of the first lab flight of each referent (in the same
            batch) for the Fig. 4 and Fig. 5 style figures.
        stages: Profile the lab set's stages on its own flight (Table I's compute column;
            :func:`jaxfly.sim.vln_profile.profiled_run`).
    """

    tables: tuple[str, ...] = TABLES
    episodes: int = 15
    airframe: str = "crazyflie"
    seed: int = 0
    duration_s: float = 30.0
    oracle: OracleParams = dataclasses.field(default_factory=OracleParams)
    frames_per_flight: int = 15
    figures: bool = True
    stages: bool = True

    def __post_init__(self) -> None:
        unknown = sorted(set(self.tables) - set(TABLES))
        if unknown or not self.tables:
            raise ValueError(f"tables {unknown or '(none)'}: choose from {', '.join(TABLES)}")
        if self.episodes < 1:
            raise ValueError(f"--episodes must be >= 1, got {self.episodes}")
        if self.duration_s <= 0:
            raise ValueError(f"duration must be > 0 s, got {self.duration_s}")
        get_preset(self.airframe)  # unknown presets fail here, listing the choices

    @property
    def needs_lab(self) -> bool:
        """Table I (and the lab failure attribution) flies the lab set."""
        return "I" in self.tables

    @property
    def needs_replay(self) -> bool:
        """Tables III and IV replay the replay set's frames."""
        return bool({"III", "IV"} & set(self.tables))

    @property
    def needs_clutter(self) -> bool:
        """Table V flies the clutter set."""
        return "V" in self.tables

    def seeds(self) -> list[int]:
        """Layout seeds of one set."""
        return list(range(self.seed, self.seed + self.episodes))


@dataclasses.dataclass
class FlightSet:
    """One set's flights.

    Attributes:
        name: ``lab``, ``replay`` or ``clutter``.
        scene: The layout generator.
        referents: The referent of every flight.
        seeds: The layout seed of every flight.
        rows: Per-flight records (:func:`jaxfly.sim.vln.records`).
        frames: The logged grounding frames (replay set only; see ``VlnConfig.log_queries``).
        compile_s: Compile time of the set's program (0 when compiled for an earlier set).
        run_s: Wall time of the set's flights.
        stages: Per-stage compute of the set's flight (``EvalConfig.stages``): per stage
            ``ms_per_sim_s`` (per simulated second of one episode: the batch's, divided by its
            episodes) and ``share`` (of the stages' sum); None when not profiled.
        traces: Per referent, the full trace (:func:`jaxfly.sim.vln_trace.episode`) and the
            record of one flight (``EvalConfig.figures``); None when not kept.
    """

    name: str
    scene: str
    referents: list[str]
    seeds: list[int]
    rows: list[dict]
    frames: dict | None = None
    compile_s: float = 0.0
    run_s: float = 0.0
    stages: dict | None = None
    traces: dict[str, tuple[dict, dict]] | None = None


def _airframes(name: str, n: int) -> Any:
    one = get_preset(name)
    return jax.tree.map(lambda x: np.broadcast_to(np.asarray(x), (n, *np.shape(x))), one)


def fly_lab_and_replay(cfg: EvalConfig, progress: Any = None) -> list[FlightSet]:
    """The lab set and the replay set, in one batch (replay flights first: they log frames)."""
    seeds = cfg.seeds()
    sets = []
    plan = []
    if cfg.needs_replay:
        plan.append(("replay", [REPLAY_REFERENT] * len(seeds), seeds, REPLAY_ABSENT))
    if cfg.needs_lab:
        for referent in REFERENTS:
            plan.append(("lab", [referent] * len(seeds), seeds, ()))
    texts = [f"go to the {r}" for _, refs, _, _ in plan for r in refs]
    all_seeds = [s for _, _, ss, _ in plan for s in ss]
    absent = [a for _, refs, _, a in plan for _ in refs]
    n_replay = len(seeds) if cfg.needs_replay else 0
    # The first flight of each referent's block keeps its full trace for the figures.
    traced = tuple(n_replay + r * len(seeds) for r in range(len(REFERENTS)))
    vcfg = vln.VlnConfig(
        scene="lab",
        duration_s=cfg.duration_s,
        log_queries=cfg.frames_per_flight if n_replay else 0,
        log_episodes=n_replay or None,
        trace_episodes=traced if cfg.figures and cfg.needs_lab else (),
    )
    episodes = vln.make_episodes(all_seeds, texts, _airframes(cfg.airframe, len(texts)), absent)
    stages = None
    if cfg.stages and cfg.needs_lab:
        out, profile = vln_profile.profiled_run(vcfg, episodes, cfg.oracle, progress=progress)
        stages = _per_episode(profile)
    else:
        out = vln.run_vln(vcfg, episodes, cfg.oracle, progress=progress)
    rows = vln.records(out)
    traces = None
    if vcfg.trace_episodes:
        traces = {
            referent: (vln_trace.episode(out["traces"], j, out["flight_time_s"][b], vcfg), rows[b])
            for j, (referent, b) in enumerate(zip(REFERENTS, traced, strict=True))
        }
    start = 0
    for name, refs, ss, _ in plan:
        if name == "lab" and sets and sets[-1].name == "lab":
            merged = sets[-1]
            merged.referents += refs
            merged.seeds += ss
            merged.rows += rows[start : start + len(refs)]
        else:
            sets.append(
                FlightSet(
                    name=name,
                    scene="lab",
                    referents=list(refs),
                    seeds=list(ss),
                    rows=rows[start : start + len(refs)],
                    frames=out.get("frames") if name == "replay" else None,
                    compile_s=out["compile_s"],
                    run_s=out["run_s"],
                    stages=stages if name == "lab" else None,
                    traces=traces if name == "lab" else None,
                )
            )
        start += len(refs)
    return sets


def _per_episode(profile: dict) -> dict:
    """A batch's stage profile per simulated second of one episode (Table I's column)."""
    n = profile["episodes"]
    return {
        name: {"ms_per_sim_s": 1e3 * row["s_per_sim_s"] / n, "share": row["share"]}
        for name, row in profile["stages"].items()
    }


def fly_clutter(cfg: EvalConfig, progress: Any = None) -> FlightSet:
    """The clutter set: N trash-bin flights on ``lab_clutter``."""
    seeds = cfg.seeds()
    vcfg = vln.VlnConfig(scene="lab_clutter", duration_s=cfg.duration_s)
    episodes = vln.make_episodes(seeds, "go to the trash bin", _airframes(cfg.airframe, len(seeds)))
    out = vln.run_vln(vcfg, episodes, cfg.oracle, progress=progress)
    return FlightSet(
        name="clutter",
        scene="lab_clutter",
        referents=["trash bin"] * len(seeds),
        seeds=seeds,
        rows=vln.records(out),
        compile_s=out["compile_s"],
        run_s=out["run_s"],
    )


def fly(cfg: EvalConfig, progress: Any = None) -> dict[str, FlightSet]:
    """Every set the config's tables need, by name."""
    sets: dict[str, FlightSet] = {}
    if cfg.needs_lab or cfg.needs_replay:
        sets.update({s.name: s for s in fly_lab_and_replay(cfg, progress)})
    if cfg.needs_clutter:
        sets["clutter"] = fly_clutter(cfg, progress)
    return sets
