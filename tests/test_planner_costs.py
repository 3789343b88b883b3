"""Cost terms and the L-BFGS solver against independent references.

Costs against loop transcriptions of bspline_optimizer.cpp, gradients against finite differences
and autodiff, the solver against the two-loop recursion and scipy.
"""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.optimize

from jaxfly.planner import costs, lbfgs

N, K = 14, 3  # capacity 14, 12 valid points
N_VALID = 12
DT = 0.25

FLOAT32_EPS = float(np.finfo(np.float32).eps)


@pytest.fixture(scope="module")
def problem() -> dict:
    rng = np.random.default_rng(0)
    t = np.arange(N) * DT
    q = np.stack([2.2 * t, np.sin(2.0 * t), 0.5 * np.cos(3.0 * t)], axis=1) + 0.05 * rng.normal(
        size=(N, 3)
    )
    q[N_VALID:] = q[N_VALID - 1]
    p = q[:, None, :] + 0.3 * rng.normal(size=(N, K, 3))
    v = rng.normal(size=(N, K, 3))
    v /= np.linalg.norm(v, axis=-1, keepdims=True)
    valid = rng.random((N, K)) < 0.7
    ref = q[:-2] + 0.05 * rng.normal(size=(N - 2, 3))
    return dict(q=q, p=p, v=v, valid=valid, ref=ref)


def _smooth_ref(q: np.ndarray, n: int) -> float:
    return sum(
        float(np.sum((q[i + 3] - 3 * q[i + 2] + 3 * q[i + 1] - q[i]) ** 2)) for i in range(n - 3)
    )


def _collision_ref(q, p, v, valid, n, s) -> float:
    a, b, c = 3 * s, -3 * s * s, s**3
    cost = 0.0
    for i in range(3, n - 3):
        for j in range(p.shape[1]):
            if not valid[i, j]:
                continue
            e = s - float(np.dot(q[i] - p[i, j], v[i, j]))
            if e < 0:
                continue
            cost += e**3 if e < s else a * e * e + b * e + c
    return cost


def _feasibility_ref(q, n, dt, vmax, amax) -> float:
    cost = 0.0
    for i in range(n - 1):
        vi = (q[i + 1] - q[i]) / dt
        for x in vi:
            if abs(x) > vmax:
                cost += (abs(x) - vmax) ** 2 / dt**2
    for i in range(n - 2):
        ai = (q[i + 2] - 2 * q[i + 1] + q[i]) / dt**2
        for x in ai:
            if abs(x) > amax:
                cost += (abs(x) - amax) ** 2
    return cost


def _fitness_ref(q, n, ref) -> float:
    cost = 0.0
    for i in range(2, n - 2):
        x = (q[i - 1] + 4 * q[i] + q[i + 1]) / 6 - ref[i - 1]
        t = ref[i] - ref[i - 2]
        t = t / np.linalg.norm(t)
        cost += np.dot(x, t) ** 2 / 25 + np.sum(np.cross(x, t) ** 2)
    return cost


def _terms(problem: dict) -> dict:
    pr = problem
    return {
        "smoothness": (lambda q: costs.smoothness(q, N_VALID), _smooth_ref(pr["q"], N_VALID)),
        "collision": (
            lambda q: costs.collision(
                q,
                N_VALID,
                jnp.asarray(pr["p"]),
                jnp.asarray(pr["v"]),
                jnp.asarray(pr["valid"]),
                0.5,
            ),
            _collision_ref(pr["q"], pr["p"], pr["v"], pr["valid"], N_VALID, 0.5),
        ),
        "feasibility": (
            lambda q: costs.feasibility(q, N_VALID, DT, 2.0, 3.0),
            _feasibility_ref(pr["q"], N_VALID, DT, 2.0, 3.0),
        ),
        "fitness": (
            lambda q: costs.fitness(q, N_VALID, jnp.asarray(pr["ref"])),
            _fitness_ref(pr["q"], N_VALID, pr["ref"]),
        ),
    }


@pytest.mark.parametrize("name", ["smoothness", "collision", "feasibility", "fitness"])
def test_cost_matches_cpp_loops(problem: dict, name: str) -> None:
    fun, want = _terms(problem)[name]
    assert want > 0.0, "the fixture must activate every term"
    got = float(jax.jit(fun)(jnp.asarray(problem["q"], jnp.float32)))
    np.testing.assert_allclose(got, want, rtol=2e-4)


@pytest.mark.parametrize("name", ["smoothness", "collision", "feasibility", "fitness"])
def test_gradient_matches_finite_differences(problem: dict, name: str) -> None:
    fun, _ = _terms(problem)[name]
    q = jnp.asarray(problem["q"], jnp.float32)
    grad = np.asarray(jax.jit(jax.grad(fun))(q))
    assert np.all(np.isfinite(grad))
    rng = np.random.default_rng(1)
    f = jax.jit(fun)
    eps = 1e-3  # float32: central differences accurate to ~1e-4 relative on these scales
    for _ in range(6):
        direction = rng.normal(size=q.shape).astype(np.float32)
        fd = (float(f(q + eps * direction)) - float(f(q - eps * direction))) / (2 * eps)
        an = float(np.sum(grad * direction))
        assert abs(an - fd) <= 1e-2 * max(1.0, abs(fd)), (an, fd)


def test_closed_form_gradient_equals_autodiff(problem: dict) -> None:
    # The planner's hot loop uses hand-written gradients (as the C++); they must equal jax.grad.
    pr = problem
    pairs = (jnp.asarray(pr["p"]), jnp.asarray(pr["v"]), jnp.asarray(pr["valid"]))
    ref = jnp.asarray(pr["ref"])
    args = (N_VALID, DT, pairs, ref, 0.7, 0.9, (1.0, 0.1), 0.5, (2.0, 3.0))
    q = jnp.asarray(pr["q"], jnp.float32)
    (value, smooth), grad = jax.jit(lambda x: costs.combined_value_and_grad(x, *args))(q)
    (want, want_smooth), want_grad = jax.jit(
        jax.value_and_grad(lambda x: costs.combined_cost(x, *args), has_aux=True)
    )(q)
    np.testing.assert_allclose(value, want, rtol=1e-5)
    np.testing.assert_allclose(smooth, want_smooth, rtol=1e-6)
    np.testing.assert_allclose(
        grad, want_grad, rtol=1e-4, atol=1e-4 * float(jnp.max(jnp.abs(want_grad)))
    )


def _two_loop(g, s_list, y_list):
    q = g.copy()
    alphas = []
    for s, y in reversed(list(zip(s_list, y_list, strict=True))):
        rho = 1.0 / np.dot(y, s)
        a = rho * np.dot(s, q)
        alphas.append(a)
        q -= a * y
    s, y = s_list[-1], y_list[-1]
    r = np.dot(s, y) / np.dot(y, y) * q
    for (s, y), a in zip(zip(s_list, y_list, strict=True), reversed(alphas), strict=True):
        rho = 1.0 / np.dot(y, s)
        b = rho * np.dot(y, r)
        r += s * (a - b)
    return r


def _rosen(x: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Rosenbrock's function of the flattened x, itself as aux."""
    x = x.reshape(-1)
    f = jnp.sum(100.0 * (x[1:] - x[:-1] ** 2) ** 2 + (1.0 - x[:-1]) ** 2)
    return f, f


def test_compact_product_equals_two_loop_recursion() -> None:
    rng = np.random.default_rng(2)
    dim, m = 12, 6
    a = rng.normal(size=(dim, dim))
    hess = a @ a.T + dim * np.eye(dim)
    g = rng.normal(size=dim)
    for used in (4, 9):  # part-filled, and wrapped around the ring
        s_list = [rng.normal(size=dim) for _ in range(used)]
        y_list = [hess @ s for s in s_list]
        mem = lbfgs.empty_memory(m, dim, jnp.float32)
        for s, y in zip(s_list, y_list, strict=True):
            mem = lbfgs.push(mem, jnp.asarray(s, jnp.float32), jnp.asarray(y, jnp.float32))
        # The incrementally updated Gram matrices equal the direct products.
        np.testing.assert_allclose(
            mem.sy, np.asarray(mem.s) @ np.asarray(mem.y).T, rtol=1e-5, atol=1e-3
        )
        np.testing.assert_allclose(
            mem.yy, np.asarray(mem.y) @ np.asarray(mem.y).T, rtol=1e-5, atol=1e-3
        )
        got = jax.jit(lbfgs.inverse_hessian_product)(jnp.asarray(g, jnp.float32), mem)
        want = _two_loop(g, s_list[-m:], y_list[-m:])
        np.testing.assert_allclose(got, want, rtol=2e-4, atol=1e-5)


def test_lbfgs_matches_scipy_on_rosenbrock() -> None:
    x0 = jnp.asarray(np.linspace(-1.2, 1.0, 6).reshape(2, 3), jnp.float32)
    vg = jax.value_and_grad(_rosen, has_aux=True)
    # float32: a gradient test at 1e-5 sits on the rounding floor near the optimum.
    cfg = lbfgs.LbfgsConfig(memory=8, max_iterations=500, g_epsilon=1e-4)
    res = jax.jit(lambda x: lbfgs.minimize(vg, x, cfg))(x0)
    x_init = np.asarray(x0, np.float64).ravel()
    ref = scipy.optimize.minimize(
        scipy.optimize.rosen, x_init, jac=scipy.optimize.rosen_der, method="L-BFGS-B"
    )
    assert ref.success
    assert bool(res.converged)
    np.testing.assert_allclose(np.asarray(res.x).ravel(), ref.x, atol=2e-3)
    np.testing.assert_allclose(np.asarray(res.x).ravel(), np.ones(6), atol=2e-3)


def test_lbfgs_stop_fn_and_fixed_variables() -> None:
    target = jnp.arange(6.0).reshape(2, 3)
    mask = jnp.array([[True, True, False], [True, False, True]])

    def quad(x: jax.Array) -> tuple[jax.Array, jax.Array]:
        f = jnp.sum((x - target) ** 2)
        return f, f

    def vg(x):
        # The full gradient: the solver itself must keep the fixed variables where they are.
        return jax.value_and_grad(quad, has_aux=True)(x)

    x0 = jnp.zeros((2, 3))
    cfg = lbfgs.LbfgsConfig(g_epsilon=1e-6)
    res = jax.jit(lambda x: lbfgs.minimize(vg, x, cfg, variables=mask))(x0)
    np.testing.assert_allclose(res.x, jnp.where(mask, target, 0.0), atol=1e-4)
    assert np.all(np.asarray(res.x)[~np.asarray(mask)] == 0.0)  # fixed: not moved at all
    stop = lambda x, a, e: e >= 2  # noqa: E731 - stop after the first accepted step
    stopped = jax.jit(lambda x: lbfgs.minimize(vg, x, cfg, stop_fn=stop))(x0)
    assert bool(stopped.stopped) and int(stopped.iterations) == 1


def test_run_resumed_with_its_memory_continues_the_uninterrupted_run() -> None:
    """A run stopped early and restarted with its memory takes the uninterrupted run's steps.

    The resumed run re-evaluates its start (one extra evaluation), then its first trial is the
    full quasi-Newton step the stopped run would have taken, so both reach the same point.
    """
    vg = jax.value_and_grad(_rosen, has_aux=True)
    cfg = lbfgs.LbfgsConfig(memory=8, max_iterations=500, g_epsilon=1e-4)
    x0 = jnp.asarray(np.linspace(-1.2, 1.0, 6).reshape(2, 3), jnp.float32)

    def run(x, memory=None, stop=None):  # noqa: ANN001, ANN202
        st = lbfgs.start(vg, x, cfg, memory=memory)
        step = lambda s: lbfgs.trial_step(vg, s, cfg, x.shape, stop)  # noqa: E731
        return jax.lax.while_loop(lambda s: ~s.done, step, st)

    whole = jax.jit(run)(x0)
    first = jax.jit(lambda x: run(x, stop=lambda x, a, e: e >= 15))(x0)
    assert bool(first.stopped) and int(first.mem.count) > 0
    resumed = jax.jit(run)(first.x.reshape(x0.shape), first.mem)
    assert bool(whole.converged) and bool(resumed.converged)
    assert int(first.it) + int(resumed.it) == int(whole.it)
    assert int(first.evals) + int(resumed.evals) == int(whole.evals) + 1
    np.testing.assert_allclose(resumed.x, whole.x, atol=1e-5)
    cold = jax.jit(run)(first.x.reshape(x0.shape))  # the same start without the memory
    assert int(cold.evals) > int(resumed.evals)


def test_inactive_trial_step_leaves_the_memory_untouched() -> None:
    """``active=False`` (a waiting lane of a batch) writes no pair and resets no memory."""

    def bowl(x: jax.Array) -> tuple[jax.Array, jax.Array]:
        f = jnp.sum((x - 1.0) ** 2 * jnp.arange(1.0, 7.0).reshape(x.shape))
        return f, f

    vg = jax.value_and_grad(bowl, has_aux=True)
    cfg = lbfgs.LbfgsConfig(memory=4)
    x0 = jnp.zeros((2, 3))
    step = jax.jit(lambda s, a: lbfgs.trial_step(vg, s, cfg, x0.shape, active=a))
    st = lbfgs.start(vg, x0, cfg)
    for _ in range(4):  # a few accepted steps: the memory holds pairs
        st = step(st, jnp.asarray(True))
    assert int(st.mem.count) > 0
    frozen = step(st, jnp.asarray(False))
    for before, after in zip(st.mem, frozen.mem, strict=True):
        np.testing.assert_array_equal(after, before)
    live = step(st, jnp.asarray(True))
    assert int(live.mem.head) != int(st.mem.head) or int(live.mem.count) != int(st.mem.count)


def test_inverse_factor_is_kept_exact_through_pushes_and_reset() -> None:
    """``r_inv`` stays the inverse of R (S'Y's upper triangle, chronological) as pairs roll."""
    rng = np.random.default_rng(4)
    dim, m = 10, 4
    a = rng.normal(size=(dim, dim))
    hess = a @ a.T + dim * np.eye(dim)
    mem = lbfgs.empty_memory(m, dim, jnp.float32)
    push = jax.jit(lbfgs.push)
    history = []
    for step in range(7):  # fills the ring, then overwrites the oldest pairs
        s = rng.normal(size=dim)
        history.append((s, hess @ s))
        mem = push(mem, jnp.asarray(s, jnp.float32), jnp.asarray(hess @ s, jnp.float32))
        count, head = int(mem.count), int(mem.head)
        chrono = [(head - count + i) % m for i in range(count)]  # oldest first
        for slot, (s_ref, _) in zip(chrono, history[-count:], strict=True):
            np.testing.assert_allclose(mem.s[slot], s_ref, rtol=1e-6)
        sy = np.asarray(mem.s, np.float64)[chrono] @ np.asarray(mem.y, np.float64)[chrono].T
        r_inv = np.asarray(mem.r_inv, np.float64)[np.ix_(chrono, chrono)]
        np.testing.assert_allclose(r_inv @ np.triu(sy), np.eye(count), atol=2e-4, err_msg=f"{step}")
    # A pair that is not kept leaves the memory as it was.
    skipped = jax.jit(lbfgs.push)(mem, jnp.ones(dim), jnp.ones(dim), jnp.asarray(False))
    for before, after in zip(mem, skipped, strict=True):
        np.testing.assert_allclose(after, before, rtol=1e-6, atol=1e-6)
    # After a reset the stale rows must not contribute: H g is the plain gradient again.
    g = jnp.asarray(rng.normal(size=dim), jnp.float32)
    np.testing.assert_allclose(
        lbfgs.inverse_hessian_product(g, mem._replace(count=mem.count * 0)), g, atol=1e-6
    )


@pytest.mark.parametrize("reduce", [False, True])
def test_fused_memory_update_equals_push_then_product(reduce: bool) -> None:
    """push_and_product (two passes over S, Y) = push + inverse_hessian_product, kept or not."""
    rng = np.random.default_rng(5)
    dim, m = 11, 4
    a = rng.normal(size=(dim, dim))
    hess = a @ a.T + dim * np.eye(dim)
    fused = jax.jit(lambda *args: lbfgs.push_and_product(*args, reduce=reduce))
    ref = lbfgs.empty_memory(m, dim, jnp.float32)
    mem = ref
    for step in range(9):  # fills the ring, wraps it, skips every third pair
        s = jnp.asarray(rng.normal(size=dim), jnp.float32)
        y = jnp.asarray(hess, jnp.float32) @ s
        g = jnp.asarray(rng.normal(size=dim), jnp.float32)
        keep = jnp.asarray(step % 3 != 2)
        ref = lbfgs.push(ref, s, y, keep)
        want = lbfgs.inverse_hessian_product(g, ref)
        mem, got = fused(mem, s, y, keep, g, (jnp.dot(s, y), jnp.dot(y, y)))
        np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-5, err_msg=f"{step}")
        for name, x, x_ref in zip(ref._fields, mem, ref, strict=True):
            scale = 1e-5 * max(1.0, float(np.max(np.abs(x_ref))))
            np.testing.assert_allclose(x, x_ref, rtol=1e-5, atol=scale, err_msg=f"{step} {name}")


@pytest.mark.parametrize("products", ["fused", "fused_reduce"])
def test_solver_products_give_the_same_minimum(products: str) -> None:
    vg = jax.value_and_grad(_rosen, has_aux=True)
    x0 = jnp.asarray(np.linspace(-1.2, 1.0, 6).reshape(2, 3), jnp.float32)
    cfg = lbfgs.LbfgsConfig(max_iterations=500, g_epsilon=1e-4)
    base = lbfgs.minimize(vg, x0, cfg)
    other = lbfgs.minimize(vg, x0, dataclasses.replace(cfg, products=products))
    assert bool(base.converged) and bool(other.converged)
    np.testing.assert_allclose(other.x, base.x, atol=1e-3)
    # Rounding may move an iteration or two, not the run.
    assert abs(int(other.iterations) - int(base.iterations)) <= 0.1 * int(base.iterations) + 2


def test_solver_config_rejects_unknown_products() -> None:
    with pytest.raises(ValueError, match="products must be one of"):
        lbfgs.LbfgsConfig(products="blas").validate()


@pytest.mark.parametrize("rebound", [True, False])
def test_stage_objective_equals_combined_with_the_other_weight_zero(
    problem: dict, rebound: bool
) -> None:
    pr = problem
    pairs = (jnp.asarray(pr["p"]), jnp.asarray(pr["v"]), jnp.asarray(pr["valid"]))
    lam_c, lam_f = (0.7, 0.0) if rebound else (0.0, 0.9)
    args = (N_VALID, DT, pairs, jnp.asarray(pr["ref"]), lam_c, lam_f, (1.0, 0.1), 0.5, (2.0, 3.0))
    q = jnp.asarray(pr["q"], jnp.float32)
    (value, smooth), grad = jax.jit(lambda x, r: costs.combined_value_and_grad(x, *args, r))(
        q, jnp.asarray(rebound)
    )
    (want, want_smooth), want_grad = jax.jit(lambda x: costs.combined_value_and_grad(x, *args))(q)
    assert float(want) > float(want_smooth) > 0.0  # the stage's own term is active
    # The same sums in the same order, less an exact zero; XLA may still reduce in another
    # order inside a different fusion (1 ulp seen).
    np.testing.assert_allclose(value, want, rtol=4 * FLOAT32_EPS)
    np.testing.assert_allclose(smooth, want_smooth, rtol=4 * FLOAT32_EPS)
    np.testing.assert_allclose(grad, want_grad, rtol=4 * FLOAT32_EPS, atol=1e-6)
