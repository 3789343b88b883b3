"""The L-BFGS memory: correction pairs, their Gram matrices, and the inverse-Hessian product.

Two ways to compute a trial's memory update and ``H g`` (``LbfgsConfig.products``):

* ``"separate"``: :func:`push`, then :func:`inverse_hessian_product`, each product its own
  matrix-vector product: seven passes over the stored pairs ``S`` and ``Y``. The fastest on
  XLA:CPU, which emits a small matrix-vector product as vectorised code.
* ``"fused"`` / ``"fused_reduce"``: :func:`push_and_product`, the same algebra in two passes:
  the products of the old ``S`` and ``Y`` with ``[y, s, g]`` at once, the new pair's own
  products patched in from its vectors, then ``b S - c a Y`` in one combination. In a batch the
  stored pairs are most of a lane's state (2 m n floats; 100 MB at 8,192 lanes), and on a GPU a
  pass over them is one of the largest kernels of a solver step. ``"fused"`` writes the first
  pass as a (m, n) by (n, 3) matrix product, ``"fused_reduce"`` as a multiply and row sum that
  XLA fuses into one reduction.

The three agree to float rounding (``tests/test_planner_costs.py``).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

PRODUCTS = ("separate", "fused", "fused_reduce")


class Memory(NamedTuple):
    """Correction pairs in a ring buffer, with their Gram matrices and ``R^-1``.

    Slot ``head`` receives the next pair (overwriting the oldest once full); the ``count`` slots
    before it, cyclically, hold valid pairs. ``sy[i, j] = s_i . y_j`` and ``yy[i, j] = y_i . y_j``
    in slot order. ``r_inv`` is the inverse of ``R``, the upper triangle of ``S'Y`` in
    *chronological* order (a permuted triangle in slot order), over the valid slots; its entries
    in other slots are stale and always masked. A pair is written in place (one row of each
    array), which keeps the solver loop free of whole-memory copies.
    """

    s: jax.Array
    y: jax.Array
    sy: jax.Array
    yy: jax.Array
    r_inv: jax.Array
    head: jax.Array
    count: jax.Array


def empty_memory(m: int, dim: int, dtype: jnp.dtype) -> Memory:
    """No correction pairs."""
    zm, zg = jnp.zeros((m, dim), dtype), jnp.zeros((m, m), dtype)
    zero = jnp.zeros((), jnp.int32)
    return Memory(zm, zm, zg, zg, jnp.eye(m, dtype=dtype), zero, zero)


def used_rows(mem: Memory) -> jax.Array:
    """Bool (m,): which slots hold valid pairs (the ``count`` before ``head``, cyclically)."""
    m = mem.s.shape[0]
    age = (mem.head - 1 - jnp.arange(m)) % m  # 0 for the newest slot
    return age < mem.count


def push(mem: Memory, s: jax.Array, y: jax.Array, keep: jax.Array | bool = True) -> Memory:
    """Writes a pair into slot ``head``; updates the Gram matrices and ``R^-1`` with mat-vecs.

    ``R^-1`` needs no refactorisation: dropping the oldest pair removes its row and column from
    the (permuted) triangle ``R``, and the inverse of the remaining block is the matching block
    of ``R^-1``; the new pair, chronologically last, adds the column ``(-R^-1 c / d, 1 / d)``
    with ``c = S y`` over the kept pairs and ``d = s . y``.

    With ``keep`` False the memory is unchanged. Only slot ``head``'s rows and columns are
    written either way (the old ones back when not kept), so under ``vmap`` a skipped pair costs
    a row, not a select over the whole memory.
    """
    h = mem.head
    keep = jnp.asarray(keep)
    s_all = mem.s.at[h].set(jnp.where(keep, s, mem.s[h]))
    y_all = mem.y.at[h].set(jnp.where(keep, y, mem.y[h]))
    s_dot_y = s_all @ y_all[h]  # new column of S'Y: s_i . y
    y_dot_s = y_all @ s_all[h]  # new row: s . y_j
    y_dot_y = y_all @ y_all[h]
    sy = mem.sy.at[:, h].set(s_dot_y).at[h, :].set(y_dot_s)
    yy = mem.yy.at[:, h].set(y_dot_y).at[h, :].set(y_dot_y)
    return _stored(mem, keep, s_all, y_all, sy, yy, s_dot_y)


def _stored(
    mem: Memory,
    keep: jax.Array,
    s_all: jax.Array,
    y_all: jax.Array,
    sy: jax.Array,
    yy: jax.Array,
    s_dot_y: jax.Array,
) -> Memory:
    """The memory with slot ``head``'s new rows and Gram entries, ``R^-1`` extended (see push).

    ``s_dot_y``: the new column of ``S'Y`` (``s_i . y`` over the slots, the new pair's own at
    ``head``).
    """
    m = mem.s.shape[0]
    h = mem.head
    slot = jnp.arange(m)
    kept = used_rows(mem) & (slot != h)  # the oldest pair is the one in slot h when full
    c = jnp.where(kept, s_dot_y, 0.0)
    d = s_dot_y[h]
    column = jnp.where(slot == h, 1.0 / d, -(mem.r_inv @ c) / d)
    row = jnp.where(slot == h, 1.0 / d, 0.0)
    r_inv = mem.r_inv.at[h, :].set(jnp.where(keep, row, mem.r_inv[h, :]))
    r_inv = r_inv.at[:, h].set(jnp.where(keep, column, mem.r_inv[:, h]))
    head = jnp.where(keep, (h + 1) % m, h)
    count = jnp.where(keep, jnp.minimum(mem.count + 1, m), mem.count)
    return Memory(s_all, y_all, sy, yy, r_inv, head, count)


def _compact_coefficients(
    mem: Memory, p: jax.Array, q: jax.Array
) -> tuple[jax.Array, jax.Array, jax.Array]:
    """The compact form's weights of ``S`` and ``Y`` from ``p = S g`` and ``q = Y g``.

    ``H g = c g + b S - c a Y`` with ``a = R^-1 p``, ``b = R^-T (D a + c Y'Y a - c q)`` and
    ``c = s'y / y'y`` of the newest pair (1 for an empty memory); masked to the valid slots.
    """
    m = mem.s.shape[0]
    used = used_rows(mem)
    newest = (mem.head - 1) % m
    diag = jnp.where(used, jnp.diagonal(mem.sy), 0.0)
    gamma_new = mem.sy[newest, newest] / jnp.maximum(mem.yy[newest, newest], 1e-30)
    gamma = jnp.where(mem.count > 0, gamma_new, 1.0)
    p = jnp.where(used, p, 0.0)
    q = jnp.where(used, q, 0.0)
    a = jnp.where(used, mem.r_inv @ p, 0.0)
    rhs = jnp.where(used, diag * a + gamma * (mem.yy @ a) - gamma * q, 0.0)
    b = jnp.where(used, rhs @ mem.r_inv, 0.0)  # R^-T rhs
    return a, b, gamma


def inverse_hessian_product(g: jax.Array, mem: Memory) -> jax.Array:
    """``H g`` for the L-BFGS inverse Hessian in compact form.

    ``H = cI + [S cY] [[R^-T (D + c Y'Y) R^-1, -R^-T], [-R^-1, 0]] [S'; cY']`` with ``R`` the
    upper triangle of ``S'Y``, ``D`` its diagonal and ``c = s'y / y'y`` of the newest pair.
    Every intermediate is masked to the valid slots, so stale storage (after the solver empties
    the memory by setting ``count`` to 0) contributes nothing.
    """
    a, b, gamma = _compact_coefficients(mem, mem.s @ g, mem.y @ g)
    return gamma * g + b @ mem.s - gamma * (a @ mem.y)


def _against(rows: jax.Array, vectors: jax.Array, reduce: bool) -> jax.Array:
    """``rows @ vectors.T``: (m, n) by (k, n) -> (m, k), as a matrix product or a fused sum."""
    if reduce:
        return jnp.sum(rows[:, None, :] * vectors[None, :, :], axis=-1)
    return rows @ vectors.T


def push_and_product(
    mem: Memory,
    s: jax.Array,
    y: jax.Array,
    keep: jax.Array,
    g: jax.Array,
    own: tuple[jax.Array, jax.Array],
    reduce: bool = False,
) -> tuple[Memory, jax.Array]:
    """:func:`push` then :func:`inverse_hessian_product` of ``g``, in two passes over ``S``, ``Y``.

    Args:
        mem: The memory before the trial.
        s: The trial's step.
        y: Its gradient change.
        keep: Whether the pair is stored.
        g: The gradient at the trial point.
        own: ``(s . y, y . y)``, which the solver has already summed.
        reduce: The first pass as a fused multiply and row sum instead of a matrix product.

    Returns:
        ``(memory, H g)``: as ``push(mem, s, y, keep)`` and ``inverse_hessian_product(g, it)``.
        A pair that is not kept leaves the memory as it was (``push`` recomputes slot
        ``head``'s Gram entries from the same rows, equal up to rounding).
    """
    m = mem.s.shape[0]
    h = mem.head
    keep = jnp.asarray(keep)
    slot = jnp.arange(m)
    at_h = slot == h
    vectors = jnp.stack([y, s, g])
    with_s = _against(mem.s, vectors, reduce)  # S_old . [y, s, g]
    with_y = _against(mem.y, vectors, reduce)  # Y_old . [y, s, g]
    s_dot_y, y_dot_y = own
    s_dot_g, y_dot_g = jnp.dot(s, g), jnp.dot(y, g)
    # Slot h holds the new pair once kept: its entries come from the new vectors.
    column = jnp.where(at_h, s_dot_y, with_s[:, 0])  # s_i . y
    row = jnp.where(at_h, s_dot_y, with_y[:, 1])  # s . y_j
    yy_new = jnp.where(at_h, y_dot_y, with_y[:, 0])
    sy = mem.sy.at[:, h].set(jnp.where(keep, column, mem.sy[:, h]))
    sy = sy.at[h, :].set(jnp.where(keep, row, sy[h, :]))
    yy = mem.yy.at[:, h].set(jnp.where(keep, yy_new, mem.yy[:, h]))
    yy = yy.at[h, :].set(jnp.where(keep, yy_new, yy[h, :]))
    s_all = mem.s.at[h].set(jnp.where(keep, s, mem.s[h]))
    y_all = mem.y.at[h].set(jnp.where(keep, y, mem.y[h]))
    new = _stored(mem, keep, s_all, y_all, sy, yy, column)
    fresh = keep & at_h
    p = jnp.where(fresh, s_dot_g, with_s[:, 2])
    q = jnp.where(fresh, y_dot_g, with_y[:, 2])
    a, b, gamma = _compact_coefficients(new, p, q)
    combined = jnp.sum(b[:, None] * new.s - gamma * a[:, None] * new.y, axis=0)
    return new, gamma * g + combined
