"""Small while-loop hoisting: the XLA_FLAGS edit, and that XLA:CPU compiles the loop whole."""

import os
import subprocess
import sys

import pytest

from jaxfly import xla_cpu

_PROBE = """
import jax, jax.numpy as jnp
loop = jax.jit(lambda x: jax.lax.fori_loop(0, 10, lambda i, c: jnp.sin(c), x))
text = loop.lower(jnp.ones(4096)).compile().as_text()  # 16 KiB: over the 1 KiB default
print("small_call" in text)
"""


def test_flag_is_added_and_merged_with_other_extra_options() -> None:
    assert xla_cpu.small_loop_flags("", 123) == (
        "--xla_backend_extra_options=xla_cpu_small_while_loop_byte_threshold=123"
    )
    merged = xla_cpu.small_loop_flags(
        "--xla_cpu_multi_thread_eigen=false --xla_backend_extra_options=a=1,"
        "xla_cpu_small_while_loop_byte_threshold=5",
        77,
    )
    assert merged == (
        "--xla_cpu_multi_thread_eigen=false "
        "--xla_backend_extra_options=a=1,xla_cpu_small_while_loop_byte_threshold=77"
    )


def test_opt_out_and_bad_threshold() -> None:
    env = {"JAXFLY_SMALL_LOOPS": "0"}
    assert not xla_cpu.hoist_small_loops(environ=env)
    assert "XLA_FLAGS" not in env
    with pytest.raises(ValueError, match="threshold_bytes"):
        xla_cpu.hoist_small_loops(-1, environ={})


@pytest.mark.parametrize("hoist", [False, True])
def test_xla_compiles_a_small_loop_into_one_call_only_when_asked(hoist: bool) -> None:
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    env["JAX_PLATFORMS"] = "cpu"
    if hoist:
        assert xla_cpu.hoist_small_loops(environ=env)
    out = subprocess.run(
        [sys.executable, "-c", _PROBE], env=env, capture_output=True, text=True, check=True
    )
    assert out.stdout.strip() == str(hoist)


_PLAN_PROBE = """
import jax, jax.numpy as jnp
from jaxfly.planner import ego, forest
from jaxfly.world.forest import DENSITIES
from jaxfly.planner.config import EgoConfig
cfg = EgoConfig()
probs = forest.forest_problems(jax.random.PRNGKey(0), DENSITIES["mid"], 1)
grid = forest.forest_grid(jax.tree_util.tree_map(lambda x: x[0], probs.scene))
req = ego.make_request(cfg, probs.start[0], probs.goal[0])
text = jax.jit(lambda g, r: ego.plan(cfg, g, r)).lower(grid, req).compile().as_text()
print(text.count(" while("), text.count('xla_cpu_small_call="true"'))
"""


def test_every_loop_of_one_plan_compiles_whole() -> None:
    # A library call anywhere in a loop (LAPACK, a sort, a matrix product XLA hands to
    # XNNPACK/YNNPACK) keeps that loop, and every loop around it, on the per-kernel runtime.
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    env["JAX_PLATFORMS"] = "cpu"
    assert xla_cpu.hoist_small_loops(environ=env)
    out = subprocess.run(
        [sys.executable, "-c", _PLAN_PROBE], env=env, capture_output=True, text=True, check=True
    )
    loops, hoisted = map(int, out.stdout.split())
    assert loops > 5 and hoisted == loops, out.stdout
