"""Linear solves of the Newton steps' symmetric positive definite block-banded systems.

A system couples each control point (3 unknowns) to ``BAND`` points on either side; it comes
as its lower band of 3 x 3 blocks, ``blocks[d, p] = H[p + d, p]``, (BAND + 1, P, 3, 3). Two
solves (``SOLVES``, ``SolverOptions.newton_solve``): :func:`banded_solve` is written in plain JAX
(no LAPACK call, no matrix product), so a loop on a CPU compiles to one native function
(``jaxfly.xla_cpu``) and costs ~3 P x WINDOW^2 flops; but it is a loop of 2 x 3 P dependent
iterations, each a few tiny kernels on a GPU, where a batch pays every kernel.
:func:`dense_solve` spells the band out as a dense 3 P x 3 P matrix and hands it to a batched
Cholesky factorisation and two triangular solves: ~P^3 flops more, a handful of kernels, which
is what an accelerator wants. ``"auto"`` picks the banded solve on a CPU and the dense one
elsewhere (:func:`solve_for`, resolved when the planner is traced).
"""

from __future__ import annotations

from collections.abc import Callable

import jax
import jax.numpy as jnp
import jax.scipy.linalg as jsl
import numpy as np
from jax import custom_batching, lax

BAND = 3  # the jerk stencil couples a control point to three neighbours on each side
# The factor's window: a full 3 x 3 block BAND points off the diagonal reaches 3 BAND + 2
# scalar unknowns (point-major) away from it.
WINDOW = 3 * BAND + 3


def _scalar_rows(blocks: jax.Array) -> jax.Array:
    """``rows[r, c] = H[r, r - c]`` for the scalar unknowns ``r = 3 p + axis``, c < WINDOW.

    Zero where ``r - c < 0`` or the two points are more than BAND apart. Built from static
    slices and pads: row ``3 p + a`` holds ``H[p, p - d][a, b]`` at ``c = 3 d + a - b``, i.e.
    the blocks of point ``p``'s row, each reversed along ``b``, laid end to end and shifted
    by ``2 - a``. (An index gather of the same entries cost three times as long on the CPU,
    most of a solve.)
    """
    points = blocks.shape[1]
    # shifted[p, a, d, b] = H[p, p - d][a, b] = blocks[d, p - d][a, b] (zero for p < d).
    shifted = jnp.stack(
        [jnp.pad(blocks[d, : points - d], ((d, 0), (0, 0), (0, 0))) for d in range(BAND + 1)],
        axis=2,
    )
    laid = shifted[..., ::-1].reshape(points, 3, WINDOW)  # position k = 3 d + 2 - b
    rows = [jnp.pad(laid[:, a, 2 - a :], ((0, 0), (0, 2 - a))) for a in range(3)]
    return jnp.stack(rows, axis=1).reshape(3 * points, WINDOW)


def _leading_window(blocks: jax.Array) -> jax.Array:
    """``H[0:W, 0:W]``, the first BAND + 1 points' dense block (their blocks, mirrored)."""

    def block(p: int, q: int) -> jax.Array:
        return blocks[p - q, q] if p >= q else blocks[q - p, p].T

    return jnp.block([[block(p, q) for q in range(BAND + 1)] for p in range(BAND + 1)])


def _factor_step(window: jax.Array, bw: jax.Array, new_row: jax.Array, new_b: jax.Array) -> tuple:
    """One column of the windowed factorisation: ``(window, bw), (column, y)`` after it."""
    pivot = jnp.sqrt(jnp.maximum(window[0, 0], 1e-12))
    col = window[:, 0] / pivot  # L[j .. j + W - 1, j]
    y = bw[0] / pivot
    rest = window[1:, 1:] - col[1:, None] * col[None, 1:]
    entering = new_row[::-1]  # H[t, j + 1 .. t] for the unknown t entering the window
    window = jnp.concatenate(
        [jnp.concatenate([rest, entering[:-1, None]], axis=1), entering[None, :]]
    )
    bw = jnp.concatenate([bw[1:] - col[1:] * y, new_b[None]])
    return (window, bw), (col, y)


def _back_step(later: jax.Array, col: jax.Array, y: jax.Array) -> tuple[jax.Array, jax.Array]:
    """One unknown of the back substitution; ``later`` holds x[j + 1 .. j + W - 1]."""
    x = (y - jnp.sum(col[1:] * later)) / col[0]
    return jnp.concatenate([x[None], later[:-1]]), x


def banded_solve(blocks: jax.Array, rhs: jax.Array, points: jax.Array | None = None) -> jax.Array:
    """Solves ``H x = rhs`` for a symmetric positive definite block-banded ``H``.

    A banded Cholesky factorisation over the 3 P scalar unknowns (point-major), right-looking
    in a window: with the unknowns ordered point by point, no entry lies more than
    ``WINDOW - 1`` = 3 BAND + 2 places from the diagonal (a full 3 x 3 block BAND points
    away), and the factor keeps that band, so
    the loop carries only the trailing ``WINDOW x WINDOW`` block of the Schur complement (and
    the forward-substituted right-hand side), takes one column, and shifts the next row of
    ``H`` in. A small loop body, a few fused vector operations each step.

    Args:
        blocks: The lower band, (BAND + 1, P, 3, 3): ``blocks[d, p] = H[p + d, p]`` (3 x 3
            blocks of P points; entries past the last point are ignored).
        rhs: Right-hand side, (P, 3).
        points: When given (traced), only the first ``points`` points are solved for, and
            the caller guarantees the rest are decoupled identity rows (``x = rhs`` there),
            as the Newton steps' fixed points past the last free one are. The loops then run
            3 ``points`` iterations, not 3 P: a plan of ~20 control points in a capacity of 32
            solves for 17 (~7 of ~25 us a solve on the CPU). Under ``vmap`` it is ignored
            (every unknown is solved for; see :func:`_solve_leading_unless_batched`).

    Returns:
        x, shape (P, 3).
    """
    dtype = rhs.dtype
    rows = _scalar_rows(blocks)
    # Past the last unknown the window takes identity rows (and a zero right-hand side).
    eye_rows = jnp.zeros((WINDOW, WINDOW), dtype).at[:, 0].set(1.0)
    rows = jnp.concatenate([rows, eye_rows])
    b = jnp.concatenate([rhs.reshape(-1), jnp.zeros(WINDOW, dtype)])
    window0 = _leading_window(blocks)
    if points is None:
        x = _solve_all(rows, b, window0)
    else:
        x = _solve_leading_unless_batched(rows, b, window0, 3 * points)
    return x.reshape(rhs.shape)


def _solve_all(rows: jax.Array, b: jax.Array, window0: jax.Array) -> jax.Array:
    """:func:`banded_solve` over every unknown: two scans of fixed length."""

    def factor(carry: tuple, inputs: tuple) -> tuple:
        return _factor_step(*carry, *inputs)

    xs = (rows[WINDOW:], b[WINDOW:])
    _, (cols, ys) = lax.scan(factor, (window0, b[:WINDOW]), xs)

    def back(later: jax.Array, inputs: tuple) -> tuple:
        return _back_step(later, *inputs)

    _, x = lax.scan(back, jnp.zeros(WINDOW - 1, b.dtype), (cols, ys), reverse=True)
    return x


def _solve_leading(
    rows: jax.Array, b: jax.Array, window0: jax.Array, count: jax.Array
) -> jax.Array:
    """:func:`banded_solve` over the first ``count`` (traced) unknowns; ``x = b`` after them."""
    size = b.shape[0] - WINDOW

    def factor(j: jax.Array, carry: tuple) -> tuple:
        window, bw, cols, ys = carry
        (window, bw), (col, y) = _factor_step(window, bw, rows[j + WINDOW], b[j + WINDOW])
        return window, bw, cols.at[j].set(col), ys.at[j].set(y)

    start = (window0, b[:WINDOW], jnp.zeros((size, WINDOW), b.dtype), jnp.zeros(size, b.dtype))
    _, _, cols, ys = lax.fori_loop(0, count, factor, start)

    def back(k: jax.Array, carry: tuple) -> tuple:
        later, x = carry
        j = count - 1 - k
        later, xj = _back_step(later, cols[j], ys[j])
        return later, x.at[j].set(xj)

    _, x = lax.fori_loop(0, count, back, (jnp.zeros(WINDOW - 1, b.dtype), b[:size]))
    return x


@custom_batching.custom_vmap
def _solve_leading_unless_batched(
    rows: jax.Array, b: jax.Array, window0: jax.Array, count: jax.Array
) -> jax.Array:
    """:func:`_solve_leading` for one system; under ``vmap``, :func:`_solve_all` of each.

    A batched loop of per-lane trip counts runs the longest lane's count and selects every
    lane's whole carry (the factor's columns included) at each iteration: 4.3x the time of
    the fixed-length scans for 64 lanes on the CPU. A batch therefore solves for every unknown.
    """
    return _solve_leading(rows, b, window0, count)


@_solve_leading_unless_batched.def_vmap
def _solve_each(axis_size: int, in_batched: list, rows, b, window0, count) -> tuple:  # noqa: ANN001
    del count  # the identity rows past it solve to x = b in the full solve as well
    axes = [0 if batched else None for batched in in_batched[:3]]
    x = jax.vmap(_solve_all, in_axes=axes, axis_size=axis_size)(rows, b, window0)
    return x, True


def _dense_gather(points: int) -> tuple[np.ndarray, ...]:
    """Where each entry of the dense point-major matrix sits in the lower block band.

    Returns index arrays (lag, point, row, col), each (3 P, 3 P), into ``blocks`` and the
    mask of entries inside the band. Upper entries read the transposed lower block.
    """
    r = np.arange(3 * points)[:, None]
    c = np.arange(3 * points)[None, :]
    lower = r // 3 >= c // 3
    hi, lo = np.where(lower, r, c), np.where(lower, c, r)  # (hi, lo): the lower-band entry
    lag = hi // 3 - lo // 3
    inside = lag <= BAND
    return np.minimum(lag, BAND), lo // 3, hi % 3, lo % 3, inside


def dense_solve(blocks: jax.Array, rhs: jax.Array, points: jax.Array | None = None) -> jax.Array:
    """Solves ``H x = rhs`` like :func:`banded_solve`, through the dense matrix.

    Args:
        blocks: The lower band, (BAND + 1, P, 3, 3), as :func:`banded_solve` takes it.
        rhs: Right-hand side, (P, 3).
        points: Ignored (the banded solve's loop length: the dense solve takes all P points,
            right as well for identity rows past them).

    Returns:
        x, shape (P, 3).
    """
    del points
    lag, point, row, col, inside = _dense_gather(blocks.shape[1])
    dense = jnp.where(inside, blocks[lag, point, row, col], 0.0)
    factor = jsl.cho_factor(dense, lower=True)
    return jsl.cho_solve(factor, rhs.reshape(-1)).reshape(rhs.shape)


Solve = Callable[..., jax.Array]  # (blocks, rhs, points=None) -> x, as banded_solve
SOLVES: dict[str, Solve] = {"banded": banded_solve, "dense": dense_solve}


def solve_for(name: str, backend: str | None = None) -> Solve:
    """The solve ``name`` names (``SOLVES``); ``"auto"``: banded on a CPU, dense elsewhere.

    Args:
        name: ``"auto"`` or a key of ``SOLVES``.
        backend: The platform ``"auto"`` decides for (default: JAX's default backend).

    Raises:
        ValueError: For an unknown name.
    """
    if name == "auto":
        name = "banded" if (backend or jax.default_backend()) == "cpu" else "dense"
    if name not in SOLVES:
        raise ValueError(f"unknown Newton solve {name!r}: choose 'auto' or one of {sorted(SOLVES)}")
    return SOLVES[name]
