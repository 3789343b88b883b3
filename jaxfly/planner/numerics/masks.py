"""Index queries on short boolean masks, written without cumulative operations.

The segment detectors ask "nearest flagged index before/after each entry" and "positions of the
first k flagged entries" of masks of 32 (control points) to ~400 (polygon samples) entries.
``lax.cummax``/``jnp.cumsum`` answer that, but XLA:CPU lowers each of them to a log-depth chain
of about eight reduce-window kernels (~20 us per call for a single plan, which pays XLA:CPU's
per-kernel cost for each); a planner round asked ~10 of them. The forms here are one fused
kernel each: a triangular masked reduction (O(n^2), for the 32-entry masks), a few shifted
copies (fixed-width windows), or k sequential min-reductions (k = 4 segments).

:func:`first_index` and :func:`argmin` stand in for ``jnp.argmax``/``jnp.argmin``: those are a
variadic (value, index) reduction, which XLA:CPU compiles to a scalar loop (~4.4 us for 32
entries inside one compiled plan, against ~1 us for a plain min-reduction).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp


def shift(x: jax.Array, k: int, fill: bool | int | float) -> jax.Array:
    """``y[i] = x[i - k]`` along axis 0 (k > 0 shifts right, k < 0 left), ``fill`` outside."""
    if k == 0:
        return x
    pad = jnp.full((abs(k),) + x.shape[1:], fill, x.dtype)
    return jnp.concatenate([pad, x[:-k]]) if k > 0 else jnp.concatenate([x[-k:], pad])


def nearest_before(flags: jax.Array, inclusive: bool = False) -> jax.Array:
    """Largest index ``j < i`` (``<=`` if ``inclusive``) with ``flags[j]``, else -1; int32 (n,)."""
    n = flags.shape[0]
    idx = jnp.arange(n)
    earlier = idx[None, :] <= idx[:, None] if inclusive else idx[None, :] < idx[:, None]
    return jnp.max(jnp.where(earlier & flags[None, :], idx[None, :], -1), axis=1)


def nearest_after(flags: jax.Array, inclusive: bool = False) -> jax.Array:
    """Smallest index ``j > i`` (``>=`` if ``inclusive``) with ``flags[j]``, else n; int32 (n,)."""
    n = flags.shape[0]
    idx = jnp.arange(n)
    later = idx[None, :] >= idx[:, None] if inclusive else idx[None, :] > idx[:, None]
    return jnp.min(jnp.where(later & flags[None, :], idx[None, :], n), axis=1)


def first_true(flags: jax.Array, count: int) -> tuple[jax.Array, jax.Array]:
    """Positions of the first ``count`` True entries (0 where missing) and whether each exists."""
    n = flags.shape[0]
    idx = jnp.arange(n)
    positions, found = [], []
    last = jnp.asarray(-1)
    for _ in range(count):
        last = jnp.min(jnp.where(flags & (idx > last), idx, n))
        positions.append(jnp.where(last < n, last, 0))
        found.append(last < n)
    return jnp.stack(positions), jnp.stack(found)


def all_so_far(flags: jax.Array) -> jax.Array:
    """``out[k] = flags[0] & ... & flags[k]`` for a short static length (a cumulative AND)."""
    out, acc = [], jnp.asarray(True)
    for k in range(flags.shape[0]):
        acc = acc & flags[k]
        out.append(acc)
    return jnp.stack(out)


def first_index(flags: jax.Array, axis: int = 0, missing: int = 0) -> jax.Array:
    """Index of the first True along ``axis``; ``missing`` where there is none (0: ``argmax``)."""
    n = flags.shape[axis]
    shape = [1] * flags.ndim
    shape[axis] = n
    idx = jnp.arange(n, dtype=jnp.int32).reshape(shape)
    first = jnp.min(jnp.where(flags, idx, n), axis=axis)
    return jnp.where(first == n, missing, first)


def argmin(values: jax.Array) -> jax.Array:
    """Index of the first smallest entry of a 1-D array without NaN (as ``jnp.argmin``)."""
    return first_index(values == jnp.min(values))
