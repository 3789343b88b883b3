"""Dynamics throughput: jaxfly's analytic and MJX backends against l2f, in one run.

Each row steps ``batch`` sampled airframes (RAPTOR's distribution) for ``steps`` steps of 10 ms:
jaxfly runs one jitted ``lax.scan`` over the vmapped step per call (``env_steps_per_s``) and one
jitted call per step (``step_latency_us``, the dispatch-bound onboard-style figure); l2f steps its
compiled ``vectorN`` batch from Python, one call per step. ``compile_s`` is the first call.
"""

from __future__ import annotations

import argparse
from typing import Any

from jaxfly.bench.common import (
    device_description,
    latency_samples_us,
    median,
    parse_list,
    print_table,
    time_first_call,
    time_repeated,
    write_report,
)

BACKENDS = ("analytic", "mjx", "l2f")
COLUMNS = ("backend", "batch", "env_steps_per_s", "step_latency_us", "compile_s", "vs_l2f")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Adds this benchmark's options."""
    parser.add_argument("--backend", default="analytic,mjx,l2f", help="comma list of analytic, mjx, l2f")
    parser.add_argument("--batch", default="1,64,1024,4096", help="comma list of batch sizes")
    parser.add_argument("--steps", type=int, default=100, help="10 ms steps per scanned call")
    parser.add_argument("--min-seconds", type=float, default=1.0, help="minimum timing window per row")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--json", default=None, help="write the report here")


def _jaxfly_row(name: str, batch: int, steps: int, seed: int, min_seconds: float) -> dict[str, Any]:
    import jax

    from jaxfly.dynamics import hover_state, sample_airframes
    from jaxfly.dynamics.backends import build, vmap_init, vmap_step

    airframes = sample_airframes(jax.random.key(seed), batch)
    backend, params = build(name, airframes)
    states = vmap_init(backend, params, jax.vmap(hover_state)(airframes))
    # Hover plus a fixed per-airframe offset: real motor dynamics, no drift to NaN within a call.
    actions = jax.vmap(lambda af: af.hover_action())(airframes) + 0.01
    batched_step = vmap_step(backend, params)

    @jax.jit
    def rollout(states):
        return jax.lax.scan(lambda s, _: (batched_step(params, s, actions), None), states, None, length=steps)[0]

    single = jax.jit(batched_step)
    compile_s = time_first_call(lambda: rollout(states))
    elapsed, calls = time_repeated(lambda: rollout(states), min_seconds=min_seconds)
    single(params, states, actions)  # compile outside the latency samples
    latencies = latency_samples_us(lambda: single(params, states, actions), samples=30)
    return {
        "backend": name,
        "batch": batch,
        "env_steps_per_s": batch * steps * calls / elapsed,
        "step_latency_us": median(latencies),
        "compile_s": compile_s,
    }


def _l2f_row(batch: int, steps: int, seed: int, min_seconds: float) -> dict[str, Any]:
    import jax
    import numpy as np

    from jaxfly.dynamics import sample_airframes
    from jaxfly.dynamics.l2f_reference import L2FBatch

    sim = L2FBatch(batch, seed=seed)
    airframes = sample_airframes(jax.random.key(seed), batch)
    sim.set_airframes(airframes)
    actions = np.asarray(jax.vmap(lambda af: af.hover_action())(airframes) + 0.01, np.float32)

    def run() -> None:
        for _ in range(steps):
            sim.step(actions)

    elapsed, calls = time_repeated(run, min_seconds=min_seconds)
    latencies = latency_samples_us(lambda: sim.step(actions), samples=30)
    return {
        "backend": "l2f",
        "batch": batch,
        "env_steps_per_s": batch * steps * calls / elapsed,
        "step_latency_us": median(latencies),
        "compile_s": 0.0,
    }


def run(args: argparse.Namespace) -> int:
    """Runs the benchmark; prints the table and writes the JSON report."""
    backends = parse_list(args.backend)
    unknown = sorted(set(backends) - set(BACKENDS))
    if unknown:
        raise ValueError(f"unknown backend(s) {unknown}; choose from {', '.join(BACKENDS)}")
    batches = parse_list(args.batch, int)
    if args.steps < 1 or min(batches) < 1:
        raise ValueError("--steps and every --batch must be >= 1")
    rows = []
    for batch in batches:
        for name in backends:
            if name == "l2f":
                rows.append(_l2f_row(batch, args.steps, args.seed, args.min_seconds))
            else:
                rows.append(_jaxfly_row(name, batch, args.steps, args.seed, args.min_seconds))
            print_table(rows[-1:], COLUMNS)
    reference = {r["batch"]: r["env_steps_per_s"] for r in rows if r["backend"] == "l2f"}
    for row in rows:
        ref = reference.get(row["batch"])
        row["vs_l2f"] = row["env_steps_per_s"] / ref if ref else None
    report = {"device": device_description(), "steps": args.steps, "rows": rows}
    print(f"\ndevice: {report['device']}")
    print_table(rows, COLUMNS)
    write_report(args.json, report)
    return 0
