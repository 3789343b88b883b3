"""Conditionals that stay cheap under ``vmap`` when the branches share a large unbatched value.

``jax.vmap`` of a ``lax.cond`` with a batched predicate runs both branches and selects, and it
first broadcasts *every* operand of the cond to the batch, closed-over values included (JAX's
cond batching rule leaves undoing that to XLA). :func:`jaxfly.planner.batch.plan_batch` keeps
every problem's maps in one stack that all lanes read; a cond that reads them would copy the
whole stack once per lane (16,384 lanes x 16,384 maps), which XLA does not undo (the CPU: a
round change 15x slower at 64 lanes). With ``select`` the branches are called directly and
their results selected, the same computation vmap makes of a cond, with unbatched values left
unbatched. A single plan keeps ``lax.cond``, which runs only the branch taken.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
from jax import lax


def cond(
    select: bool,
    pred: jax.Array,
    true_fn: Callable[..., Any],
    false_fn: Callable[..., Any],
    *operands: Any,
) -> Any:
    """``lax.cond(pred, true_fn, false_fn, *operands)``, or both branches and a select.

    Args:
        select: Static. True: compute both branches and pick per element (for code that is
            vmapped over a batched ``pred``); False: ``lax.cond``.
        pred: Boolean scalar.
        true_fn: Branch for ``pred`` True.
        false_fn: Branch for ``pred`` False (same output structure).
        *operands: Passed to both branches.

    Returns:
        The taken branch's output.
    """
    if not select:
        return lax.cond(pred, true_fn, false_fn, *operands)
    taken, other = true_fn(*operands), false_fn(*operands)
    return jax.tree_util.tree_map(lambda a, b: jnp.where(pred, a, b), taken, other)
