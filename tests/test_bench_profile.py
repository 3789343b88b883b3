"""``jaxfly.bench.profile``: device time per op from a real ``jax.profiler`` trace."""

import json
import os
import subprocess
import sys
from typing import NamedTuple

from jaxfly.bench.profile import _leaves
from tests.policy_fixtures import shared_raptor_dir


class _Event(NamedTuple):
    start_ns: float
    duration_ns: float


def test_leaves_drop_the_thunks_that_span_others() -> None:
    # A loop thunk (0-100) running two bodies, then a lone thunk: only the three leaves count.
    loop, body_a, body_b, lone = _Event(0, 100), _Event(10, 30), _Event(50, 40), _Event(120, 5)
    assert _leaves([lone, body_b, loop, body_a]) == [body_a, body_b, lone]


# In a clean process: XLA:CPU runs a loop as thunks only when small-loop hoisting is off, and a
# bench earlier in the session may have turned it on for this one.
_PROBE = """
import json
import jax, jax.numpy as jnp
from jax import lax
from jaxfly.bench.profile import kernel_profile
fn = jax.jit(lambda x: lax.fori_loop(0, 7, lambda _, x: jnp.sin(x) @ x * 1e-3, x))
x = jnp.ones((64, 64))
jax.block_until_ready(fn(x))  # compiled before the traced call
print(json.dumps(kernel_profile(fn, x, top=None)))
"""


def test_kernel_profile_sums_a_loops_ops_over_its_iterations() -> None:
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    env["JAX_PLATFORMS"] = "cpu"
    out = subprocess.run(
        [sys.executable, "-c", _PROBE], env=env, capture_output=True, text=True, check=True
    )
    report = json.loads(out.stdout.strip().splitlines()[-1])
    assert report["events"] >= 7 and report["busy_ms"] > 0.0
    totals = [op["total_ms"] for op in report["top_ops"]]
    assert totals == sorted(totals, reverse=True)
    assert abs(sum(op["share"] for op in report["top_ops"]) - 1.0) < 1e-6  # all ops listed
    # The loop body's ops run once per iteration; the loop's own thunk is not counted on top.
    assert max(op["count"] for op in report["top_ops"]) == 7
    assert not any(op["op"].startswith("while") for op in report["top_ops"])


def test_bench_sweep_profile_splits_a_segment_over_jaxfly_modules(tmp_path) -> None:
    """``jaxfly bench sweep --profile``: one segment's device time by op and by module."""
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    env["JAX_PLATFORMS"] = "cpu"
    out = tmp_path / "sweep.json"
    checkpoint = str(shared_raptor_dir() / "raptor_checkpoint.h5")
    command = [sys.executable, "-m", "jaxfly", "--compile-cache", "off", "bench", "sweep"]
    command += ["--skip-reference", "--scale", "64", "--profile", "--checkpoint", checkpoint]
    subprocess.run([*command, "--out", str(out)], env=env, capture_output=True, check=True)
    profile = json.loads(out.read_text())["profile"]
    assert profile["airframes"] == 64 and profile["segment_steps"] == 50
    modules = profile["by_module_ms"]
    for module in ("jaxfly/dynamics/analytic.py", "jaxfly/sim/rollout.py"):
        assert modules[module] > 0.0, module
    assert abs(sum(modules.values()) - profile["busy_ms"]) < 1e-6 * profile["busy_ms"] + 1e-9
    assert abs(sum(profile["by_module_share"].values()) - 1.0) < 1e-6
