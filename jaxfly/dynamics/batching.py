"""Batch layouts: batch-first at the API, batch-last inside hot loops.

Airframes and states are exchanged with a *leading* batch axis. On the CPU, the analytic step is
~4x faster when every leaf keeps its batch axis *last* (each state component is then one
contiguous vector and XLA emits long elementwise loops), so rollouts convert once on entry and
once on exit with :func:`to_batch_last` / :func:`to_batch_first` and vmap with ``axis=-1``.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp


def to_batch_last(tree: Any) -> Any:
    """Moves the leading (batch) axis of every leaf to the end."""
    return jax.tree_util.tree_map(lambda x: jnp.moveaxis(x, 0, -1), tree)


def to_batch_first(tree: Any) -> Any:
    """Moves the trailing (batch) axis of every leaf to the front (undoes :func:`to_batch_last`)."""
    return jax.tree_util.tree_map(lambda x: jnp.moveaxis(x, -1, 0), tree)
