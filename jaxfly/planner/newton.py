"""Newton starts of the optimiser's rounds: each objective minimised directly, L-BFGS then polishes.

Both of EGO's objectives are convex in the control points and piecewise smooth: the jerk term
is quadratic; the feasibility term a sum of squared hinges of linear functions; the
refinement's fitness term quadratic (its tangents come from the fixed reference points); the
rebound's collision term a sum of hinges, cubic then quadratic, of the linear ``clearance -
(Q - p) . v``. So a round's minimiser is a few damped Newton steps away (on the hinges' active
set, as the finite Newton method for squared hinges does), each one solve of a block-banded
system (:mod:`jaxfly.planner.numerics.banded`): a point couples to three neighbours on each
side (the jerk stencil), its three axes through the fitness term's tangent or a pair's direction.

EGO runs L-BFGS from the round's start point: ~95 evaluations a refinement and ~70 a rebound
round (300 mid forests), 98 % of them in the rebound stage once the refinement starts at its
Newton point. The solver's run and stopping tests stay EGO's; from the Newton iterate it usually
stops at its first evaluation, and a rebound round then ends by convergence, where EGO's would
more often have been stopped by a new obstacle after its fourth evaluation
(``SolverOptions.rebound_newton_steps``, ``docs/planner.md`` for what that changes).
"""

from __future__ import annotations

from collections.abc import Callable

import jax
import jax.numpy as jnp
from jax import lax

from jaxfly.planner import costs, stage_objectives
from jaxfly.planner.config import EgoConfig
from jaxfly.planner.numerics import banded, branches, masks

_ARMIJO = 1e-4
_STEPS = (1.0, 0.5, 0.25, 0.125)  # trial step lengths, all evaluated at once


def _stencil_band(weights: jax.Array, coeffs: tuple[float, ...], first: int, cap: int) -> jax.Array:
    """The lower band of ``sum_i c c^T (x) W_i``, a stencil ``c`` at points ``first + i ..``.

    Args:
        weights: Per stencil position i a 3 x 3 weight, (M, 3, 3).
        coeffs: The stencil's coefficients (at most banded.BAND + 1 of them).
        first: Point of the first position's first coefficient.
        cap: Number of points.

    Returns:
        (banded.BAND + 1, cap, 3, 3) with ``[d, p] = sum_a W_{p - first - a} c_a c_{a + d}``.
    """
    m = weights.shape[0]
    band = []
    for d in range(banded.BAND + 1):
        total = jnp.zeros((cap, 3, 3), weights.dtype)
        for a in range(len(coeffs) - d):
            start = first + a  # point p of position i is first + a + i
            placed = jnp.pad(weights, ((start, cap - start - m), (0, 0), (0, 0)))
            total = total + coeffs[a] * coeffs[a + d] * placed
        band.append(total)
    return jnp.stack(band)


def _diag(v: jax.Array) -> jax.Array:
    """Per-axis weights (M, 3) as diagonal blocks (M, 3, 3)."""
    return v[:, :, None] * jnp.eye(3, dtype=v.dtype)


def smooth_feasible_band(
    q: jax.Array, n: jax.Array, dt: jax.Array, weights: tuple, limits: tuple
) -> jax.Array:
    """Lower band of the jerk and feasibility terms' Hessian at ``q`` (the hinges active there).

    ``q`` (3, N) axis-major. Returns (BAND + 1, N, 3, 3) blocks over all N points.
    """
    lambda_smooth, lambda_feas = weights
    max_vel, max_acc = limits
    cap = q.shape[1]
    idx = jnp.arange(cap)
    eye = jnp.eye(3, dtype=q.dtype)
    jerk_w = 2.0 * lambda_smooth * (idx[: cap - 3] < n - 3).astype(q.dtype)
    band = _stencil_band(jerk_w[:, None, None] * eye, (-1.0, 3.0, -3.0, 1.0), 0, cap)
    inv2 = 1.0 / (dt * dt)
    vel = (q[:, 1:] - q[:, :-1]) / dt
    acc = (q[:, 2:] - 2.0 * q[:, 1:-1] + q[:, :-2]) * inv2
    v_on = (jnp.abs(vel) > max_vel) & (idx[: cap - 1] < n - 1)
    a_on = (jnp.abs(acc) > max_acc) & (idx[: cap - 2] < n - 2)
    hinge = 2.0 * lambda_feas * inv2 * inv2
    band = band + _stencil_band(_diag(hinge * v_on.T.astype(q.dtype)), (-1.0, 1.0), 0, cap)
    return band + _stencil_band(_diag(hinge * a_on.T.astype(q.dtype)), (1.0, -2.0, 1.0), 0, cap)


def fitness_band(n: jax.Array, ref: jax.Array, lambda_fitness: jax.Array | float) -> jax.Array:
    """Lower band of ``lf Jf``'s Hessian (constant: the tangents come from ``ref``, (3, N - 2))."""
    cap = ref.shape[1] + 2
    idx = jnp.arange(cap)
    metric = stage_objectives.fitness_metrics(ref)  # knots 2 .. cap - 2
    fit_on = (idx[2 : cap - 1] <= n - 3)[:, None, None]
    fit_w = (2.0 * lambda_fitness) * jnp.where(fit_on, metric, 0.0)
    return _stencil_band(fit_w, (1.0 / 6.0, 4.0 / 6.0, 1.0 / 6.0), 1, cap)


def collision_band(
    q: jax.Array, n: jax.Array, pairs: tuple, clearance: float, lambda_collision: jax.Array | float
) -> jax.Array:
    """Lower band of ``lc Jc``'s Hessian at ``q``: per point ``sum_k h''(e_k) v_k v_k^T``.

    A pair acts on its own point only, so only the diagonal blocks are non-zero; ``h''`` is
    ``6 e`` on the cubic part of the hinge and ``6 clearance`` on the quadratic one. The sum over
    a point's K pairs is spelled out (K is small) rather than left to a reduction XLA:CPU might
    hand to a matrix-product library (``jaxfly.xla_cpu``).
    """
    e, active = costs.collision_depths(q, n, pairs, clearance)  # (K, N)
    curv = jnp.where(active, 6.0 * jnp.minimum(e, clearance), 0.0) * lambda_collision
    v = pairs[1]  # (3, K, N)
    blocks = None
    for k in range(v.shape[1]):
        outer = curv[k][:, None, None] * v[:, k].T[:, :, None] * v[:, k].T[:, None, :]
        blocks = outer if blocks is None else blocks + outer
    return jnp.zeros((banded.BAND + 1, *blocks.shape), q.dtype).at[0].set(blocks)


def refine_hessian(q: jax.Array, terms: stage_objectives.RefineTerms) -> jax.Array:
    """Lower band of the refinement objective's Hessian at ``q`` (the hinges active there).

    ``q`` (3, N) axis-major, as :func:`stage_objectives.refine_value_and_grad`. Returns
    (BAND + 1, N, 3, 3) blocks over all N points (the fixed ones included).
    """
    n, dt, ref, lambda_fitness, weights, limits = terms
    return smooth_feasible_band(q, n, dt, weights, limits) + fitness_band(n, ref, lambda_fitness)


def rebound_hessian(q: jax.Array, terms: stage_objectives.ReboundTerms) -> jax.Array:
    """Lower band of the rebound objective's Hessian at ``q``, as :func:`refine_hessian`."""
    n, dt, pairs, lambda_collision, weights, clearance, limits = terms
    band = smooth_feasible_band(q, n, dt, weights, limits)
    return band + collision_band(q, n, pairs, clearance, lambda_collision)


def _restrict(band: jax.Array, free: jax.Array) -> jax.Array:
    """The band on the free points only, identity on the fixed ones (their step is 0)."""
    both = jnp.stack([free & masks.shift(free, -d, False) for d in range(banded.BAND + 1)])
    band = jnp.where(both[:, :, None, None], band, 0.0)
    return band.at[0].add(jnp.where(free, 0.0, 1.0)[:, None, None] * jnp.eye(3, dtype=band.dtype))


def newton_steps(
    q: jax.Array,
    value_and_grad: Callable[[jax.Array], tuple[jax.Array, jax.Array]],
    hessian: Callable[[jax.Array], jax.Array],
    free: jax.Array,
    steps: int | jax.Array,
    solve: banded.Solve = banded.banded_solve,
) -> jax.Array:
    """Damped Newton steps from ``q`` (3, N) on a convex objective.

    Args:
        q: Control points, axis-major (3, N).
        value_and_grad: ``x -> (value, gradient (3, N))``.
        hessian: ``x -> `` its lower band (BAND + 1, N, 3, 3).
        free: The points the optimiser moves, (N,).
        steps: Newton steps (each one solve and four trial evaluations at once); a traced
            count runs a loop of that many.
        solve: The linear solve (a value of ``banded.SOLVES``).

    Returns:
        The control points after the steps (fixed points unchanged); never worse than ``q``
        in the objective: a step is taken at the longest of 1, 1/2, 1/4, 1/8 of the Newton
        step that decreases the objective enough (Armijo), or not at all.
    """
    free_t = free.astype(q.dtype)
    # Past the last free point the restricted system is identity rows: the solve stops there.
    points = jnp.max(jnp.where(free, jnp.arange(free.shape[0]) + 1, 0))

    def value_and_free_grad(x: jax.Array) -> tuple[jax.Array, jax.Array]:
        value, grad = value_and_grad(x)
        return value, grad * free_t

    def step(_: int, x: jax.Array) -> jax.Array:
        value, grad = value_and_free_grad(x)
        band = _restrict(hessian(x), free)
        direction = -solve(band, grad.T, points).T * free_t
        slope = jnp.sum(grad * direction)
        lengths = jnp.asarray(_STEPS, x.dtype)
        trials = x[None] + lengths[:, None, None] * direction[None]
        values = jax.vmap(lambda t: value_and_free_grad(t)[0])(trials)
        good = jnp.isfinite(values) & (values <= value + _ARMIJO * lengths * slope) & (slope < 0.0)
        return jnp.where(jnp.any(good), trials[masks.first_index(good)], x)

    return lax.fori_loop(0, steps, step, q)


def _stage_functions(terms: stage_objectives.RefineTerms | stage_objectives.ReboundTerms) -> tuple:
    """The stage's ``(value_and_grad, hessian)`` of one argument ``x``, its terms bound."""
    if isinstance(terms, stage_objectives.RefineTerms):
        value_and_grad, hessian = stage_objectives.refine_value_and_grad, refine_hessian
    else:
        value_and_grad, hessian = stage_objectives.rebound_value_and_grad, rebound_hessian
    return (lambda x: value_and_grad(x, terms)), (lambda x: hessian(x, terms))


def stage_start(
    q: jax.Array,
    terms: stage_objectives.RefineTerms | stage_objectives.ReboundTerms,
    free: jax.Array,
    steps: int,
    solve: banded.Solve = banded.banded_solve,
) -> jax.Array:
    """:func:`newton_steps` on one stage's objective, the one ``terms`` is for (else as there)."""
    return newton_steps(q, *_stage_functions(terms), free, steps, solve)


def takes_steps(cfg: EgoConfig) -> bool:
    """Whether any round starts at a Newton point (``EgoConfig.*_newton_steps``)."""
    return cfg.solver.rebound_newton_steps > 0 or cfg.solver.refine_newton_steps > 0


def round_start(
    cfg: EgoConfig,
    n: jax.Array,
    q: jax.Array,
    dt: jax.Array,
    pairs: tuple,
    lambda_collision: jax.Array,
    ref: jax.Array,
    rebound: jax.Array,
) -> jax.Array:
    """Where a round's solver starts: its stage's Newton steps from ``q`` (N, 3).

    Args:
        cfg: Planner configuration (``rebound_newton_steps``, ``refine_newton_steps``,
            ``newton_solve``, the weights and limits).
        n: Number of valid control points.
        q: Control points (N, 3).
        dt: Knot interval.
        pairs: The round's {p, v} pairs (N, K, 3), (N, K, 3), (N, K).
        lambda_collision: The round's collision weight.
        ref: Refinement reference points (N - 2, 3).
        rebound: The round's stage: REBOUND (True) or REFINE.

    Returns:
        The start point, (N, 3).
    """
    weights, limits = (
        (cfg.parameters.lambda_smooth, cfg.parameters.lambda_feasibility),
        (cfg.parameters.max_vel, cfg.parameters.max_acc),
    )
    pairs_t = costs.pairs_axis_major(pairs)
    bounce = stage_objectives.ReboundTerms(
        n, dt, pairs_t, lambda_collision, weights, cfg.parameters.clearance, limits
    )
    fit = stage_objectives.RefineTerms(n, dt, ref.T, cfg.parameters.lambda_fitness, weights, limits)

    (vg_rebound, h_rebound), (vg_refine, h_refine) = _stage_functions(bounce), _stage_functions(fit)

    def value_and_grad(x: jax.Array) -> tuple[jax.Array, jax.Array]:
        return branches.cond(cfg.select_branches, rebound, vg_rebound, vg_refine, x)

    def hessian(x: jax.Array) -> jax.Array:
        return branches.cond(cfg.select_branches, rebound, h_rebound, h_refine, x)

    steps = jnp.where(rebound, cfg.solver.rebound_newton_steps, cfg.solver.refine_newton_steps)
    free = costs.free_mask(n, cfg.capacities.control_points)
    solve = banded.solve_for(cfg.solver.newton_solve)
    x = newton_steps(q.T, value_and_grad, hessian, free, steps, solve)
    return x.T
