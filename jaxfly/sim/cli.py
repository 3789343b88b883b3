"""``jaxfly sweep``: which airframes does a controller fly, and how well?"""

from __future__ import annotations

import argparse
from pathlib import Path

# Names only (no heavy imports at module level, so `jaxfly --help` stays instant).
POLICY_NAMES = ("raptor", "cascade")
SCENARIO_NAMES = ("recover", "step", "figure8")
BACKEND_NAMES = ("analytic", "mjx")


def register(subparsers: argparse._SubParsersAction) -> None:
    """Adds the ``sweep`` subcommand."""
    p = subparsers.add_parser(
        "sweep",
        help="evaluate a policy over thousands of sampled airframes",
        description=(
            "Sample airframes from RAPTOR's domain-randomisation distribution, fly one "
            "scenario with one policy, write summary.json, airframes.csv, plots and "
            "report.md into --out."
        ),
    )
    p.add_argument("--airframes", type=int, default=4096, help="number of airframes (4096)")
    p.add_argument("--policy", default="raptor", help=f"one of {', '.join(POLICY_NAMES)}")
    p.add_argument("--scenario", default="recover", help=f"one of {', '.join(SCENARIO_NAMES)}")
    p.add_argument("--backend", default="analytic", help=f"one of {', '.join(BACKEND_NAMES)}")
    p.add_argument("--seed", type=int, default=0, help="PRNG seed (0)")
    p.add_argument("--out", type=Path, default=Path("out/sweep"), help="output folder")
    p.add_argument(
        "--initial-states", type=int, default=1, help="initial states (episodes) per airframe (1)"
    )
    p.add_argument(
        "--checkpoint",
        default=None,
        help="RAPTOR checkpoint.h5 (default: the one foundation-policy installs)",
    )
    p.add_argument(
        "--rate",
        type=int,
        default=100,
        dest="control_rate_hz",
        help="control rate in Hz: 100 (native) or 400 (RAPTOR's PX4 mode)",
    )
    p.add_argument(
        "--devices",
        default="1",
        help="'all' shards the airframe axis over every device (and host), or a count",
    )
    p.add_argument(
        "--distributed",
        action="store_true",
        help="call jax.distributed.initialize() first (one process per host)",
    )
    p.add_argument(
        "--coordinator",
        default=None,
        help="with --distributed: coordinator host:port (default: auto-detect)",
    )
    p.add_argument("--num-processes", type=int, default=None, help="with --distributed")
    p.add_argument("--process-id", type=int, default=None, help="with --distributed")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Runs the sweep and writes its outputs."""
    from tqdm import tqdm

    from jaxfly.sim import report, sharding
    from jaxfly.sim.sweep import SweepConfig, run_sweep

    sharding.maybe_initialize_distributed(
        args.distributed, args.coordinator, args.num_processes, args.process_id
    )
    config = SweepConfig(
        policy=args.policy,
        scenario=args.scenario,
        backend=args.backend,
        airframes=args.airframes,
        initial_states=args.initial_states,
        seed=args.seed,
        checkpoint=args.checkpoint,
        control_rate_hz=args.control_rate_hz,
        devices=args.devices,
    )
    bar = None
    last = 0

    def progress(done: int, total: int) -> None:
        nonlocal bar, last
        if args.no_progress:
            return
        if bar is None:
            bar = tqdm(total=total, desc=f"sweep {args.policy}/{args.scenario}", unit="step")
        bar.update(done - last)
        last = done

    result = run_sweep(config, progress)
    if bar is not None:
        bar.close()
    import jax

    if jax.process_index() != 0:
        return 0  # every host computed; one writes
    paths = report.write_all(result, args.out)
    s = result.summary
    print(
        f"{s['policy']} / {s['scenario']}: success {s['success_rate']:.1%}, crashes "
        f"{s['crash_rate']:.1%}, {s['env_steps_per_s']:.3g} env steps/s "
        f"({s['wall_s']:.2f} s + {result.compile_s:.1f} s compile)"
    )
    print(
        f"wrote {paths['summary']}, {paths['csv']}, {paths['report']} and "
        f"{len(paths['plots'])} plots"
    )
    return 0
