"""Sweep benchmark: jaxfly's RAPTOR recovery sweep against foundation-policy + l2f, and scaling.

Part 1 (``--airframes``, default 4096): the 5 s RAPTOR ``recover`` sweep in jaxfly and the same
work in foundation-policy (NumPy) + l2f (C++, OpenMP) in the same run: same airframes, same
l2f-sampled initial states, same crash predicates and metrics. Reported: both wall times
(jaxfly's compile time apart), their ratio (target <= 0.5) and both success rates.

``--first-run`` adds the default ``jaxfly sweep`` of ``--airframes`` in fresh processes, cold (an
empty compile cache) and warm (the cache the cold run left): targets <= 0.25x and <= 0.15x of the
reference's time in the same run.

Part 2 (``--scale``): closed-loop policy steps per second of the jaxfly sweep for growing airframe
counts (one H100: up to >= 1M airframes, target >= 1e9 steps/s); ``--variants`` times variants of
the closed loop instead (network evaluation, unroll, layout, ablations: where the time goes).

Part 3 (``--scaling-devices 1,2,4,8``, optional): weak scaling over the local devices with
``--per-device`` airframes on each (target: >= 90 % efficiency at >= 1M airframes per GPU);
efficiency = steps/s on d devices / (d x steps/s on 1 device).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import subprocess
import sys
import tempfile
import time

import jax
import jax.numpy as jnp

from jaxfly import compile_cache
from jaxfly.bench.common import device_description, parse_list, print_table, write_report
from jaxfly.bench.fidelity import compare
from jaxfly.bench.profile import hlo_sources, kernel_profile, time_by_module
from jaxfly.dynamics.backends import get_backend
from jaxfly.policy.registry import get_policy
from jaxfly.sim.scenarios import get_scenario
from jaxfly.sim.sweep import SweepConfig, compile_episodes, run_episodes, run_sweep, sample_problem
from jaxfly.sim.sweep_loop import place_batch


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Benchmark options."""
    parser.add_argument(
        "--airframes",
        type=int,
        default=4096,
        help="airframes of the head-to-head against l2f (4096)",
    )
    parser.add_argument(
        "--scale",
        default="1024,4096",
        help="comma-separated airframe counts for the steps/s scaling "
        "(GPU: e.g. 4096,65536,262144,1048576)",
    )
    parser.add_argument("--devices", default="1", help="'all' or a count (sharded sweep)")
    parser.add_argument(
        "--skip-reference", action="store_true", help="skip the l2f head-to-head (scaling only)"
    )
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument(
        "--checkpoint", default=None, help="RAPTOR checkpoint.h5 (default: foundation-policy's)"
    )
    parser.add_argument(
        "--scaling-devices",
        default=None,
        help="comma-separated device counts for weak scaling, e.g. 1,2,4,8",
    )
    parser.add_argument(
        "--per-device",
        type=int,
        default=1048576,
        help="airframes per device in the weak-scaling runs (1048576)",
    )
    parser.add_argument(
        "--variants",
        default=None,
        help="closed-loop variants at every --scale count, comma-separated "
        "NETWORK/UNROLL[/LAYOUT][/ABLATION]: NETWORK auto|dense|fused|unrolled|staged, LAYOUT "
        "last|first|auto (the drone axis), ABLATION no_policy (a fixed "
        "action) or no_dynamics (the state stands still): where the time goes",
    )
    parser.add_argument(
        "--first-run",
        action="store_true",
        help="also time the default `jaxfly sweep` (--airframes) in fresh processes: once with an "
        "empty compile cache (cold), once with the cache it left (warm)",
    )
    parser.add_argument(
        "--profile",
        action="store_true",
        help="also run one segment of the default closed loop at the largest --scale count under "
        "jax.profiler: device time per op and per jaxfly module (policy, dynamics, loop); on a "
        "GPU set XLA_FLAGS=--xla_gpu_enable_command_buffer= to see every kernel by its op",
    )
    parser.add_argument("--out", default=None, help="write the JSON report here")


def _scaling_row(n: int, args: argparse.Namespace, devices: str | None = None) -> dict:
    result = run_sweep(
        SweepConfig(
            airframes=n, seed=args.seed, devices=devices or args.devices, checkpoint=args.checkpoint
        )
    )
    s = result.summary
    return {
        "airframes": n,
        "steps": result.n_steps,
        "wall_s": s["wall_s"],
        "compile_s": result.compile_s,
        "policy_steps_per_s": s["env_steps_per_s"],
        "success_rate": s["success_rate"],
        "devices": result.n_devices,
    }


def _profile_row(n: int, args: argparse.Namespace) -> dict:
    """One ``advance`` segment of the default sweep's loop under the profiler, by op and module."""
    config = SweepConfig(airframes=n, seed=args.seed, checkpoint=args.checkpoint)
    scenario = get_scenario(config.scenario)
    policy, shared = get_policy("raptor", checkpoint=args.checkpoint)
    backend = get_backend("analytic")
    airframes, states = sample_problem(config, scenario)
    programs = compile_episodes(policy, shared, backend, scenario, airframes, states, args.devices)
    world, placed, weights, initial = place_batch(programs, airframes, states)
    carry = programs.start(world, placed, weights, initial)
    carry = programs.advance(world, placed, weights, carry)  # once first: nothing left to load
    start = time.perf_counter()
    carry = jax.block_until_ready(programs.advance(world, placed, weights, carry))
    segment_s = time.perf_counter() - start
    profile = kernel_profile(programs.advance, world, placed, weights, carry, top=None)
    by_module = time_by_module(profile, hlo_sources(programs.advance.as_text()))
    busy = profile["busy_ms"]
    return {
        "airframes": n,
        "segment_steps": programs.segment,
        "segment_s": segment_s,
        "busy_ms": busy,
        "kernels": profile["events"],
        "by_module_ms": by_module,
        "by_module_share": {k: v / busy for k, v in by_module.items()} if busy else {},
        "top_ops": profile["top_ops"][:15],
    }


ABLATIONS = ("none", "no_policy", "no_dynamics")


def _variant(text: str) -> dict:
    parts = text.split("/")
    network = parts[0]
    unroll = int(parts[1]) if len(parts) > 1 else 1
    layout = parts[2] if len(parts) > 2 else "last"
    ablation = parts[3] if len(parts) > 3 else "none"
    if layout not in ("last", "first", "auto") or ablation not in ABLATIONS:
        raise ValueError(f"--variants: bad variant {text!r} (NETWORK/UNROLL[/LAYOUT][/ABLATION])")
    return {"network": network, "unroll": unroll, "layout": layout, "ablation": ablation}


def _variant_row(n: int, args: argparse.Namespace, variant: dict) -> dict:
    """One closed-loop variant (see ``--variants``) on the default sweep's problem."""
    config = SweepConfig(airframes=n, seed=args.seed, checkpoint=args.checkpoint)
    scenario = get_scenario(config.scenario)
    policy, shared = get_policy("raptor", checkpoint=args.checkpoint)
    policy = dataclasses.replace(
        policy, config=dataclasses.replace(policy.config, network=variant["network"])
    )
    backend = get_backend("analytic")
    if variant["ablation"] == "no_policy":
        policy = dataclasses.replace(
            policy, step=lambda cfg, p, carry, state, sp: (carry, jnp.zeros_like(state.rotor_state))
        )
    elif variant["ablation"] == "no_dynamics":
        backend = backend._replace(
            step=lambda p, state, action: state.replace(rotor_state=jnp.clip(action, 0.0, 1.0))
        )
    airframes, states = sample_problem(config, scenario)
    run = run_episodes(
        policy,
        shared,
        backend,
        scenario,
        airframes,
        states,
        args.devices,
        unroll=variant["unroll"],
        layout=variant["layout"],
    )
    return {
        **variant,
        "airframes": n,
        "wall_s": run.wall_s,
        "compile_s": run.compile_s,
        "policy_steps_per_s": n * run.n_steps / run.wall_s,
        "step_ns_per_drone": run.wall_s / (n * run.n_steps) * 1e9,
    }


def _first_run_child(argv: list[str]) -> int:
    """In a fresh process: the default sweep (``airframes``, ``cache dir``); prints its times."""
    start = time.perf_counter()
    n, cache = int(argv[0]), argv[1]
    compile_cache.configure(cache, min_compile_s=0.0)

    imported = time.perf_counter()
    result = run_sweep(SweepConfig(airframes=n, checkpoint=argv[2] if len(argv) > 2 else None))
    done = time.perf_counter()
    times = {
        "import_s": imported - start,
        "sweep_s": done - imported,
        "compile_s": result.compile_s,
        "rollout_s": result.summary["wall_s"],
        "success_rate": result.summary["success_rate"],
    }
    print(json.dumps(times))
    return 0


def first_run(n: int, checkpoint: str | None) -> dict:
    """The default sweep from a cold start (empty compile cache), then warm (its cache).

    Each run is a fresh process; ``sweep_s`` is ``run_sweep`` (sampling, compilation, rollout)
    after the imports, ``process_s`` the whole process, interpreter start and imports included.
    """
    out: dict = {"airframes": n}
    with tempfile.TemporaryDirectory() as cache:
        for name in ("cold", "warm"):
            cmd = [sys.executable, "-m", "jaxfly.bench.sweep", str(n), cache]
            cmd += [checkpoint] if checkpoint else []
            start = time.perf_counter()
            done = subprocess.run(cmd, capture_output=True, text=True, check=False)
            if done.returncode != 0:
                raise RuntimeError(f"the {name} sweep failed:\n{done.stderr[-2000:]}")
            times = json.loads(done.stdout.strip().splitlines()[-1])
            out[name] = {**times, "process_s": time.perf_counter() - start}
    return out


def run(args: argparse.Namespace) -> int:
    """Runs both parts, prints tables, writes the JSON report."""
    report: dict = {
        "benchmark": "sweep",
        "device": device_description(),
        "compile_cache": compile_cache.in_use(),
    }
    if not args.skip_reference:
        head = compare(
            args.airframes, seed=args.seed, checkpoint=args.checkpoint, devices=args.devices
        )
        head["ratio_jaxfly_over_l2f"] = head["wall_s_jaxfly"] / head["wall_s_l2f"]
        head["ratio_with_compile"] = (head["wall_s_jaxfly"] + head["compile_s_jaxfly"]) / head[
            "wall_s_l2f"
        ]
        report["head_to_head"] = head
        if args.first_run:
            first = first_run(args.airframes, args.checkpoint)
            for name in ("cold", "warm"):
                first[f"ratio_{name}"] = first[name]["sweep_s"] / head["wall_s_l2f"]
            report["first_run"] = first
            print(json.dumps(first, indent=1))
        print_table(
            [head],
            [
                "airframes",
                "wall_s_jaxfly",
                "compile_s_jaxfly",
                "wall_s_l2f",
                "ratio_jaxfly_over_l2f",
                "success_rate_jaxfly",
                "success_rate_l2f",
            ],
        )
    if args.variants:
        variants = [_variant(v) for v in parse_list(args.variants)]
        columns = ("airframes", "network", "unroll", "layout", "ablation", "wall_s", "compile_s")
        columns = (*columns, "policy_steps_per_s")
        report["variants"] = []
        for n in parse_list(args.scale, int):
            for v in variants:
                report["variants"].append(_variant_row(n, args, v))
                print_table(report["variants"][-1:], columns)
                write_report(args.out, report)  # partial results survive a time limit
        print_table(report["variants"], columns)
    else:
        rows = [_scaling_row(n, args) for n in parse_list(args.scale, int)]
        report["scaling"] = rows
        print_table(
            rows,
            [
                "airframes",
                "steps",
                "wall_s",
                "compile_s",
                "policy_steps_per_s",
                "success_rate",
                "devices",
            ],
        )
    if args.profile:
        report["profile"] = _profile_row(max(parse_list(args.scale, int)), args)
        print(json.dumps({k: v for k, v in report["profile"].items() if k != "top_ops"}, indent=1))
    if args.scaling_devices:
        weak = [
            _scaling_row(d * args.per_device, args, str(d))
            for d in parse_list(args.scaling_devices, int)
        ]
        base = next((r["policy_steps_per_s"] for r in weak if r["devices"] == 1), None)
        for row in weak:
            row["efficiency"] = (
                row["policy_steps_per_s"] / (row["devices"] * base) if base else None
            )
        report["weak_scaling"] = weak
        print_table(weak, ["devices", "airframes", "wall_s", "policy_steps_per_s", "efficiency"])
    write_report(args.out, report)
    return 0


if __name__ == "__main__":
    raise SystemExit(_first_run_child(sys.argv[1:]))
