"""B-spline math against scipy's BSpline and loop transcriptions of EGO's uniform_bspline.cpp."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.interpolate import BSpline

from jaxfly.planner import bspline
from jaxfly.planner.bspline import Spline

# float32 evaluation of a cubic with O(1) control points: ~1e-6 relative; derivatives divide by
# dt^k (dt = 0.25), so allow a few ulps times 4^k.
_TOL = {0: 2e-5, 1: 1e-4, 2: 5e-4, 3: 3e-3}


def _random_spline(seed: int, n: int, cap: int, dt: float) -> tuple[Spline, np.ndarray]:
    rng = np.random.default_rng(seed)
    ctrl = rng.normal(size=(n, 3)).astype(np.float32)
    padded = np.concatenate([ctrl, np.repeat(ctrl[-1:], cap - n, axis=0)])
    return bspline.make_spline(padded, n, dt), ctrl


def _scipy(ctrl: np.ndarray, dt: float) -> BSpline:
    n = len(ctrl)
    knots = (np.arange(n + 4) - 3) * dt
    return BSpline(knots, ctrl.astype(np.float64), 3)


@pytest.mark.parametrize("derivative", [0, 1, 2, 3])
def test_evaluate_matches_scipy(derivative: int) -> None:
    sp, ctrl = _random_spline(0, n=11, cap=16, dt=0.25)
    ref = _scipy(ctrl, 0.25)
    times = np.linspace(0.0, float(sp.duration), 97)
    got = np.asarray(
        jax.jit(lambda t: bspline.sample(sp, t, derivative))(jnp.asarray(times, jnp.float32))
    )
    want = ref.derivative(derivative)(times) if derivative else ref(times)
    np.testing.assert_allclose(got, want, atol=_TOL[derivative] * np.abs(want).max(), rtol=0)


def test_jit_equals_eager() -> None:
    sp, _ = _random_spline(1, n=9, cap=12, dt=0.3)
    t = jnp.float32(1.234)
    np.testing.assert_allclose(
        bspline.evaluate(sp, t, 1), jax.jit(bspline.evaluate, static_argnums=2)(sp, t, 1), rtol=1e-6
    )


def test_derivative_points_match_scipy() -> None:
    sp, ctrl = _random_spline(2, n=10, cap=10, dt=0.2)
    want = _scipy(ctrl, 0.2).derivative().c[: 10 - 1]  # scipy pads c to len(t) - k - 1
    got = np.asarray(bspline.derivative_points(sp.ctrl, sp.dt))
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-5)


def test_times_outside_span_clamp() -> None:
    sp, _ = _random_spline(3, n=8, cap=8, dt=0.2)
    np.testing.assert_allclose(bspline.evaluate(sp, -1.0), bspline.evaluate(sp, 0.0), atol=1e-6)
    np.testing.assert_allclose(
        bspline.evaluate(sp, 99.0), bspline.evaluate(sp, sp.duration), atol=1e-6
    )


def _fit_reference(points: np.ndarray, ts: float, derivs: np.ndarray) -> np.ndarray:
    """EGO parameterizeToBspline: (K+4) x (K+2) least squares, in float64."""
    k = len(points)
    a = np.zeros((k + 4, k + 2))
    for i in range(k):
        a[i, i : i + 3] = np.array([1, 4, 1]) / 6.0
    a[k, 0:3] = np.array([-1, 0, 1]) / (2 * ts)
    a[k + 1, k - 1 : k + 2] = np.array([-1, 0, 1]) / (2 * ts)
    a[k + 2, 0:3] = np.array([1, -2, 1]) / ts**2
    a[k + 3, k - 1 : k + 2] = np.array([1, -2, 1]) / ts**2
    b = np.concatenate([points, derivs])
    return np.linalg.lstsq(a, b, rcond=None)[0]


def test_fit_waypoints_matches_least_squares_with_padding() -> None:
    rng = np.random.default_rng(4)
    k, kmax, ts = 9, 14, 0.24
    t = np.arange(k) * ts
    points = np.stack([np.sin(t), np.cos(2 * t), 0.3 * t], axis=1)
    derivs = rng.normal(size=(4, 3)) * 0.5  # start v, end v, start a, end a
    padded = np.concatenate([points, np.zeros((kmax - k, 3))]).astype(np.float32)
    got = np.asarray(
        jax.jit(bspline.fit_waypoints)(
            jnp.asarray(padded), k, jnp.float32(ts), *jnp.asarray(derivs, jnp.float32)
        )
    )
    want = _fit_reference(points, ts, derivs)
    np.testing.assert_allclose(got[: k + 2], want, atol=2e-4)
    np.testing.assert_allclose(got[k + 2 :], np.repeat(got[k + 1 : k + 2], kmax - k, 0), atol=0)


def test_check_feasibility_ratio() -> None:
    # Straight line at 3 m/s along x: velocity control points 3, acceleration 0.
    dt = 0.2
    ctrl = np.zeros((10, 3), np.float32)
    ctrl[:, 0] = np.arange(10) * 3.0 * dt
    sp = bspline.make_spline(ctrl, 10, dt)
    feasible, ratio = bspline.check_feasibility(sp, 2.0, 3.0, 0.05)
    assert not bool(feasible)
    np.testing.assert_allclose(ratio, 1.5, rtol=1e-5)
    feasible, _ = bspline.check_feasibility(sp, 3.0, 3.0, 0.05)
    assert bool(feasible)


def _lengthen_reference(knots: np.ndarray, ratio: float) -> np.ndarray:
    """Transcription of UniformBspline::lengthenTime."""
    u = knots.copy()
    num1, num2 = 5, len(u) - 1 - 5
    delta = (ratio - 1.0) * (u[num2] - u[num1])
    inc = delta / (num2 - num1)
    for i in range(num1 + 1, num2 + 1):
        u[i] += (i - num1) * inc
    for i in range(num2 + 1, len(u)):
        u[i] += delta
    return u


def test_lengthen_and_evaluate_knots_match_scipy() -> None:
    sp, ctrl = _random_spline(5, n=12, cap=15, dt=0.25)
    knots = np.asarray(bspline.lengthen_knots(bspline.uniform_knots(sp), sp.n, jnp.float32(1.4)))
    want_knots = _lengthen_reference((np.arange(12 + 4) - 3) * 0.25, 1.4)
    np.testing.assert_allclose(knots[: 12 + 4], want_knots, rtol=1e-6, atol=1e-6)
    ref = BSpline(want_knots, ctrl.astype(np.float64), 3)
    times = np.linspace(0.0, want_knots[12] - want_knots[3], 53)
    evaluate = jax.jit(
        jax.vmap(lambda t: bspline.evaluate_knots(sp.ctrl, jnp.asarray(knots), sp.n, t))
    )
    got = evaluate(jnp.asarray(times, jnp.float32))
    np.testing.assert_allclose(got, ref(times + want_knots[3]), atol=3e-5)


def test_reallocate_stretches_and_keeps_ends() -> None:
    dt = 0.2
    t = np.arange(14) * dt
    ctrl = np.stack([3.0 * t, np.sin(3 * t), np.zeros_like(t)], axis=1).astype(np.float32)
    sp = bspline.make_spline(ctrl, 14, dt)
    feasible, ratio = bspline.check_feasibility(sp, 2.0, 3.0, 0.05)
    assert not bool(feasible)
    p0, v0, a0 = bspline.state_at(sp, 0.0)
    p1, v1, a1 = bspline.state_at(sp, sp.duration)
    new = jax.jit(bspline.reallocate)(sp, ratio, v0, v1, a0, a1)
    # lengthenTime adds (ratio - 1) * (u[n-2] - u[5]) to the duration.
    expected = float(sp.duration) + (float(ratio) - 1.0) * ((14 - 2 - 5) * dt)
    np.testing.assert_allclose(new.duration, expected, rtol=1e-5)
    # The refit is a least-squares fit (EGO), so the ends move by millimetres, not exactly 0.
    np.testing.assert_allclose(bspline.evaluate(new, 0.0), p0, atol=2e-2)
    np.testing.assert_allclose(bspline.evaluate(new, new.duration), p1, atol=2e-2)
    # Away from the pinned ends the velocity drops by about the ratio.
    middle = slice(4, 9)
    v_new = np.abs(np.asarray(bspline.velocity_points(new.ctrl, new.dt))[middle, 0])
    assert v_new.max() < 3.0 / float(ratio) * 1.15


def test_stretch_uniformly_scales_derivatives_and_keeps_ends() -> None:
    dt, n = 0.15, 9
    t = np.arange(n) * dt
    # A short hop: three equal control points at each end (zero v and a there).
    s = 0.5 * (1 - np.cos(np.pi * np.clip((t - 2 * dt) / (t[-1] - 4 * dt), 0, 1)))
    ctrl = np.stack([1.0 * s, 0.3 * s, np.ones_like(s)], axis=1).astype(np.float32)
    sp = bspline.make_spline(ctrl, n, dt)
    start = jnp.stack(bspline.state_at(sp, 0.0))
    end = jnp.stack(bspline.state_at(sp, sp.duration))
    new = jax.jit(bspline.stretch_uniformly)(sp, jnp.float32(1.7), start, end)
    np.testing.assert_allclose(new.duration, float(sp.duration) * 1.7, rtol=1e-5)
    # At rest at both ends, a uniform stretch is exactly dt * ratio on the same control points.
    np.testing.assert_allclose(new.ctrl, sp.ctrl, atol=1e-6)
    # Every interval slows down (EGO's reallocation leaves the five boundary knots alone).
    vel = lambda s_: np.abs(np.asarray(bspline.velocity_points(s_.ctrl, s_.dt))[: n - 1])  # noqa: E731
    acc = lambda s_: np.abs(np.asarray(bspline.acceleration_points(s_.ctrl, s_.dt))[: n - 2])  # noqa: E731
    np.testing.assert_allclose(vel(new).max(), vel(sp).max() / 1.7, rtol=1e-5)
    np.testing.assert_allclose(acc(new).max(), acc(sp).max() / 1.7**2, rtol=1e-5)


def test_stretch_uniformly_imposes_moving_end_states_exactly() -> None:
    sp, _ = _random_spline(11, n=12, cap=15, dt=0.2)
    start = jnp.array([[0.1, -0.2, 1.0], [1.2, 0.3, 0.0], [0.5, -0.4, 0.1]])
    end = jnp.array([[4.0, 1.0, 1.5], [0.0, 0.2, 0.0], [0.0, 0.0, 0.0]])
    new = jax.jit(bspline.stretch_uniformly)(sp, jnp.float32(1.3), start, end)
    for t, want in ((0.0, start), (new.duration, end)):
        got = np.stack([np.asarray(x) for x in bspline.state_at(new, t)])
        np.testing.assert_allclose(got, want, atol=1e-4)
    # Interior control points are untouched.
    np.testing.assert_allclose(new.ctrl[3:9], sp.ctrl[3:9], atol=0)
