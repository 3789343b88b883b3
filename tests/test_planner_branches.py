"""jaxfly.planner.numerics.branches: a cond that vmap does not turn into copies of shared values."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax import lax

from jaxfly.planner.numerics import branches

SHARED = jnp.arange(4 * 50, dtype=jnp.float32).reshape(4, 50)  # stands in for a stack of maps


def _lookup(select: bool, pred: jax.Array, i: jax.Array) -> jax.Array:
    return branches.cond(select, pred, lambda k: SHARED[k % 4, k], lambda k: -k * 1.0, i)


@pytest.mark.parametrize("select", [False, True])
def test_both_forms_equal_lax_cond(select: bool) -> None:
    preds = jnp.asarray([True, False, True, False, False])
    idx = jnp.arange(5) * 7
    want = jax.vmap(lambda p, i: lax.cond(p, lambda k: SHARED[k % 4, k], lambda k: -k * 1.0, i))(
        preds, idx
    )
    got = jax.jit(jax.vmap(lambda p, i: _lookup(select, p, i)))(preds, idx)
    np.testing.assert_array_equal(got, want)
    assert float(_lookup(select, jnp.asarray(True), jnp.asarray(9))) == float(SHARED[1, 9])


def _shapes(jaxpr: jax.core.ClosedJaxpr) -> set:
    shapes = set()
    for eqn in jaxpr.jaxpr.eqns:
        shapes |= {tuple(v.aval.shape) for v in eqn.outvars if hasattr(v.aval, "shape")}
    return shapes


def test_select_leaves_the_shared_value_unbroadcast_under_vmap() -> None:
    # jax.vmap(lax.cond) with a batched predicate broadcasts every operand of the cond, the
    # closed-over SHARED included: one copy per lane. The select form must not.
    lanes = 3
    preds, idx = jnp.ones(lanes, bool), jnp.arange(lanes)
    copied = (lanes, *SHARED.shape)
    with_cond = jax.make_jaxpr(jax.vmap(lambda p, i: _lookup(False, p, i)))(preds, idx)
    with_select = jax.make_jaxpr(jax.vmap(lambda p, i: _lookup(True, p, i)))(preds, idx)
    assert copied in _shapes(with_cond)  # the behaviour being worked around
    assert copied not in _shapes(with_select)
