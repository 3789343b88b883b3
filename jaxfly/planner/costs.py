"""EGO-Planner's cost terms over control points, as ``bspline_optimizer.cpp`` computes them.

The terms take the padded control points ``q`` (N, 3) and the number ``n`` of valid ones;
stencils that reach past ``n`` are masked out. :func:`combined_value_and_grad`, the optimiser's
hot loop, gives the objective and its gradient in closed form (as the C++), on axis-major arrays
inside. ``tests/test_planner_costs.py`` checks values against loop transcriptions of the C++ and
gradients against finite differences and ``jax.grad``.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax import lax

from jaxfly.planner.bspline import ORDER


def free_mask(n: jax.Array, capacity: int) -> jax.Array:
    """Control points the optimiser moves: ``ORDER <= i < n - ORDER`` (first/last 3 fixed)."""
    i = jnp.arange(capacity)
    return (i >= ORDER) & (i < n - ORDER)


def smoothness(q: jax.Array, n: jax.Array) -> jax.Array:
    """Jerk smoothness ``sum |Q_{i+3} - 3 Q_{i+2} + 3 Q_{i+1} - Q_i|^2`` (no 1/dt^3, as the C++)."""
    jerk = q[3:] - 3.0 * q[2:-1] + 3.0 * q[1:-2] - q[:-3]
    valid = jnp.arange(jerk.shape[0]) < n - 3
    return jnp.sum(jnp.where(valid, jnp.sum(jerk * jerk, axis=-1), 0.0))


def collision(
    q: jax.Array,
    n: jax.Array,
    pair_p: jax.Array,
    pair_v: jax.Array,
    pair_valid: jax.Array,
    clearance: float,
) -> jax.Array:
    """The {p, v} collision penalty on the free control points (``calcDistanceCostRebound``).

    With ``d = (Q_i - p_ij) . v_ij`` and ``e = clearance - d``: 0 for ``e <= 0``, ``e^3`` up to
    ``e = clearance``, then the C2 quadratic ``3 s e^2 - 3 s^2 e + s^3``.

    Args:
        q: Control points (N, 3).
        n: Number of valid control points.
        pair_p: Anchor points (N, K, 3).
        pair_v: Unit push directions (N, K, 3).
        pair_valid: Which pairs exist (N, K).
        clearance: EGO's ``dist0`` [m].
    """
    d = jnp.sum((q[:, None, :] - pair_p) * pair_v, axis=-1)
    e = clearance - d
    s = clearance
    cubic = e * e * e
    quad = 3.0 * s * e * e - 3.0 * s * s * e + s * s * s
    cost = jnp.where(e <= 0.0, 0.0, jnp.where(e <= s, cubic, quad))
    use = pair_valid & free_mask(n, q.shape[0])[:, None]
    return jnp.sum(jnp.where(use, cost, 0.0))


def feasibility(
    q: jax.Array, n: jax.Array, dt: jax.Array, max_vel: float, max_acc: float
) -> jax.Array:
    """Per-axis quadratic hinges on velocity and acceleration control points.

    Velocity: ``(|v| - v_max)^2 / dt^2`` (the C++'s extra 1/dt^2 balances the magnitudes);
    acceleration: ``(|a| - a_max)^2``. No jerk term and no elastic margin, as the code.
    """
    vel = (q[1:] - q[:-1]) / dt
    acc = (q[2:] - 2.0 * q[1:-1] + q[:-2]) / (dt * dt)
    v_over = jnp.maximum(jnp.abs(vel) - max_vel, 0.0)
    a_over = jnp.maximum(jnp.abs(acc) - max_acc, 0.0)
    v_valid = (jnp.arange(vel.shape[0]) < n - 1)[:, None]
    a_valid = (jnp.arange(acc.shape[0]) < n - 2)[:, None]
    cost_v = jnp.sum(jnp.where(v_valid, v_over * v_over, 0.0)) / (dt * dt)
    cost_a = jnp.sum(jnp.where(a_valid, a_over * a_over, 0.0))
    return cost_v + cost_a


def fitness(
    q: jax.Array, n: jax.Array, ref: jax.Array, along_sq: float = 25.0, across_sq: float = 1.0
) -> jax.Array:
    """Anisotropic curve fitting to reference points (refinement, ``calcFitnessCost``).

    For ``i = 2 .. n - 3``: ``x = (Q_{i-1} + 4 Q_i + Q_{i+1}) / 6 - ref_{i-1}`` (the curve at a
    knot minus the reference there), tangent ``t = normalize(ref_i - ref_{i-2})``, cost
    ``(x.t)^2 / a^2 + |x cross t|^2 / b^2`` with ``a^2 = 25, b^2 = 1``.

    Args:
        q: Control points (N, 3).
        n: Number of valid control points.
        ref: Reference points (N - 2, 3), sampled from the time-stretched curve at its knots.
        along_sq: a^2 (along-tangent tolerance squared).
        across_sq: b^2 (cross-tangent tolerance squared).
    """
    cap = q.shape[0]
    i = jnp.arange(2, cap - 1)  # i + 1 <= cap - 1
    knot = (q[i - 1] + 4.0 * q[i] + q[i + 1]) / 6.0
    x = knot - ref[i - 1]
    tangent = ref[jnp.minimum(i, ref.shape[0] - 1)] - ref[i - 2]
    norm = jnp.linalg.norm(tangent, axis=-1, keepdims=True)
    t = tangent / jnp.where(norm > 1e-12, norm, 1.0)
    along = jnp.sum(x * t, axis=-1)
    across = jnp.cross(x, t)
    f = along * along / along_sq + jnp.sum(across * across, axis=-1) / across_sq
    valid = i <= n - ORDER
    return jnp.sum(jnp.where(valid, f, 0.0))


def combined_cost(
    q: jax.Array,
    n: jax.Array,
    dt: jax.Array,
    pairs: tuple[jax.Array, jax.Array, jax.Array],
    ref: jax.Array,
    lambda_collision: jax.Array,
    lambda_fitness: jax.Array,
    weights: tuple[float, float],
    clearance: float,
    limits: tuple[float, float],
) -> tuple[jax.Array, jax.Array]:
    """``ls Js + lc Jc + ld Jd + lf Jf``; returns (cost, smoothness).

    ``combineCostRebound`` is ``lf = 0``; ``combineCostRefine`` is ``lc = 0``. One function for
    both stages lets the planner compile a single solver.
    """
    lambda_smooth, lambda_feas = weights
    j_s = smoothness(q, n)
    total = (
        lambda_smooth * j_s
        + lambda_collision * collision(q, n, *pairs, clearance)
        + lambda_feas * feasibility(q, n, dt, *limits)
        + lambda_fitness * fitness(q, n, ref)
    )
    return total, j_s


# The closed-form gradient below works on axis-major arrays: control points (3, N), pairs
# (3, K, N), reference points (3, N - 2). With the N points as the minor dimension XLA:CPU
# vectorises the stencils across points; with (N, 3) every operation runs on rows of three
# (in a loop of one problem: 1.8 -> 0.33 us per cost-and-gradient evaluation).


def _adjoint(rows: jax.Array, coeffs: tuple[float, ...], first: int, size: int) -> jax.Array:
    """The transpose of a stencil: ``out[:, r] = sum_j coeffs[j] * rows[:, r - first - j]``.

    ``rows[:, k]`` is the stencil applied at control points ``first + k .. first + k + J - 1``,
    so its gradient adds ``coeffs[j] * rows[:, k]`` to point ``first + k + j``; the result is
    (3, size). One zero-padded copy of ``rows`` and J shifted slices of it: XLA:CPU compiles
    that to one loop, where padding each term separately costs ~4x as much in the hot loop.
    """
    taps = len(coeffs)
    before, after = first + taps - 1, size - rows.shape[1] - first
    padded = jnp.pad(rows, ((0, 0), (before, after)))
    out = None
    for j, c in enumerate(coeffs):
        term = c * padded[:, taps - 1 - j : taps - 1 - j + size]
        out = term if out is None else out + term
    return out


def smooth_feasible_vg(
    q: jax.Array, n: jax.Array, dt: jax.Array, weights: tuple, limits: tuple
) -> tuple[jax.Array, ...]:
    """The terms both stages share: ``(ls Js, ld Jd, Js, ls dJs, ld dJd)``, q axis-major.

    Returned apart so that every caller sums the four terms in one order (``ls Js + lc Jc +
    ld Jd + lf Jf``), which keeps the staged and the combined objective bit for bit equal.
    """
    cap = q.shape[1]
    lambda_smooth, lambda_feas = weights
    max_vel, max_acc = limits
    idx = jnp.arange(cap)
    # Smoothness: jerk stencil (-1, 3, -3, 1).
    jerk = q[:, 3:] - 3.0 * q[:, 2:-1] + 3.0 * q[:, 1:-2] - q[:, :-3]
    jerk = jnp.where(idx[: cap - 3] < n - 3, jerk, 0.0)
    j_s = jnp.sum(jerk * jerk)
    g_s = _adjoint(jerk, (-2.0, 6.0, -6.0, 2.0), 0, cap)
    # Feasibility: per-axis hinges on velocity and acceleration control points.
    inv = 1.0 / dt
    vel = (q[:, 1:] - q[:, :-1]) * inv
    acc = (q[:, 2:] - 2.0 * q[:, 1:-1] + q[:, :-2]) * inv * inv
    v_over = jnp.where(idx[: cap - 1] < n - 1, jnp.maximum(jnp.abs(vel) - max_vel, 0.0), 0.0)
    a_over = jnp.where(idx[: cap - 2] < n - 2, jnp.maximum(jnp.abs(acc) - max_acc, 0.0), 0.0)
    j_d = jnp.sum(v_over * v_over) * inv * inv + jnp.sum(a_over * a_over)
    dv = 2.0 * v_over * jnp.sign(vel) * inv**3  # d/dq through v = dq / dt
    da = 2.0 * a_over * jnp.sign(acc) * inv * inv
    g_d = _adjoint(dv, (-1.0, 1.0), 0, cap) + _adjoint(da, (1.0, -2.0, 1.0), 0, cap)
    return lambda_smooth * j_s, lambda_feas * j_d, j_s, lambda_smooth * g_s, lambda_feas * g_d


def collision_vg(
    q: jax.Array, n: jax.Array, pairs: tuple, clearance: float
) -> tuple[jax.Array, jax.Array]:
    """``Jc`` and its gradient: the hinge on ``clearance - (Q - p) . v`` (axis-major)."""
    pair_v = pairs[1]  # (3, K, N)
    e, active = collision_depths(q, n, pairs, clearance)
    sc = clearance
    cubic = e <= sc
    cost_c = jnp.where(cubic, e * e * e, 3.0 * sc * e * e - 3.0 * sc * sc * e + sc**3)
    slope = jnp.where(cubic, 3.0 * e * e, 6.0 * sc * e - 3.0 * sc * sc)
    j_c = jnp.sum(jnp.where(active, cost_c, 0.0))
    g_c = -jnp.sum(jnp.where(active, slope, 0.0) * pair_v, axis=1)
    return j_c, g_c


def collision_depths(
    q: jax.Array, n: jax.Array, pairs: tuple, clearance: float
) -> tuple[jax.Array, jax.Array]:
    """Each pair's ``e = clearance - (Q - p) . v`` and whether its hinge is active, (K, N).

    Pairs axis-major: (3, K, N), (3, K, N), (K, N); active: valid, on a free point, e > 0.
    """
    pair_p, pair_v, pair_valid = pairs
    use = pair_valid & free_mask(n, q.shape[1])
    e = clearance - jnp.sum((q[:, None, :] - pair_p) * pair_v, axis=0)
    return e, use & (e > 0.0)


def _cross(a: jax.Array, b: jax.Array) -> jax.Array:
    """Cross product of axis-major vectors (3, M).

    Written out because ``jnp.cross(..., axis=0)`` moves the axis last, back to rows of three.
    """
    return jnp.stack(
        [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]]
    )


def fitness_tangents(ref: jax.Array) -> jax.Array:
    """Unit tangents ``ref_i - ref_{i-2}`` at knots ``i = 2 .. N - 2`` (axis-major, (3, N - 3)).

    The last knot's is clamped to the last reference point; a tangent of (near) zero length
    is left as is.
    """
    cap = ref.shape[1] + 2
    tangent = jnp.concatenate([ref[:, 2:], ref[:, -1:]], axis=1) - ref[:, : cap - 3]
    # sqrt of a sum, not jnp.linalg.norm: XLA:CPU emits the latter as a slower reduction.
    norm = jnp.sqrt(jnp.sum(tangent * tangent, axis=0, keepdims=True))
    return tangent / jnp.where(norm > 1e-12, norm, 1.0)


def fitness_vg(q: jax.Array, n: jax.Array, ref: jax.Array) -> tuple[jax.Array, jax.Array]:
    """``Jf`` and its gradient: anisotropic distance of the knot points to the reference."""
    cap = q.shape[1]
    i = jnp.arange(2, cap - 1)
    x = (q[:, 1:-2] + 4.0 * q[:, 2:-1] + q[:, 3:]) / 6.0 - ref[:, 1 : cap - 2]
    t = fitness_tangents(ref)
    along = jnp.sum(x * t, axis=0, keepdims=True)
    fit_valid = i <= n - ORDER
    across = _cross(x, t)
    per_knot = along[0] ** 2 / 25.0 + jnp.sum(across * across, axis=0)
    j_f = jnp.sum(jnp.where(fit_valid, per_knot, 0.0))
    # C++: df/dx = 2 (x.t) t / a^2 + 2 / b^2 t x (x x t).
    df = jnp.where(fit_valid, 2.0 * along * t / 25.0 + 2.0 * _cross(t, across), 0.0) / 6.0
    return j_f, _adjoint(df, (1.0, 4.0, 1.0), 1, cap)


def refine_sum(shared: tuple, j_f: jax.Array, g_f: jax.Array, lambda_fitness: jax.Array) -> tuple:
    """``ls Js + ld Jd + lf Jf`` and its gradient, in the one order both callers use."""
    smooth, feasible, g_smooth, g_feasible = shared
    return (
        smooth + feasible + lambda_fitness * j_f,
        g_smooth + g_feasible + lambda_fitness * g_f,
    )


def rebound_sum(
    shared: tuple, j_c: jax.Array, g_c: jax.Array, lambda_collision: jax.Array
) -> tuple:
    """``ls Js + lc Jc + ld Jd`` and its gradient, in the one order both callers use."""
    smooth, feasible, g_smooth, g_feasible = shared
    return (
        smooth + lambda_collision * j_c + feasible,
        g_smooth + lambda_collision * g_c + g_feasible,
    )


def pairs_axis_major(pairs: tuple) -> tuple:
    """{p, v} pairs (N, K, 3), (N, K, 3), (N, K) as (3, K, N), (3, K, N), (K, N)."""
    pair_p, pair_v, pair_valid = pairs
    return pair_p.transpose(2, 1, 0), pair_v.transpose(2, 1, 0), pair_valid.T


def axis_major(pairs: tuple, ref: jax.Array) -> tuple[tuple, jax.Array]:
    """Pairs (N, K, 3) and reference points (N - 2, 3) in the closed form's layout."""
    return pairs_axis_major(pairs), ref.T


def combined_value_and_grad(
    q: jax.Array,
    n: jax.Array,
    dt: jax.Array,
    pairs: tuple[jax.Array, jax.Array, jax.Array],
    ref: jax.Array,
    lambda_collision: jax.Array,
    lambda_fitness: jax.Array,
    weights: tuple[float, float],
    clearance: float,
    limits: tuple[float, float],
    rebound: jax.Array | None = None,
    layout_axis_major: bool = False,
) -> tuple[tuple[jax.Array, jax.Array], jax.Array]:
    """:func:`combined_cost` and its gradient in closed form, as the C++ computes them.

    Every term is a short stencil over control points, so the gradient is a handful of fused
    elementwise operations; this is the planner's hot loop (``jax.grad`` of
    :func:`combined_cost` gives the same numbers, see the tests, at about twice the cost).

    Args:
        q: Control points (N, 3).
        n: Number of valid control points.
        dt: Knot interval.
        pairs: {p, v} pairs (anchors, directions, valid) of :func:`collision`.
        ref: Refinement reference points of :func:`fitness`.
        lambda_collision: Collision weight.
        lambda_fitness: Fitness weight.
        weights: ``(lambda_smooth, lambda_feasibility)``.
        clearance: EGO's ``dist0``.
        limits: ``(max_vel, max_acc)``.
        rebound: If given, only one stage's objective: ``combineCostRebound`` (collision, the
            fitness weight taken as 0) when True, else ``combineCostRefine`` (fitness, the
            collision weight taken as 0). Only that term is computed (``lax.cond``: one problem
            skips ~1 us of a ~5 us evaluation; under ``vmap`` both run and lanes select).
        layout_axis_major: ``q``, ``pairs`` and ``ref`` (and the gradient) are axis-major:
            (3, N), :func:`axis_major`'s layout. The optimiser keeps its variables that way;
            the default layout transposes in and out.

    Returns:
        ``((cost, smoothness), gradient)`` with the gradient over all N control points.
    """
    if not layout_axis_major:
        pairs_t, ref_t = axis_major(pairs, ref)
        value, grad = combined_value_and_grad(
            q.T, n, dt, pairs_t, ref_t, lambda_collision, lambda_fitness, weights, clearance,
            limits, rebound, layout_axis_major=True,
        )  # fmt: skip
        return value, grad.T
    smooth, feasible, j_s, g_smooth, g_feasible = smooth_feasible_vg(q, n, dt, weights, limits)

    # One order of the four sums everywhere (a zero term dropped: adding 0.0 is exact).
    def collision() -> tuple[jax.Array, jax.Array]:
        shared = (smooth, feasible, g_smooth, g_feasible)
        return rebound_sum(shared, *collision_vg(q, n, pairs, clearance), lambda_collision)

    def fit() -> tuple[jax.Array, jax.Array]:
        shared = (smooth, feasible, g_smooth, g_feasible)
        return refine_sum(shared, *fitness_vg(q, n, ref), lambda_fitness)

    if rebound is not None:
        total, grad = lax.cond(rebound, collision, fit)
        return (total, j_s), grad
    j_c, g_c = collision_vg(q, n, pairs, clearance)
    j_f, g_f = fitness_vg(q, n, ref)
    total = smooth + lambda_collision * j_c + feasible + lambda_fitness * j_f
    grad = g_smooth + lambda_collision * g_c + g_feasible + lambda_fitness * g_f
    return (total, j_s), grad
