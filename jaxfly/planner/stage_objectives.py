"""Each stage's objective on its own, for the Newton starts (:mod:`jaxfly.planner.newton`).

The optimiser evaluates a stage through :func:`jaxfly.planner.costs.combined_value_and_grad`
(one compiled solver for both stages). A Newton start needs one stage's objective with its
inputs held in a small tuple, and the forms its Hessian is built from (:func:`fitness_metrics`);
the sums are the ones the combined objective makes, in the same order, so both agree bit for bit.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from jaxfly.planner import costs


class ReboundTerms(NamedTuple):
    """What fixes the rebound objective ``ls Js + lc Jc + ld Jd`` besides the points.

    Attributes:
        n: Number of valid control points.
        dt: Knot interval.
        pairs: {p, v} pairs axis-major (:func:`jaxfly.planner.costs.pairs_axis_major`):
            (3, K, N), (3, K, N), (K, N).
        lambda_collision: Collision weight.
        weights: ``(lambda_smooth, lambda_feasibility)``.
        clearance: EGO's ``dist0``.
        limits: ``(max_vel, max_acc)``.
    """

    n: jax.Array
    dt: jax.Array
    pairs: tuple
    lambda_collision: jax.Array | float
    weights: tuple[float, float]
    clearance: float
    limits: tuple[float, float]


def rebound_value_and_grad(q: jax.Array, terms: ReboundTerms) -> tuple[jax.Array, jax.Array]:
    """The rebound objective ``combineCostRebound`` and its gradient, axis-major.

    The same numbers as :func:`jaxfly.planner.costs.combined_value_and_grad` with ``rebound``
    True: ``q`` (3, N); returns ``(cost, gradient (3, N))``.
    """
    n, dt, pairs, lambda_collision, weights, clearance, limits = terms
    smooth, feasible, _, g_smooth, g_feasible = costs.smooth_feasible_vg(q, n, dt, weights, limits)
    shared = (smooth, feasible, g_smooth, g_feasible)
    return costs.rebound_sum(shared, *costs.collision_vg(q, n, pairs, clearance), lambda_collision)


class RefineTerms(NamedTuple):
    """What fixes the refinement objective ``ls Js + ld Jd + lf Jf`` besides the points.

    Attributes:
        n: Number of valid control points.
        dt: Knot interval.
        ref: Reference points, axis-major (3, N - 2).
        lambda_fitness: Fitness weight.
        weights: ``(lambda_smooth, lambda_feasibility)``.
        limits: ``(max_vel, max_acc)``.
    """

    n: jax.Array
    dt: jax.Array
    ref: jax.Array
    lambda_fitness: jax.Array | float
    weights: tuple[float, float]
    limits: tuple[float, float]


def refine_value_and_grad(q: jax.Array, terms: RefineTerms) -> tuple[jax.Array, jax.Array]:
    """The refinement objective ``combineCostRefine`` and its gradient, axis-major.

    The same numbers as :func:`jaxfly.planner.costs.combined_value_and_grad` with ``rebound``
    False (without its pairs): ``q`` (3, N); returns ``(cost, gradient (3, N))``.
    """
    n, dt, ref, lambda_fitness, weights, limits = terms
    smooth, feasible, _, g_smooth, g_feasible = costs.smooth_feasible_vg(q, n, dt, weights, limits)
    shared = (smooth, feasible, g_smooth, g_feasible)
    return costs.refine_sum(shared, *costs.fitness_vg(q, n, ref), lambda_fitness)


def fitness_metrics(ref: jax.Array) -> jax.Array:
    """The 3 x 3 form ``M`` of each knot ``i = 2 .. N - 2`` with ``Jf = sum x^T M x``.

    ``ref`` is axis-major, (3, N - 2); returns (N - 3, 3, 3).

    ``(x.t)^2 / a^2 + |x cross t|^2 = x^T (|t|^2 I + (1 / a^2 - 1) t t^T) x``, ``t`` the
    tangent of :func:`costs.fitness_vg` (unit, or as is where the reference does not move).
    """
    t = costs.fitness_tangents(ref).T  # (N - 3, 3)
    sq = jnp.sum(t * t, axis=-1)[:, None, None]
    return sq * jnp.eye(3, dtype=ref.dtype) + (1.0 / 25.0 - 1.0) * t[:, :, None] * t[:, None, :]
