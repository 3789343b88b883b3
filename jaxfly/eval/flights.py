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

import concurrent.futures
import dataclasses
import time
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


@dataclasses.dataclass(frozen=True)
class Batch:
    """One batch to fly: its config, episodes and, per set, (name, referents, seeds)."""

    vcfg: vln.VlnConfig
    episodes: vln.Episodes
    plan: tuple[tuple[str, tuple[str, ...], tuple[int, ...]], ...]
    profile: bool = False


def lab_batch(cfg: EvalConfig) -> Batch:
    """The lab set and the replay set, in one batch (replay flights first: they log frames)."""
    seeds = tuple(cfg.seeds())
    plan = []
    if cfg.needs_replay:
        plan.append(("replay", (REPLAY_REFERENT,) * len(seeds), seeds, REPLAY_ABSENT))
    if cfg.needs_lab:
        for referent in REFERENTS:
            plan.append(("lab", (referent,) * len(seeds), seeds, ()))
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
    return Batch(vcfg, episodes, tuple(p[:3] for p in plan), cfg.stages and cfg.needs_lab)


def clutter_batch(cfg: EvalConfig) -> Batch:
    """The clutter set: N trash-bin flights on ``lab_clutter``."""
    seeds = tuple(cfg.seeds())
    vcfg = vln.VlnConfig(scene="lab_clutter", duration_s=cfg.duration_s)
    episodes = vln.make_episodes(seeds, "go to the trash bin", _airframes(cfg.airframe, len(seeds)))
    return Batch(vcfg, episodes, (("clutter", ("trash bin",) * len(seeds), seeds),))


def compile_batches(batches: list[Batch], oracle: OracleParams) -> dict:
    """Compiles every batch's program (and the profiled batch's stages) side by side.

    Each program compiles in its own thread (XLA compiles release the GIL, and the eval's
    compile work is a few large, mostly single-threaded compiles: on a 2-core CPU the lab and
    clutter programs took 141 s side by side against 209 s one after the other).

    Returns:
        ``wall_s``; ``stages``, ``{batch index: its stage programs}`` for the profiled batch;
        ``compile_s``, each batch's own compile time (they overlap).
    """
    t0 = time.perf_counter()
    with concurrent.futures.ThreadPoolExecutor(len(batches) + 1) as pool:
        programs = [pool.submit(vln.compile_program, b.vcfg, b.episodes, oracle) for b in batches]
        stages = {
            i: pool.submit(vln_profile.compile_stages, b.vcfg, b.episodes, oracle)
            for i, b in enumerate(batches)
            if b.profile
        }
        compile_s = [f.result() for f in programs]
        staged = {i: f.result() for i, f in stages.items()}
    return {"wall_s": time.perf_counter() - t0, "stages": staged, "compile_s": compile_s}


def fly_batch(
    cfg: EvalConfig,
    batch: Batch,
    progress: Any = None,
    stage_programs: dict | None = None,
    compile_s: float | None = None,
) -> list[FlightSet]:
    """Flies one batch; returns its sets (``lab`` merged over the three referents)."""
    vcfg, episodes = batch.vcfg, batch.episodes
    stages = None
    if batch.profile:
        out, profile = vln_profile.profiled_run(
            vcfg, episodes, cfg.oracle, progress=progress, stage_programs=stage_programs
        )
        stages = _per_episode(profile)
    else:
        out = vln.run_vln(vcfg, episodes, cfg.oracle, progress=progress)
    rows = vln.records(out)
    traces = None
    if vcfg.trace_episodes:
        traces = {
            referent: (vln_trace.episode(out["traces"], j, out["flight_time_s"][b], vcfg), rows[b])
            for j, (referent, b) in enumerate(zip(REFERENTS, vcfg.trace_episodes, strict=True))
        }
    sets: list[FlightSet] = []
    start = 0
    for name, refs, ss in batch.plan:
        if name == "lab" and sets and sets[-1].name == "lab":
            merged = sets[-1]
            merged.referents += refs
            merged.seeds += ss
            merged.rows += rows[start : start + len(refs)]
        else:
            sets.append(
                FlightSet(
                    name=name,
                    scene=vcfg.scene,
                    referents=list(refs),
                    seeds=list(ss),
                    rows=rows[start : start + len(refs)],
                    frames=out.get("frames") if name == "replay" else None,
                    compile_s=out["compile_s"] if compile_s is None else compile_s,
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


def fly(cfg: EvalConfig, progress: Any = None) -> tuple[dict[str, FlightSet], float]:
    """Every set the config's tables need, by name, and the wall time of compiling them [s].

    The batches' programs compile side by side first (:func:`compile_batches`), then fly in
    turn.
    """
    batches = []
    if cfg.needs_lab or cfg.needs_replay:
        batches.append(lab_batch(cfg))
    if cfg.needs_clutter:
        batches.append(clutter_batch(cfg))
    compiled = compile_batches(batches, cfg.oracle)
    sets: dict[str, FlightSet] = {}
    for i, batch in enumerate(batches):
        flown = fly_batch(cfg, batch, progress, compiled["stages"].get(i), compiled["compile_s"][i])
        sets.update({s.name: s for s in flown})
    return sets, compiled["wall_s"]
