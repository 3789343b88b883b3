"""Dynamics throughput: jaxfly's analytic and MJX backends against l2f, in one run.

Each row steps ``batch`` sampled airframes (RAPTOR's distribution) for ``steps`` steps of 10 ms:
jaxfly runs one jitted ``lax.scan`` over the vmapped step per call (``env_steps_per_s``) and one
jitted call per step (``step_latency_us``, the dispatch-bound onboard-style figure); l2f steps its
compiled ``vectorN`` batch from Python, one call per step. ``compile_s`` is the first call.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from collections.abc import Callable
from typing import Any

import jax
import numpy as np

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
from jaxfly.dynamics import hover_state, index_airframe, sample_airframes
from jaxfly.dynamics.backends import build, from_layout, to_layout, vmap_init, vmap_step_in_layout
from jaxfly.dynamics.l2f_json import airframe_to_l2f, l2f_template
from jaxfly.dynamics.l2f_reference import L2F_BATCH_SIZES

BACKENDS = ("analytic", "mjx", "l2f")
# vmapped mjx.step on XLA:CPU can hang at >= ~3072 worlds.
MJX_CPU_MAX_BATCH = 2048
COLUMNS = (
    "backend",
    "batch",
    "threads",
    "env_steps_per_s",
    "step_latency_us",
    "compile_s",
    "vs_l2f",
)
COLUMNS_CHECK = (*COLUMNS, "max_dev_vs_analytic_m")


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
        default="0",
        help="comma list of OpenMP thread counts for l2f (0: its default, all cores), e.g. 1,2: "
        "every count gets a row and vs_l2f compares with the fastest of them",
    )
    parser.add_argument(
        "--no-check",
        action="store_true",
        help="skip the MJX rows' comparison with the analytic model (max position difference "
        "after --steps)",
    )
    parser.add_argument("--json", default=None, help="write the report here")


def _problem(batch: int, seed: int) -> tuple[Any, Any, Any]:
    """Sampled airframes, hover states and fixed actions (hover plus a per-rotor offset)."""
    airframes = sample_airframes(jax.random.key(seed), batch)
    offset = jax.random.uniform(jax.random.key(seed + 1), (batch, 4), minval=-0.02, maxval=0.02)

    @jax.jit
    def states_and_actions(airframes: Any, offset: jax.Array) -> tuple[Any, jax.Array]:
        hover = jax.vmap(lambda af: af.hover_action())(airframes)
        return jax.vmap(hover_state)(airframes), hover + 0.01 + offset

    return (airframes, *states_and_actions(airframes, offset))


def _rollout_fn(name: str, airframes: Any, steps: int) -> tuple[Callable, tuple]:
    """A jitted ``steps``-step scan of the backend's batched step and its arguments (in layout)."""
    backend, params_first = build(name, airframes)
    batched_step = vmap_step_in_layout(backend, params_first)

    # Everything is an argument, not a closed-over constant: XLA would otherwise embed (and
    # constant-fold) the batch into the program.
    @jax.jit
    def rollout(params: Any, states: Any, actions: Any) -> Any:
        body = lambda s, _: (batched_step(params, s, actions), None)  # noqa: E731
        return jax.lax.scan(body, states, None, length=steps)[0]

    def setup(states: Any) -> Any:
        return to_layout(backend, vmap_init(backend, params_first, states))

    init = jax.jit(setup)
    return backend, batched_step, rollout, init, to_layout(backend, params_first)


def _jaxfly_row(
    name: str, batch: int, steps: int, seed: int, min_seconds: float, check: bool
) -> dict[str, Any]:

    airframes, states0, actions0 = _problem(batch, seed)
    backend, batched_step, rollout, init, params = _rollout_fn(name, airframes, steps)
    # The backend's preferred layout is set up once, outside the timed calls.
    states = init(states0)
    actions = to_layout(backend, actions0)
    single = jax.jit(batched_step)
    compile_s = time_first_call(lambda: rollout(params, states, actions))
    elapsed, calls = time_repeated(
        lambda: rollout(params, states, actions), min_seconds=min_seconds
    )
    single(params, states, actions)  # compile outside the latency samples
    latencies = latency_samples_us(lambda: single(params, states, actions), samples=30)
    row = {
        "backend": name,
        "batch": batch,
        "env_steps_per_s": batch * steps * calls / elapsed,
        "step_latency_us": median(latencies),
        "compile_s": compile_s,
    }
    if check and name != "analytic":
        # The same flight in the analytic model: the largest position difference after `steps`.
        ours = from_layout(backend, rollout(params, states, actions))
        ours = jax.vmap(backend.observe)(ours).position
        a_backend, _, a_rollout, a_init, a_params = _rollout_fn("analytic", airframes, steps)
        ref = a_rollout(a_params, a_init(states0), to_layout(a_backend, actions0))
        ref = from_layout(a_backend, ref).position
        row["max_dev_vs_analytic_m"] = float(np.max(np.abs(np.asarray(ours) - np.asarray(ref))))
        row["sim_time_s"] = steps * 0.01
    return row


def _l2f_row(batch: int, steps: int, seed: int, min_seconds: float, threads: int) -> dict[str, Any]:
    """Times l2f on the same sampled airframes, in a clean child process (see l2f_worker)."""
    if batch not in L2F_BATCH_SIZES:
        raise ValueError(f"l2f is compiled for batch sizes {L2F_BATCH_SIZES}; {batch} is not one")
    airframes, _, actions = _problem(batch, seed)
    template = l2f_template()
    docs = [airframe_to_l2f(index_airframe(airframes, i), template) for i in range(batch)]
    actions = np.asarray(actions, np.float32)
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


def _columns(rows: list[dict[str, Any]]) -> tuple[str, ...]:
    return COLUMNS_CHECK if any("max_dev_vs_analytic_m" in r for r in rows) else COLUMNS


def _on_cpu() -> bool:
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
    threads_list = parse_list(args.l2f_threads, int)
    for batch in batches:
        for name in backends:
            if name == "mjx" and batch > MJX_CPU_MAX_BATCH and _on_cpu():
                print(
                    f"skipping mjx at batch {batch}: vmapped mjx.step can hang on XLA:CPU above "
                    f"{MJX_CPU_MAX_BATCH} worlds (run it on a GPU)"
                )
                continue
            if name == "l2f":
                for threads in threads_list:
                    rows.append(_l2f_row(batch, args.steps, args.seed, args.min_seconds, threads))
            else:
                row = _jaxfly_row(
                    name, batch, args.steps, args.seed, args.min_seconds, not args.no_check
                )
                rows.append(row)
            print_table(rows[-1:] if name != "l2f" else rows[-len(threads_list) :], _columns(rows))
            write_report(args.json, {"steps": args.steps, "rows": rows})  # partial results
    reference: dict[int, float] = {}  # the fastest l2f row of each batch
    for r in rows:
        if r["backend"] == "l2f":
            reference[r["batch"]] = max(reference.get(r["batch"], 0.0), r["env_steps_per_s"])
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
    print_table(rows, _columns(rows))
    write_report(args.json, report)
    return 0
