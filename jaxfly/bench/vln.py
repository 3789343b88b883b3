"""Batched VLN episodes: episodes/s and simulated seconds per wall second of one jitted program.

Each row flies ``episodes`` lab episodes ("go to the trash bin", seeds ``seed`` ...) through
:func:`jaxfly.sim.vln.run_vln` (camera, fusion, oracle grounding, supervisor, replan FSM with
batched planning, RAPTOR, l2f dynamics): the first call (trace, compile and run) and a second
call (run only) are timed. ``sim_s_per_wall_s`` counts the simulated seconds of every episode
(an episode stops when it has held at the goal for 1 s) over the second call's wall time.

    jaxfly bench vln --episodes 1,256 --duration 10 --json out/vln.json
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from jaxfly.bench.common import device_description, parse_list, print_table, write_report

ORACLES = ("paper", "perfect")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Flags of ``jaxfly bench vln``."""
    parser.add_argument("--episodes", default="1,256", help="episodes per batch, comma-separated")
    parser.add_argument("--duration", type=float, default=10.0, help="episode timeout [s]")
    parser.add_argument("--scene", default="lab", help="scene generator (lab, lab_clutter)")
    parser.add_argument("--oracle", default="paper", choices=ORACLES, help="oracle noise model")
    parser.add_argument("--plan-lanes", type=int, default=None, help="plans per planning tick")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--json", default=None, help="write the report here")


def _row(args: argparse.Namespace, n: int) -> dict:
    from jaxfly.grounding.oracle import OracleParams
    from jaxfly.sim import vln

    cfg = vln.VlnConfig(scene=args.scene, duration_s=args.duration, plan_lanes=args.plan_lanes)
    oracle = (
        OracleParams(p_not_visible_present=0.0, p_modal_region=1.0)
        if args.oracle == "perfect"
        else OracleParams()
    )
    episodes = vln.make_episodes(list(range(args.seed, args.seed + n)))
    start = time.perf_counter()
    vln.run_vln(cfg, episodes, oracle)
    first = time.perf_counter() - start
    start = time.perf_counter()
    out = vln.run_vln(cfg, episodes, oracle)
    wall = time.perf_counter() - start
    simulated = float(np.sum(out["flight_time_s"]))
    return {
        "episodes": n,
        "first_call_s": first,
        "run_s": wall,
        "episodes_per_s": n / wall,
        "sim_s_per_wall_s": simulated / wall,
        "periods": int(out["periods"]),
        "success_rate": float(np.mean(out["success"])),
        "plans": int(np.sum(out["plans"])),
    }


def run(args: argparse.Namespace) -> int:
    """Runs the rows, prints a table, writes the JSON report."""
    if args.duration <= 0:
        raise ValueError(f"--duration must be > 0 s, got {args.duration}")
    rows = []
    for n in parse_list(args.episodes, int):
        if n < 1:
            raise ValueError(f"--episodes items must be >= 1, got {n}")
        rows.append(_row(args, n))
        print_table(rows[-1:], list(rows[-1]))
        write_report(args.json, _report(args, rows))  # kept if a later row fails
    print_table(rows, ["episodes", "first_call_s", "episodes_per_s", "sim_s_per_wall_s"])
    write_report(args.json, _report(args, rows))
    return 0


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
