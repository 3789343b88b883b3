"""``jaxfly.planner.newton``: the refinement's Newton start (banded solve, Hessian, steps)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxfly.planner import costs, lbfgs, newton, stage_objectives
from jaxfly.planner.config import EgoConfig, SolverOptions
from jaxfly.planner.numerics import banded

CAP, N = 32, 27
EGO = EgoConfig()
WEIGHTS, LIMITS = (
    (EGO.parameters.lambda_smooth, EGO.parameters.lambda_feasibility),
    (EGO.parameters.max_vel, EGO.parameters.max_acc),
)
SOLVE_RTOL = 1e-4  # float32 banded Cholesky against float64 LAPACK, condition number ~1e3


def _band_to_dense(blocks: np.ndarray) -> np.ndarray:
    """The symmetric matrix (P * 3, P * 3), point-major, of a lower block band."""
    points = blocks.shape[1]
    dense = np.zeros((points, 3, points, 3))
    for d in range(blocks.shape[0]):
        for p in range(points - d):
            dense[p + d, :, p, :] = blocks[d, p]
            dense[p, :, p + d, :] = blocks[d, p].T
    return dense.reshape(points * 3, points * 3)


def _random_band(rng: np.random.Generator, points: int) -> np.ndarray:
    """A symmetric positive definite block band (BAND + 1, points, 3, 3)."""
    blocks = rng.normal(size=(banded.BAND + 1, points, 3, 3))
    blocks[0] = blocks[0] + np.swapaxes(blocks[0], -1, -2)  # symmetric diagonal blocks
    dense = _band_to_dense(blocks)
    shift = np.abs(np.linalg.eigvalsh(dense)).max() + 1.0
    blocks[0] += shift * np.eye(3)
    return blocks


def _curve(seed: int = 1, speed: float = 0.5) -> tuple[jax.Array, jax.Array, jax.Array]:
    """Axis-major control points (3, CAP), reference points (3, CAP - 2) and dt."""
    rng = np.random.default_rng(seed)
    steps = rng.normal(size=(3, CAP)) * 0.3 + np.array([[speed], [0.0], [0.0]])
    q = jnp.asarray(np.cumsum(steps, axis=1), jnp.float32)
    ref = q[:, 1:-1] + jnp.asarray(0.05 * rng.normal(size=(3, CAP - 2)), jnp.float32)
    return q, ref, jnp.asarray(0.2, jnp.float32)


def _smooth_curve(speed: float = 2.1) -> tuple[jax.Array, jax.Array, jax.Array]:
    """A gentle S-bend flown a little over the speed limit, as a reallocated curve is.

    The reference is the same bend slightly displaced, so a handful of velocity hinges and
    the fitness term both matter (the refinement's usual situation).
    """
    dt = 0.2
    s = np.arange(CAP) * speed * dt
    q = np.stack([s, 0.6 * np.sin(s / 2.0), 1.0 + 0.1 * np.cos(s / 3.0)])
    ref = q[:, 1:-1] + np.stack([0.03 * np.cos(s[1:-1]), 0.02 * np.ones(CAP - 2), 0.0 * s[1:-1]])
    return jnp.asarray(q, jnp.float32), jnp.asarray(ref, jnp.float32), jnp.asarray(dt, jnp.float32)


def _terms(ref: jax.Array, dt: jax.Array) -> stage_objectives.RefineTerms:
    return stage_objectives.RefineTerms(N, dt, ref, EGO.parameters.lambda_fitness, WEIGHTS, LIMITS)


def _objective(q: jax.Array, ref: jax.Array, dt: jax.Array) -> tuple[jax.Array, jax.Array]:
    return stage_objectives.refine_value_and_grad(q, _terms(ref, dt))


def _identity_past(blocks: np.ndarray, points: int) -> np.ndarray:
    """``blocks`` with every point from ``points`` on a decoupled identity row (fixed points)."""
    out = blocks.copy()
    for d in range(out.shape[0]):
        for p in range(out.shape[1]):
            if p + d >= points:  # the block H[p + d, p] touches a fixed point
                out[d, p] = np.eye(3) if d == 0 else 0.0
    return out


@pytest.mark.parametrize("solve, points", [("banded", None), ("banded", 9), ("dense", 9)])
def test_the_solves_match_numpy(solve: str, points: int | None) -> None:
    # With ``points`` the banded solve's loops stop there; past it the rows are identity.
    rng = np.random.default_rng(0)
    blocks, rhs = _random_band(rng, 13), rng.normal(size=(13, 3))
    if points is not None:
        blocks = _identity_past(blocks, points)
    expected = np.linalg.solve(_band_to_dense(blocks), rhs.reshape(-1)).reshape(13, 3)
    args = (jnp.asarray(blocks, jnp.float32), jnp.asarray(rhs, jnp.float32))
    count = None if points is None else jnp.asarray(points)
    eager = banded.SOLVES[solve](*args, count)
    jitted = jax.jit(banded.SOLVES[solve])(*args, count)
    scale = np.abs(expected).max()
    np.testing.assert_allclose(eager, expected, atol=SOLVE_RTOL * scale)
    np.testing.assert_allclose(jitted, eager, atol=1e-6 * scale)
    if points is not None:
        np.testing.assert_array_equal(np.asarray(eager)[points:], np.asarray(args[1])[points:])


def test_the_solves_agree_under_vmap_on_refinement_hessians() -> None:
    # The planner's own systems (restricted to the free points), a batch of lanes as
    # plan_batch gathers them: both solves give one Newton direction.
    curves = [_curve(seed) for seed in range(4)]
    free = costs.free_mask(N, CAP)

    def system(q: jax.Array, ref: jax.Array, dt: jax.Array) -> tuple[jax.Array, jax.Array]:
        _, grad = _objective(q, ref, dt)
        return newton._restrict(newton.refine_hessian(q, _terms(ref, dt)), free), grad.T

    bands, grads = jax.vmap(system)(*(jnp.stack(c) for c in zip(*curves, strict=True)))
    by_band = jax.jit(jax.vmap(banded.banded_solve))(bands, grads)
    dense = jax.jit(jax.vmap(banded.dense_solve))(bands, grads)
    np.testing.assert_allclose(dense, by_band, atol=SOLVE_RTOL * float(jnp.abs(by_band).max()))
    # The loops stopped after the last free point (N - 3), per lane: the same directions.
    points = jnp.full(len(curves), N - 3)
    leading = jax.jit(jax.vmap(banded.banded_solve))(bands, grads, points)
    np.testing.assert_allclose(leading, by_band, atol=1e-6 * float(jnp.abs(by_band).max()))
    # One system at a time the loops really stop there (custom_vmap: not under vmap).
    one = jax.jit(banded.banded_solve)
    looped = jnp.stack([one(b, g, p) for b, g, p in zip(bands, grads, points, strict=True)])
    np.testing.assert_allclose(looped, by_band, atol=SOLVE_RTOL * float(jnp.abs(by_band).max()))


def test_a_batch_of_solves_keeps_the_fixed_length_scans() -> None:
    # A batched loop of per-lane trip counts selects every lane's carry at each iteration
    # (4.3x slower for 64 lanes on the CPU): under vmap the solve must run its scans.
    rng = np.random.default_rng(1)
    blocks = jnp.asarray(np.stack([_random_band(rng, 13) for _ in range(3)]), jnp.float32)
    rhs = jnp.asarray(rng.normal(size=(3, 13, 3)), jnp.float32)
    points = jnp.asarray([13, 13, 13])
    batched = str(jax.make_jaxpr(jax.vmap(banded.banded_solve))(blocks, rhs, points))
    single = str(jax.make_jaxpr(banded.banded_solve)(blocks[0], rhs[0], points[0]))
    assert "scan" in batched and "while" not in batched
    assert "while" in single


def test_auto_picks_the_banded_solve_on_a_cpu_and_the_dense_one_elsewhere() -> None:
    assert banded.solve_for("auto", "cpu") is banded.banded_solve
    assert banded.solve_for("auto", "gpu") is banded.dense_solve
    assert banded.solve_for("dense", "cpu") is banded.dense_solve
    with pytest.raises(ValueError, match="unknown Newton solve 'lu'"):
        banded.solve_for("lu")


def test_refine_value_and_grad_is_the_combined_refine_stage() -> None:
    q, ref, dt = _curve()
    none = jnp.zeros((3, EGO.capacities.pairs_per_point, CAP))
    pairs = (none, none, jnp.zeros((EGO.capacities.pairs_per_point, CAP), bool))
    (total, _), grad = costs.combined_value_and_grad(
        q, N, dt, pairs, ref, 0.0, EGO.parameters.lambda_fitness, WEIGHTS,
        EGO.parameters.clearance, LIMITS,
        jnp.asarray(False), layout_axis_major=True,
    )  # fmt: skip
    value, grad_r = _objective(q, ref, dt)
    # The same sums in the same order; XLA may fuse the two programs differently (last bits).
    np.testing.assert_allclose(value, total, rtol=1e-6)
    np.testing.assert_allclose(grad_r, grad, rtol=1e-6, atol=1e-5)


def _pairs(q: jax.Array, seed: int = 2) -> tuple[jax.Array, jax.Array, jax.Array]:
    """Axis-major {p, v} pairs (3, K, CAP) around ``q`` with hinges off, cubic and quadratic.

    ``e = clearance + offset`` for a unit ``v`` and ``p = q + offset v``; offsets in
    [-0.8, 0.6] put ``e`` in [-0.3, 1.1] around EGO's clearance of 0.5.
    """
    rng = np.random.default_rng(seed)
    k = EGO.capacities.pairs_per_point
    v = rng.normal(size=(3, k, CAP))
    v /= np.linalg.norm(v, axis=0, keepdims=True)
    offset = rng.uniform(-0.8, 0.6, size=(k, CAP))
    p = np.asarray(q)[:, None, :] + offset[None] * v
    valid = rng.uniform(size=(k, CAP)) < 0.6
    return jnp.asarray(p, jnp.float32), jnp.asarray(v, jnp.float32), jnp.asarray(valid)


def _rebound_terms(pairs: tuple, dt: jax.Array, lam: float = 2.0) -> stage_objectives.ReboundTerms:
    return stage_objectives.ReboundTerms(
        N, dt, pairs, lam, WEIGHTS, EGO.parameters.clearance, LIMITS
    )


def test_rebound_value_and_grad_is_the_combined_rebound_stage() -> None:
    q, ref, dt = _curve()
    pairs = _pairs(q)
    (total, _), grad = costs.combined_value_and_grad(
        q, N, dt, pairs, ref, 2.0, EGO.parameters.lambda_fitness, WEIGHTS,
        EGO.parameters.clearance, LIMITS,
        jnp.asarray(True), layout_axis_major=True,
    )  # fmt: skip
    value, grad_r = stage_objectives.rebound_value_and_grad(q, _rebound_terms(pairs, dt))
    np.testing.assert_allclose(value, total, rtol=1e-6)
    np.testing.assert_allclose(grad_r, grad, rtol=1e-6, atol=1e-5)


def test_rebound_hessian_matches_autodiff_with_both_hinge_pieces() -> None:
    q, _, dt = _curve(speed=0.5)
    pairs = _pairs(q)
    e, active = costs.collision_depths(q, N, pairs, EGO.parameters.clearance)
    # Both pieces of the collision hinge, and velocity hinges, are active somewhere.
    assert int(jnp.sum(active & (e < EGO.parameters.clearance))) > 5
    assert int(jnp.sum(active & (e > EGO.parameters.clearance))) > 5
    terms = _rebound_terms(pairs, dt)
    hessian = jax.jit(jax.hessian(lambda x: stage_objectives.rebound_value_and_grad(x, terms)[0]))(
        q
    )
    expected = np.asarray(hessian).transpose(1, 0, 3, 2).reshape(CAP * 3, CAP * 3)
    got = _band_to_dense(np.asarray(newton.rebound_hessian(q, terms), np.float64))
    np.testing.assert_allclose(got, expected, atol=1e-5 * np.abs(expected).max())


def test_rebound_newton_steps_converge_to_egos_tolerance() -> None:
    q, _, dt = _smooth_curve()
    terms = _rebound_terms(_pairs(q, seed=3), dt)
    free = costs.free_mask(N, CAP)
    x = jax.jit(lambda y: newton.stage_start(y, terms, free, 5))(q)
    value, grad = stage_objectives.rebound_value_and_grad(x, terms)
    assert float(value) < float(stage_objectives.rebound_value_and_grad(q, terms)[0])
    g_free = np.asarray(grad)[:, np.asarray(free)]
    assert (
        np.linalg.norm(g_free) < EGO.solver.rebound.g_epsilon * EGO.solver.gradient_scale
    )  # EGO's test
    np.testing.assert_array_equal(
        np.asarray(x)[:, ~np.asarray(free)], np.asarray(q)[:, ~np.asarray(free)]
    )


def test_refine_hessian_matches_autodiff_with_active_hinges() -> None:
    q, ref, dt = _curve(speed=0.5)  # 2.5 m/s per axis on average: velocity hinges active
    vel = (q[:, 1:] - q[:, :-1]) / dt
    assert int(jnp.sum(jnp.abs(vel[:, : N - 1]) > EGO.parameters.max_vel)) > 10
    hessian = jax.jit(jax.hessian(lambda x: _objective(x, ref, dt)[0]))(q)  # (3, CAP, 3, CAP)
    expected = np.asarray(hessian).transpose(1, 0, 3, 2).reshape(CAP * 3, CAP * 3)
    band = newton.refine_hessian(q, _terms(ref, dt))
    got = _band_to_dense(np.asarray(band, np.float64))
    np.testing.assert_allclose(got, expected, atol=1e-5 * np.abs(expected).max())


@pytest.mark.parametrize("curve, steps", [("smooth", EGO.solver.refine_newton_steps), ("rough", 5)])
def test_newton_steps_reach_the_minimiser_without_moving_fixed_points(
    curve: str, steps: int
) -> None:
    # rough: a random walk with dozens of hinges active, which takes a few more steps.
    q, ref, dt = _smooth_curve() if curve == "smooth" else _curve()
    free = costs.free_mask(N, CAP)
    start = jax.jit(lambda x: newton.stage_start(x, _terms(ref, dt), free, steps))
    x = start(q)
    value0, _ = _objective(q, ref, dt)
    value, grad = _objective(x, ref, dt)
    assert float(value) < float(value0)
    g_free = np.asarray(grad)[:, np.asarray(free)]
    assert (
        np.linalg.norm(g_free) < EGO.solver.refine.g_epsilon * EGO.solver.gradient_scale
    )  # EGO's test
    np.testing.assert_array_equal(
        np.asarray(x)[:, ~np.asarray(free)], np.asarray(q)[:, ~np.asarray(free)]
    )
    # Each step only goes down (Armijo), so one step lies between the start and four steps.
    one, _ = _objective(
        jax.jit(lambda y: newton.stage_start(y, _terms(ref, dt), free, 1))(q), ref, dt
    )
    assert float(value) <= float(one) <= float(value0)


def test_the_refinement_solver_stops_almost_at_once_from_the_newton_start() -> None:
    q, ref, dt = _smooth_curve()
    free = costs.free_mask(N, CAP)
    mask = jnp.broadcast_to(free, q.shape)

    def run(x0: jax.Array) -> lbfgs.LbfgsResult:
        def vg(x: jax.Array) -> tuple:
            value, grad = _objective(x, ref, dt)
            return (value, value), grad

        return lbfgs.minimize(
            vg, x0, EGO.solver.refine, variables=mask, x_scale=EGO.solver.gradient_scale
        )

    from_refit = jax.jit(run)(q)
    from_newton = jax.jit(run)(
        newton.stage_start(q, _terms(ref, dt), free, EGO.solver.refine_newton_steps)
    )
    assert int(from_refit.evaluations) > 20
    assert int(from_newton.evaluations) <= 3
    assert float(from_newton.value) <= float(from_refit.value) * (1.0 + 1e-4)


def test_a_degenerate_reference_gives_finite_points() -> None:
    q, _, dt = _curve()
    still = jnp.zeros((3, CAP - 2), jnp.float32)  # no tangent anywhere: the fitness term vanishes
    free = costs.free_mask(N, CAP)
    x = jax.jit(lambda y: newton.stage_start(y, _terms(still, dt), free, 3))(q)
    assert bool(jnp.all(jnp.isfinite(x)))
    assert float(_objective(x, still, dt)[0]) <= float(_objective(q, still, dt)[0])


def test_bad_newton_settings_raise() -> None:
    with pytest.raises(ValueError, match="refine_newton_steps"):
        EgoConfig(solver=SolverOptions(refine_newton_steps=-1)).validate()
    with pytest.raises(ValueError, match="rebound_newton_steps"):
        EgoConfig(solver=SolverOptions(rebound_newton_steps=-2)).validate()
    with pytest.raises(ValueError, match="unknown Newton solve 'cg'"):
        EgoConfig(solver=SolverOptions(newton_solve="cg")).validate()
