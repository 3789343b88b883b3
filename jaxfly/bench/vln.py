"""Batched VLN episodes: episodes/s and simulated seconds per wall second of one jitted program.

Each row flies ``episodes`` lab episodes ("go to the trash bin", seeds ``seed`` ...) through
:func:`jaxfly.sim.vln.run_vln` (camera, fusion, oracle grounding, supervisor, replan FSM with
batched planning, RAPTOR, l2f dynamics): the first call (trace, compile and run) and a second
call (run only) are timed. ``sim_s_per_wall_s`` counts the simulated seconds of every episode
(an episode stops when it has held at the goal for 1 s) over the second call's wall time.
``--stages`` adds each stage's compute time per simulated second of the batch and its share
(:func:`jaxfly.sim.vln_profile.stage_times`: the stages timed one by one on a mid-flight batch,
so their sum differs from the whole program's time, which the row also gives).

    jaxfly bench vln --episodes 1,256 --duration 10 --json out/vln.json
    jaxfly bench vln --episodes 16 --duration 10 --stages
"""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Callable

import numpy as np

from jaxfly.bench.common import device_description, parse_list, print_table, write_report
from jaxfly.grounding.oracle import OracleParams
from jaxfly.sim import vln
from jaxfly.sim.vln_profile import stage_rows, stage_times

ORACLES = ("paper", "perfect")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Flags of ``jaxfly bench vln``."""
    parser.add_argument("--episodes", default="1,256", help="episodes per batch, comma-separated")
    parser.add_argument("--duration", type=float, default=10.0, help="episode timeout [s]")
    parser.add_argument("--scene", default="lab", help="scene generator (lab, lab_clutter)")
    parser.add_argument("--oracle", default="paper", choices=ORACLES, help="oracle noise model")
    parser.add_argument("--plan-lanes", type=int, default=None, help="plans per planning tick")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument(
        "--stages", action="store_true", help="add per-stage compute time (vln_profile) per row"
    )
    parser.add_argument("--repeats", type=int, default=3, help="timed calls per stage (--stages)")
    parser.add_argument("--json", default=None, help="write the report here")


def _row(args: argparse.Namespace, n: int) -> dict:
    cfg = vln.VlnConfig(scene=args.scene, duration_s=args.duration, plan_lanes=args.plan_lanes)
    oracle = (
        OracleParams(p_not_visible_present=0.0, p_modal_region=1.0)
        if args.oracle == "perfect"
        else OracleParams()
    )
    episodes = vln.make_episodes(list(range(args.seed, args.seed + n)))
    start = time.perf_counter()
    first_out = vln.run_vln(cfg, episodes, oracle, progress=_progress(n, "first call", start))
    first = time.perf_counter() - start
    start = time.perf_counter()
    out = vln.run_vln(cfg, episodes, oracle, progress=_progress(n, "second call", start))
    wall = time.perf_counter() - start
    simulated = float(np.sum(out["flight_time_s"]))
    row = {
        "episodes": n,
        "first_call_s": first,
        "compile_s": float(first_out["compile_s"]),
        "programs_loaded": bool(first_out["programs_loaded"]),
        "run_s": wall,
        "episodes_per_s": n / wall,
        "sim_s_per_wall_s": simulated / wall,
        "periods": int(out["periods"]),
        "success_rate": float(np.mean(out["success"])),
        "plans": int(np.sum(out["plans"])),
    }
    if args.stages:
        row["stages"] = stage_times(cfg, episodes, oracle, args.repeats)
    return row


def _progress(n: int, call: str, start: float) -> Callable[[int, int], None]:
    """A line on stderr per segment, so a run cut off by a time limit still says how far it got."""

    def report(done: int, total: int) -> None:
        elapsed = time.perf_counter() - start
        line = f"{n} episodes, {call}: period {done}/{total}, {elapsed:.1f} s"
        print(line, file=sys.stderr, flush=True)

    return report


def run(args: argparse.Namespace) -> int:
    """Runs the rows, prints a table, writes the JSON report."""
    if args.duration <= 0:
        raise ValueError(f"--duration must be > 0 s, got {args.duration}")
    if args.repeats < 1:
        raise ValueError(f"--repeats must be >= 1, got {args.repeats}")
    rows = []
    for n in parse_list(args.episodes, int):
        if n < 1:
            raise ValueError(f"--episodes items must be >= 1, got {n}")
        rows.append(_row(args, n))
        print_table(rows[-1:], [c for c in rows[-1] if c != "stages"])
        if "stages" in rows[-1]:
            _print_stages(rows[-1]["stages"])
        write_report(args.json, _report(args, rows))  # kept if a later row fails
    print_table(rows, ["episodes", "first_call_s", "episodes_per_s", "sim_s_per_wall_s"])
    write_report(args.json, _report(args, rows))
    return 0


def _print_stages(result: dict) -> None:
    print(f"stages at camera period {result['period']} ({result['episodes']} episodes):")
    print_table(
        stage_rows(result), ["stage", "s_per_call", "calls_per_sim_s", "s_per_sim_s", "share"]
    )
    plan = result["planning"]
    print(
        f"sum {result['stages_s_per_sim_s']:.4g} s per simulated s; whole program "
        f"{result['program_s_per_sim_s']:.4g}; planning: {plan['plan_lanes']} lanes per call, "
        f"busy share {plan['busy_share'][0]:.3g}..{plan['busy_share'][1]:.3g} of "
        f"{plan['planning_ticks_per_s']:.3g} planning ticks/s"
    )


def _report(args: argparse.Namespace, rows: list[dict]) -> dict:
    return {
        "benchmark": "vln",
        "device": device_description(),
        "scene": args.scene,
        "oracle": args.oracle,
        "duration_s": args.duration,
        "instruction": "go to the trash bin",
        "rows": rows,
    }
