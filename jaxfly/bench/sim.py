"""Dynamics throughput: jaxfly's analytic and MJX backends against l2f, in one run.

Each row steps ``batch`` sampled airframes (RAPTOR's distribution) for ``steps`` steps of 10 ms:
jaxfly runs one jitted ``lax.scan`` over the vmapped step per call (``env_steps_per_s``) and one
jitted call per step (``step_latency_us``, the dispatch-bound onboard-style figure); l2f steps its
compiled ``vectorN`` batch from Python, one call per step. ``compile_s`` is the first call.
"""

from __future__ import annotations

import argparse
from typing import Any

from jaxfly import compile_cache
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
# vmapped mjx.step on XLA:CPU can hang at >= ~3072 worlds.
MJX_CPU_MAX_BATCH = 2048
COLUMNS = ("backend", "batch", "env_steps_per_s", "step_latency_us", "compile_s", "vs_l2f")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Adds this benchmark's options."""
    parser.add_argument(
        "--backend", default="analytic,mjx,l2f", help="comma list of analytic, mjx, l2f"
    )
    parser.add_argument("--batch", default="1,64,1024,4096", help="comma list of batch sizes")
    parser.add_argument("--steps", type=int, default=100, help="10 ms steps per scanned call")
    parser.add_argument(
        "--min-seconds", type=float, default=1.0, help="minimum timing window per row"
    )
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument(
        "--l2f-threads",
        type=int,
        default=0,
        help="OpenMP threads for l2f (0: its default, all cores)",
    )
    parser.add_argument("--json", default=None, help="write the report here")


def _jaxfly_row(name: str, batch: int, steps: int, seed: int, min_seconds: float) -> dict[str, Any]:
    import jax

    from jaxfly.dynamics import hover_state, sample_airframes
    from jaxfly.dynamics.backends import build, to_layout, vmap_init, vmap_step_in_layout

    airframes = sample_airframes(jax.random.key(seed), batch)
    backend, params_first = build(name, airframes)
    states = vmap_init(backend, params_first, jax.vmap(hover_state)(airframes))
    # Hover plus a fixed per-airframe offset: real motor dynamics, no drift to NaN within a call.
    actions = jax.vmap(lambda af: af.hover_action())(airframes) + 0.01
    batched_step = vmap_step_in_layout(backend, params_first)
    # The backend's preferred layout is set up once, outside the timed calls.
    params, states, actions = (to_layout(backend, t) for t in (params_first, states, actions))

    # Everything is an argument, not a closed-over constant: XLA would otherwise embed (and
    # constant-fold) the batch into the program.
    @jax.jit
    def rollout(params: Any, states: Any, actions: Any) -> Any:
        body = lambda s, _: (batched_step(params, s, actions), None)  # noqa: E731
        return jax.lax.scan(body, states, None, length=steps)[0]

    single = jax.jit(batched_step)
    compile_s = time_first_call(lambda: rollout(params, states, actions))
    elapsed, calls = time_repeated(
        lambda: rollout(params, states, actions), min_seconds=min_seconds
    )
    single(params, states, actions)  # compile outside the latency samples
    latencies = latency_samples_us(lambda: single(params, states, actions), samples=30)
    return {
        "backend": name,
        "batch": batch,
        "env_steps_per_s": batch * steps * calls / elapsed,
        "step_latency_us": median(latencies),
        "compile_s": compile_s,
    }


def _l2f_row(batch: int, steps: int, seed: int, min_seconds: float, threads: int) -> dict[str, Any]:
    """Times l2f on the same sampled airframes, in a clean child process (see l2f_worker)."""
    import json
    import os
    import subprocess
    import sys
    import tempfile

    import jax
    import numpy as np

    from jaxfly.dynamics import index_airframe, sample_airframes
    from jaxfly.dynamics.l2f_json import airframe_to_l2f, l2f_template
    from jaxfly.dynamics.l2f_reference import L2F_BATCH_SIZES

    if batch not in L2F_BATCH_SIZES:
        raise ValueError(f"l2f is compiled for batch sizes {L2F_BATCH_SIZES}; {batch} is not one")
    airframes = sample_airframes(jax.random.key(seed), batch)
    template = l2f_template()
    docs = [airframe_to_l2f(index_airframe(airframes, i), template) for i in range(batch)]
    actions = np.asarray(jax.vmap(lambda af: af.hover_action())(airframes) + 0.01, np.float32)
    env = dict(os.environ, OMP_NUM_THREADS=str(threads)) if threads > 0 else dict(os.environ)
    with tempfile.NamedTemporaryFile("w", suffix=".json") as f:
        json.dump({"documents": docs, "actions": actions.tolist()}, f)
        f.flush()
        worker = "jaxfly.bench.l2f_worker"
        cmd = [sys.executable, "-m", worker, f.name, str(steps), str(min_seconds)]
        result = subprocess.run(cmd, capture_output=True, text=True, env=env, check=False)
    if result.returncode != 0:
        raise RuntimeError(f"l2f timing failed:\n{result.stderr[-2000:]}")
    return json.loads(result.stdout.strip().splitlines()[-1])


def _on_cpu() -> bool:
    import jax

    return jax.devices()[0].platform == "cpu"


def _available(backends: list[str]) -> list[str]:
    """Drops l2f (with a note) when it is not installed, so the default command always runs."""
    if "l2f" in backends:
        try:
            import l2f  # noqa: F401
        except ImportError:
            print("l2f is not installed (pip install 'jaxfly[test]'): no reference rows, no ratio")
            return [b for b in backends if b != "l2f"]
    return backends


def run(args: argparse.Namespace) -> int:
    """Runs the benchmark; prints the table and writes the JSON report."""
    backends = parse_list(args.backend)
    unknown = sorted(set(backends) - set(BACKENDS))
    if unknown:
        raise ValueError(f"unknown backend(s) {unknown}; choose from {', '.join(BACKENDS)}")
    batches = parse_list(args.batch, int)
    if args.steps < 1 or min(batches) < 1:
        raise ValueError("--steps and every --batch must be >= 1")
    backends = _available(backends)
    rows = []
    for batch in batches:
        for name in backends:
            if name == "mjx" and batch > MJX_CPU_MAX_BATCH and _on_cpu():
                print(
                    f"skipping mjx at batch {batch}: vmapped mjx.step can hang on XLA:CPU above "
                    f"{MJX_CPU_MAX_BATCH} worlds (run it on a GPU)"
                )
                continue
            if name == "l2f":
                row = _l2f_row(batch, args.steps, args.seed, args.min_seconds, args.l2f_threads)
                rows.append(row)
            else:
                rows.append(_jaxfly_row(name, batch, args.steps, args.seed, args.min_seconds))
            print_table(rows[-1:], COLUMNS)
    reference = {r["batch"]: r["env_steps_per_s"] for r in rows if r["backend"] == "l2f"}
    for row in rows:
        ref = reference.get(row["batch"])
        row["vs_l2f"] = row["env_steps_per_s"] / ref if ref else None
    report = {
        "device": device_description(),
        "compile_cache": compile_cache.in_use(),
        "steps": args.steps,
        "rows": rows,
    }
    print(f"\ndevice: {report['device']}")
    print_table(rows, COLUMNS)
    write_report(args.json, report)
    return 0
