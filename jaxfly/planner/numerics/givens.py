"""Least squares for banded systems by Givens rotations, in plain JAX (no LAPACK call).

EGO's fitting system (:func:`jaxfly.planner.bspline.fit_waypoints`) is banded: once its rows are
ordered by their first nonzero column, every row touches three consecutive columns. A QR
factorisation built row by row with Givens rotations then needs only three rotations per row,
and ``R`` stays upper triangular with bandwidth three, so the whole solve is ~100 rotations of
one short row and a banded back substitution.

Why not ``jnp.linalg.qr``: on CPU it is a LAPACK custom call, and XLA:CPU compiles a
``while_loop`` into one native function (``jaxfly.xla_cpu``) only when no custom call is inside
it; one refit inside the planner's round loop kept the whole loop on the slower per-kernel
runtime. The normal equations are no substitute: their condition number reaches ~1e6 here,
too much for float32. Givens QR is backward stable, as Householder QR is.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax import lax


def _rotate(rd: jax.Array, row: jax.Array, j: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Zeroes ``row[j]`` against ``rd[j]`` (rows of ``[R | d]``); a zero entry rotates nothing.

    An empty ``rd[j]`` (all zero) takes the row itself, so no case needs a branch.
    """
    pivot, x = rd[j, j], row[j]
    h = jnp.sqrt(pivot * pivot + x * x)
    skip = x == 0.0
    c = jnp.where(skip, 1.0, pivot / jnp.where(skip, 1.0, h))
    s = jnp.where(skip, 0.0, x / jnp.where(skip, 1.0, h))
    top = rd[j]
    return rd.at[j].set(c * top + s * row), c * row - s * top


def banded_lstsq(a: jax.Array, b: jax.Array, first: jax.Array, width: int = 3) -> jax.Array:
    """``argmin_x ||a x - b||`` for a banded ``a`` with full column rank.

    Rows are added in order, each with ``width`` rotations at columns ``first[i] ..
    first[i] + width - 1``. That is exact when, taken in this order, row ``i`` is zero before
    column ``first[i]`` and the rows of ``R`` it meets (rows ``first[i] ..``) are zero beyond
    ``first[i] + width - 1``: true when every row spans at most ``width`` consecutive columns
    and ``first`` does not decrease except for rows that land entirely in an empty row of
    ``R`` (padding rows of a fixed-size system).

    Args:
        a: The matrix, shape (rows, cols), rows >= cols.
        b: Right-hand sides, shape (rows, m).
        first: First nonzero column of each row, int (rows,).
        width: Rotations per row (the band width).

    Returns:
        The solution, shape (cols, m).

    Raises:
        ValueError: If the shapes do not fit together.
    """
    rows, cols = a.shape
    if b.ndim != 2 or b.shape[0] != rows or first.shape != (rows,) or rows < cols:
        raise ValueError(
            f"banded_lstsq needs a (rows >= cols), b (rows, m), first (rows,); got "
            f"a {a.shape}, b {b.shape}, first {first.shape}"
        )
    ab = jnp.concatenate([a, b.astype(a.dtype)], axis=1)

    def add_row(i: jax.Array, rd: jax.Array) -> jax.Array:
        row = ab[i]
        for t in range(width):
            rd, row = _rotate(rd, row, jnp.minimum(first[i] + t, cols - 1))
        return rd

    rd = lax.fori_loop(0, rows, add_row, jnp.zeros((cols, ab.shape[1]), a.dtype))
    r, d = rd[:, :cols], rd[:, cols:]

    def back(t: jax.Array, x: jax.Array) -> jax.Array:
        # R is upper triangular: the full row product only meets solved entries (x is 0 below).
        j = cols - 1 - t
        return x.at[j].set((d[j] - r[j] @ x) / r[j, j])

    return lax.fori_loop(0, cols, back, jnp.zeros_like(d))
