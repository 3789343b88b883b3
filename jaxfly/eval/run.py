"""``jaxfly eval paper``'s work: fly the sets, replay the frames, build the tables and figures.

With the oracle grounder every flight goes through the batched runner (:mod:`jaxfly.eval.
flights`). With a real VLM server (``openai``, ``ollama``), the Table I and Table V flights go
one by one through the single-episode runner (:func:`jaxfly.sim.episode.run_episode`: sim time
advanced by each answer's measured latency), Table II is measured from those answers, and
Table IV asks the server about the replay frames (rendered in colour from their logged poses);
Table III stays a replay of the depth frames through the oracle's commitment model, since it
measures the depth readout of each grid, not the VLM.
"""

from __future__ import annotations

import dataclasses
import functools
import time
from collections.abc import Callable
from pathlib import Path

import jax
import numpy as np

from jaxfly.eval import flights, replay, tables
from jaxfly.eval.flights import EvalConfig, FlightSet
from jaxfly.grounding.backend_types import GroundingRequest
from jaxfly.grounding.backends import make_backend
from jaxfly.grounding.grid import GRID_MODES, cell_name
from jaxfly.grounding.parse import parse_reply
from jaxfly.sim import fly_figures
from jaxfly.sim.episode import EpisodeConfig, run_episode
from jaxfly.sim.vln import VlnConfig
from jaxfly.stack.supervisor_codes import Stage
from jaxfly.world import camera, rendering
from jaxfly.world.scene import REFERENTS

GROUNDERS = ("oracle", "openai", "ollama")
Progress = Callable[[str], None]


def _intrinsics() -> camera.Intrinsics:
    return camera.D435I_COLOUR_640X480.scaled(VlnConfig().image_scale)


@functools.cache
def _colour_renderer() -> Callable:
    """The jitted colour render of a logged frame (scene, pose) -> RGB, built and compiled once."""
    intr = _intrinsics()
    return jax.jit(lambda scene, pose: rendering.render(scene, pose, intr).rgb)


def _episode_cfg(cfg: EvalConfig, grounder: str, url: str | None, **kw: object) -> EpisodeConfig:
    return EpisodeConfig(
        grounder=grounder, url=url, airframe=cfg.airframe, duration_s=cfg.duration_s, **kw
    )


def _fly_one_by_one(
    cfg: EvalConfig, grounder: str, url: str, say: Progress
) -> tuple[dict[str, FlightSet], dict]:
    """Tables I and V through the single-episode runner with a real server; and its latencies."""
    sets, latency = {}, {"time_to_first_token_s": [], "total_s": []}
    plan = []
    if cfg.needs_lab:
        plan += [("lab", "lab", r, s) for r in REFERENTS for s in cfg.seeds()]
    if cfg.needs_clutter:
        plan += [("clutter", "lab_clutter", "trash bin", s) for s in cfg.seeds()]
    for i, (name, scene, referent, seed) in enumerate(plan):
        say(f"flight {i + 1}/{len(plan)}: {scene}, {referent}, seed {seed}")
        t0 = time.perf_counter()
        ep = run_episode(
            _episode_cfg(cfg, grounder, url, scene=scene, instruction=f"go to the {referent}",
                         seed=seed)
        )  # fmt: skip
        fs = sets.setdefault(name, FlightSet(name, scene, [], [], []))
        fs.referents.append(referent)
        fs.seeds.append(seed)
        fs.rows.append(ep["metrics"])
        fs.run_s += time.perf_counter() - t0
        for r in ep["records"]:
            if r.get("kind") == "grounding":
                t = r.get("timings") or {}
                if t.get("ttft") is not None:
                    latency["time_to_first_token_s"].append(float(t["ttft"]))
                if t.get("total"):
                    latency["total_s"].append(float(t["total"]))
    return sets, latency


def _ask_server(frames: dict, grounder: str, url: str, say: Progress) -> dict:
    """Table IV with a real VLM: every replay frame, rendered in colour, asked per referent."""
    grid = GRID_MODES["3x3"]
    backend = make_backend(grounder, url=url)
    logged = np.asarray(frames["logged"])
    draw = _colour_renderer()
    flight_ids, slots = np.nonzero(logged)
    answers = {r: [] for r in REFERENTS}
    for j, (f, s) in enumerate(zip(flight_ids, slots, strict=True)):
        say(f"replay frame {j + 1}/{len(slots)}")
        scene = jax.tree.map(lambda x, f=f: x[f], frames["scene"])
        pose = jax.tree.map(lambda x, f=f, s=s: x[f, s], frames["pose"])
        rgb = np.asarray(draw(scene, pose))
        for referent in REFERENTS:
            reply = backend.query(GroundingRequest(image=rgb, instruction=f"go to the {referent}"))
            parsed = parse_reply(reply.text, grid) if reply.ok else None
            # A failed query or a reply outside the contract commits to nothing, as in flight.
            answers[referent].append(parsed.cell if parsed is not None and parsed.valid else -1)
    rows = []
    for referent in REFERENTS:
        a = np.asarray(answers[referent], int)
        committed = a[a >= 0]
        modal, share = replay.modal_cell(committed)
        rows.append(
            {
                "referent": referent,
                "frames": int(a.size),
                "in_view_rate": None,
                "true_region": None,
                "not_visible": float(np.mean(a < 0)) if a.size else None,
                "modal_region": None if modal is None else cell_name(grid, modal),
                "share": share,
            }
        )
    return {"frames": int(len(slots)), "rows": rows, "backend": grounder}


def _figures(cfg: EvalConfig, sets: dict[str, FlightSet], out: Path, say: Progress) -> list[str]:
    """Fig. 4 and Fig. 5 style figures for one flight of each referent.

    From the traces the lab batch kept; when the lab set was flown one by one (a real VLM
    server), one oracle flight per referent through the single-episode runner instead.
    """
    traces = sets["lab"].traces if "lab" in sets else None
    paths = []
    for referent in REFERENTS:
        say(f"figures: {referent}")
        slug = referent.replace(" ", "_")
        fig5, fig4 = out / f"fig5_trajectory_{slug}.png", out / f"fig4_frame_{slug}.png"
        if traces is not None:
            trace, row = traces[referent]
            _trace_figures(trace, row, fig5, fig4)
        else:
            ep = run_episode(
                _episode_cfg(cfg, "oracle", None, instruction=f"go to the {referent}",
                             seed=cfg.seed)
            )  # fmt: skip
            fly_figures.trajectory_png(ep, fig5)
            fly_figures.frame_png(ep, fig4)
        paths += [str(p) for p in (fig4, fig5) if p.exists()]
    return paths


def _trace_figures(trace: dict, row: dict, fig5: Path, fig4: Path) -> None:
    """Fig. 5 (planned against flown) and Fig. 4 (the last valid grounding frame) of a trace."""
    fly_figures.trajectory_figure(
        trace["scene"], trace["position"], trace["setpoint"], trace["goals"],
        fly_figures.outcome_title(row), fig5,
    )  # fmt: skip
    if not trace["queries"]:
        return
    q = next((q for q in reversed(trace["queries"]) if q["valid"]), trace["queries"][-1])
    intr = _intrinsics()
    draw = _colour_renderer()
    rgb = np.asarray(draw(trace["scene"], q["pose"]))
    pixel = _pixel_of(q["goal"], q["pose"], intr) if q["valid"] else None
    region = cell_name(GRID_MODES["3x3"], q["cell"]) if q["cell"] >= 0 else "not visible"
    label = f"t={q['t']:.1f}s {region} conf={q['confidence']:.2f} {Stage(q['stage']).name}"
    fly_figures.frame_figure(rgb, q["cell"], pixel, label, fig4)


def _pixel_of(point: np.ndarray, pose: camera.CameraPose, intr: camera.Intrinsics) -> tuple | None:
    """Where a world point appears in the frame (u, v); None behind the camera."""
    origin, rot = (np.asarray(a, np.float64) for a in camera.camera_frame(pose))
    x, y, z = rot.T @ (np.asarray(point, np.float64) - origin)  # optical frame: z forward
    if z <= 1e-6:
        return None
    return intr.fx * x / z + intr.cx, intr.fy * y / z + intr.cy


def evaluate(
    cfg: EvalConfig,
    out: Path,
    grounder: str = "oracle",
    url: str | None = None,
    say: Progress = print,
) -> dict:
    """Flies, replays and tabulates; returns the report (see :mod:`jaxfly.eval.writer`).

    Args:
        cfg: What to fly.
        out: Output folder (the figures go there).
        grounder: ``oracle``, or a real server's backend (``openai``, ``ollama``).
        url: The server of a real backend.
        say: Progress lines.

    Raises:
        ValueError: For an unknown grounder, or a real one without ``url``.
    """
    if grounder not in GROUNDERS:
        raise ValueError(f"unknown grounder {grounder!r}: choose from {', '.join(GROUNDERS)}")
    if grounder != "oracle" and not url:
        raise ValueError(f"--grounder {grounder} needs --url (the VLM server)")
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()

    def say_set(k: int, n: int) -> None:
        if k % 10 == 0 or k == n:  # the profiled flight reports every period
            say(f"  camera period {k}/{n}")

    latency, compile_s = None, 0.0
    if grounder == "oracle":
        say("compiling the batch programs side by side")
        sets, compile_s = flights.fly(cfg, say_set)
    else:
        sets, latency = _fly_one_by_one(cfg, grounder, url, say)
        if cfg.needs_replay:
            only_replay = dataclasses.replace(cfg, tables=("III",))
            replayed, compile_s = flights.fly(only_replay, say_set)
            sets.update(replayed)
    phases = {"compile_s": compile_s, "flights_s": time.perf_counter() - t0 - compile_s}
    report: dict = {"config": _config_dict(cfg, grounder, url)}
    if "I" in cfg.tables:
        report["table_I"] = tables.table_i(sets["lab"], sets["lab"].stages)
    if "II" in cfg.tables:
        report["table_II"] = tables.table_ii(latency)
    t_replay = time.perf_counter()
    if "III" in cfg.tables:
        ablation = replay.grid_ablation(sets["replay"].frames, _intrinsics(), cfg.oracle, cfg.seed)
        report["table_III"] = tables.table_iii(ablation)
    if "IV" in cfg.tables:
        frames = sets["replay"].frames
        selection = (
            replay.region_selection(frames, cfg.oracle, cfg.seed)
            if grounder == "oracle"
            else _ask_server(frames, grounder, url, say)
        )
        report["table_IV"] = tables.table_iv(selection)
    phases["replay_s"] = time.perf_counter() - t_replay
    if "V" in cfg.tables:
        report["table_V"] = tables.table_v(sets["clutter"])
    if {"lab", "clutter"} & set(sets):
        report["failure_attribution"] = tables.failure_attribution(sets)
    report["flights"] = {
        name: [
            {"referent": ref, "seed": seed, **row}
            for ref, seed, row in zip(s.referents, s.seeds, s.rows, strict=True)
        ]
        for name, s in sets.items()
    }
    t_figures = time.perf_counter()
    report["figures"] = _figures(cfg, sets, out, say) if cfg.figures else []
    phases["figures_s"] = time.perf_counter() - t_figures
    report["timing"] = {
        "wall_s": time.perf_counter() - t0,
        "phases": phases,
        "sets": {n: {"compile_s": s.compile_s, "run_s": s.run_s} for n, s in sets.items()},
    }
    report["header"] = _header(cfg, grounder, report["timing"]["wall_s"])
    return report


def _config_dict(cfg: EvalConfig, grounder: str, url: str | None) -> dict:
    d = dataclasses.asdict(cfg)
    d["oracle"] = {k: float(np.asarray(v)) for k, v in d["oracle"].items()}
    return {**d, "grounder": grounder, "url": url}


def _header(cfg: EvalConfig, grounder: str, wall_s: float) -> str:
    circular = (
        " With the oracle grounder the grounding rates (not-visible, modal region) are the "
        "oracle's own Table IV rates, so Table IV and the grounding part of the failures are "
        "circular; the flights, the depth readout, the map, the planner and the tracking are "
        "simulated."
        if grounder == "oracle"
        else ""
    )
    return (
        f"{cfg.episodes} flights per referent and set, airframe {cfg.airframe}, seeds "
        f"{cfg.seed}-{cfg.seed + cfg.episodes - 1}, timeout {cfg.duration_s:g} s, grounder "
        f"{grounder}; {wall_s:.0f} s wall time, compile included.{circular} Definitions: "
        "docs/eval.md."
    )
