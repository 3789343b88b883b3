"""Givens least squares against numpy (float64) and LAPACK QR (float32), and no custom calls."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxfly.planner import bspline
from jaxfly.planner.numerics import givens

# float32 backward-stable QR: error <~ cond(A) * eps; these systems reach cond ~1e3.
REL_TOL_VS_FLOAT64 = 2e-4


def _fit_system(k: int, ts: float) -> np.ndarray:
    """EGO's (K+4) x (K+2) fitting matrix, rows in the C++ order (float64)."""
    a = np.zeros((k + 4, k + 2))
    for i in range(k):
        a[i, i : i + 3] = np.array([1, 4, 1]) / 6.0
    a[k, 0:3] = a[k + 1, k - 1 : k + 2] = np.array([-1, 0, 1]) / (2 * ts)
    a[k + 2, 0:3] = a[k + 3, k - 1 : k + 2] = np.array([1, -2, 1]) / ts**2
    return a


@pytest.mark.parametrize("k", [2, 3, 7, 20, 30])
@pytest.mark.parametrize("ts", [0.05, 0.3, 1.2])
def test_fit_waypoints_matches_float64_least_squares(k: int, ts: float) -> None:
    rng = np.random.default_rng(k)
    kmax = 30
    points = np.cumsum(rng.normal(scale=0.4, size=(k, 3)), axis=0)
    derivs = rng.normal(size=(4, 3))  # start v, end v, start a, end a
    padded = np.concatenate([points, np.zeros((kmax - k, 3))]).astype(np.float32)
    args = (jnp.asarray(padded), k, jnp.float32(ts), *jnp.asarray(derivs, jnp.float32))
    got = np.asarray(jax.jit(bspline.fit_waypoints)(*args))
    a = _fit_system(k, ts)
    want = np.linalg.lstsq(a, np.concatenate([points, derivs]), rcond=None)[0]
    scale = np.abs(want).max()
    np.testing.assert_allclose(got[: k + 2], want, atol=REL_TOL_VS_FLOAT64 * scale)
    # As accurate as float32 LAPACK QR on the same system (within a small factor).
    q, r = np.linalg.qr(a.astype(np.float32))
    lapack = np.linalg.solve(r, q.T @ np.concatenate([points, derivs]).astype(np.float32))
    assert np.abs(got[: k + 2] - want).max() <= 4 * np.abs(lapack - want).max() + 1e-6 * scale


def test_banded_lstsq_random_band_matches_numpy() -> None:
    rng = np.random.default_rng(0)
    rows, cols, width = 40, 31, 4
    first = np.minimum(np.sort(rng.integers(0, cols - width + 1, rows)), cols - width)
    first[: cols - width + 1] = np.arange(cols - width + 1)  # full column rank
    first = np.sort(first)
    a = np.zeros((rows, cols))
    for i, f in enumerate(first):
        a[i, f : f + width] = rng.normal(size=width)
    b = rng.normal(size=(rows, 2))
    got = np.asarray(
        jax.jit(givens.banded_lstsq, static_argnames="width")(
            jnp.asarray(a, jnp.float32), jnp.asarray(b, jnp.float32), jnp.asarray(first), width
        )
    )
    want = np.linalg.lstsq(a, b, rcond=None)[0]
    np.testing.assert_allclose(got, want, atol=REL_TOL_VS_FLOAT64 * 10 * np.abs(want).max())


def test_banded_lstsq_rejects_bad_shapes() -> None:
    with pytest.raises(ValueError, match="rows >= cols"):
        givens.banded_lstsq(jnp.zeros((3, 5)), jnp.zeros((3, 1)), jnp.zeros(3, jnp.int32))


def test_fit_has_no_custom_call() -> None:
    # A custom call (LAPACK) inside a while_loop keeps XLA:CPU from compiling the loop whole.
    args = (jnp.zeros((20, 3)), 5, jnp.float32(0.3), *jnp.zeros((4, 3)))
    hlo = jax.jit(bspline.fit_waypoints).lower(*args).as_text()
    assert "custom_call" not in hlo
