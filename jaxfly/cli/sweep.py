"""``jaxfly sweep``: which airframes does a controller fly, and how well?

``--scenario vln`` flies the whole VLN stack instead of one controller scenario
(:mod:`jaxfly.sim.vln_sweep`, outputs by :mod:`jaxfly.sim.vln_report`); its own flags are
``--scene``, ``--duration`` and ``--instruction``, and the controller-only
flags are rejected with an error.
"""

from __future__ import annotations

import argparse
from collections.abc import Callable
from pathlib import Path

# Names only (no heavy imports at module level, so `jaxfly --help` stays instant).
POLICY_NAMES = ("raptor", "cascade")
SCENARIO_NAMES = ("recover", "step", "figure8")
BACKEND_NAMES = ("analytic", "mjx")
VLN_SCENARIO = "vln"
# jaxfly.sim.vln_sweep's SCENES and ORACLES, named here without importing it.
VLN_SCENES = ("lab", "lab_clutter")
VLN_ORACLES = ("paper", "perfect")


def register(subparsers: argparse._SubParsersAction) -> None:
    """Adds the ``sweep`` subcommand."""
    p = subparsers.add_parser(
        "sweep",
        help="evaluate a policy over thousands of sampled airframes",
        description=(
            "Sample airframes from RAPTOR's domain-randomisation distribution, fly one "
            "scenario with one or more policies, write summary.json, airframes.csv, plots and "
            "report.md into --out. --scenario vln flies the whole VLN stack (grounding, "
            "supervisor, planner, policy) in --scene's layouts instead and writes "
            "summary.json, episodes.csv, success plots and report.md."
        ),
    )
    p.add_argument("--airframes", type=int, default=4096, help="number of airframes (4096)")
    p.add_argument(
        "--policy",
        default="raptor",
        help=f"SPEC[,SPEC...]: {', '.join(POLICY_NAMES)}, a RAPTOR-format .h5 checkpoint or "
        "module:function returning (Policy, params) (docs/policies.md); several fly the same "
        "airframes side by side (raptor)",
    )
    p.add_argument(
        "--scenario",
        default="recover",
        help=f"one of {', '.join(SCENARIO_NAMES)}, or {VLN_SCENARIO} (the whole VLN stack)",
    )
    p.add_argument("--backend", default="analytic", help=f"one of {', '.join(BACKEND_NAMES)}")
    p.add_argument("--seed", type=int, default=0, help="PRNG seed (0)")
    p.add_argument("--out", type=Path, default=Path("out/sweep"), help="output folder")
    p.add_argument(
        "--initial-states",
        type=int,
        default=1,
        help="initial states (episodes) per airframe (1); with vln: layouts per airframe",
    )
    p.add_argument(
        "--scene",
        default=None,
        help=f"with --scenario vln: one of {', '.join(VLN_SCENES)} (lab)",
    )
    p.add_argument(
        "--duration", type=float, default=None, help="with --scenario vln: episode timeout [s] (30)"
    )
    p.add_argument(
        "--oracle",
        default=None,
        help=f"with --scenario vln: grounding oracle, one of {', '.join(VLN_ORACLES)} (paper: "
        "Table IV's rates; perfect: always right, so only the flight can fail)",
    )
    p.add_argument(
        "--instruction",
        default=None,
        help='with --scenario vln: the instruction every episode flies ("go to the trash bin")',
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


def _progress_bar(enabled: bool, desc: str, unit: str) -> tuple[Callable, Callable]:
    """A ``progress(done, total)`` callback drawing a tqdm bar (none if disabled), and its close."""
    from tqdm import tqdm

    bar = None
    last = 0

    def progress(done: int, total: int) -> None:
        nonlocal bar, last
        if not enabled:
            return
        if bar is None:
            bar = tqdm(total=total, desc=desc, unit=unit)
        bar.update(done - last)
        last = done

    def close() -> None:
        if bar is not None:
            bar.close()

    return progress, close


def _print_written(paths: dict) -> None:
    """The line naming the files a sweep wrote."""
    print(
        f"wrote {paths['summary']}, {paths['csv']}, {paths['report']} and "
        f"{len(paths['plots'])} plots"
    )


def _check_flags(args: argparse.Namespace) -> None:
    """Refuses flags that do not apply to the chosen scenario (before anything is loaded).

    Raises:
        ValueError: Naming the flag and the scenario(s) it applies to.
    """
    vln_only = {
        "--scene": args.scene,
        "--duration": args.duration,
        "--instruction": args.instruction,
        "--oracle": args.oracle,
    }
    if args.scenario != VLN_SCENARIO:
        given = [flag for flag, value in vln_only.items() if value is not None]
        if given:
            raise ValueError(
                f"{', '.join(given)} applies to --scenario {VLN_SCENARIO} only, "
                f"not {args.scenario!r}; scenarios: {', '.join((*SCENARIO_NAMES, VLN_SCENARIO))}"
            )
        return
    if args.backend != "analytic":
        raise ValueError(
            f"--scenario {VLN_SCENARIO} flies l2f's analytic dynamics only (the episode loop "
            f"is jaxfly.sim.vln's), got --backend {args.backend!r}; drop --backend"
        )
    # Defaults of the controller sweep's flags; anything else would be silently ignored.
    controller_only = {
        "--checkpoint": args.checkpoint is not None,
        "--rate": args.control_rate_hz != 100,
        "--devices": args.devices != "1",
        "--distributed": args.distributed,
    }
    given = [flag for flag, on in controller_only.items() if on]
    if given:
        raise ValueError(
            f"{', '.join(given)} applies to --scenario {', '.join(SCENARIO_NAMES)}, "
            f"not {VLN_SCENARIO} (one device, 100 Hz control, the installed RAPTOR weights)"
        )


def _run_vln(args: argparse.Namespace) -> int:
    """``--scenario vln``: the airframe stress test of the VLN stack."""
    from jaxfly.sim import vln_report
    from jaxfly.sim.vln_sweep import VlnSweepConfig, run_vln_sweep

    # Flags left out take the config's defaults (lab, 30 s, "go to the trash bin", paper).
    given = {
        "scene": args.scene,
        "duration_s": args.duration,
        "instruction": args.instruction,
        "oracle": args.oracle,
    }
    config = VlnSweepConfig(
        policy=args.policy,
        airframes=args.airframes,
        layouts=args.initial_states,
        seed=args.seed,
        **{name: value for name, value in given.items() if value is not None},
    )
    progress, close = _progress_bar(
        not args.no_progress, f"sweep {config.policy}/vln {config.scene}", "period"
    )
    try:
        result = run_vln_sweep(config, progress)
    finally:
        close()
    paths = vln_report.write_all(result, args.out)
    s = result.summary
    print(
        f"{s['policy']} / vln {s['scene']}: success {s['success_rate']:.1%}, collisions "
        f"{s['crash_rate']:.1%}, {s['episodes_per_s']:.3g} episodes/s "
        f"({s['wall_s']:.2f} s + {s['compile_s']:.1f} s compile)"
    )
    _print_written(paths)
    return 0


def run(args: argparse.Namespace) -> int:
    """Runs the sweep and writes its outputs."""
    _check_flags(args)
    if args.scenario == VLN_SCENARIO:
        return _run_vln(args)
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
    progress, close = _progress_bar(
        not args.no_progress, f"sweep {args.policy}/{args.scenario}", "step"
    )  # one bar over every policy's run, in turn
    result = run_sweep(config, progress)
    close()
    import jax

    if jax.process_index() != 0:
        return 0  # every host computed; one writes
    paths = report.write_all(result, args.out)
    for name, policy_run in result.runs.items():
        s = policy_run.summary
        print(
            f"{name} / {args.scenario}: success {s['success_rate']:.1%}, crashes "
            f"{s['crash_rate']:.1%}, {s['env_steps_per_s']:.3g} env steps/s "
            f"({s['wall_s']:.2f} s + {policy_run.compile_s:.1f} s compile)"
        )
    _print_written(paths)
    return 0
