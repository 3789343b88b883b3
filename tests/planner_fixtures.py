"""Shared, cached planner objects for the planner tests (one compilation per function)."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp

from jaxfly.planner import batch, bspline, ego, forest
from jaxfly.planner.config import EgoConfig, EgoParameters
from jaxfly.world import geometry, scene
from jaxfly.world.forest import DENSITIES

# Single-shot problems have no later replan, so check the whole trajectory (EGO checks 2/3).
EGO = EgoConfig(parameters=EgoParameters(check_fraction=1.0))
MAP = forest.FOREST_MAP


@functools.cache
def plan_one():  # noqa: ANN201 - a jitted callable
    """``plan`` jitted for one problem."""
    return jax.jit(ego.plan, static_argnums=0)


@functools.cache
def plan_many():  # noqa: ANN201
    """``plan`` vmapped over grids and requests, jitted."""
    return jax.jit(jax.vmap(ego.plan, in_axes=(None, 0, 0)), static_argnums=0)


@functools.cache
def plan_flat():  # noqa: ANN201
    """``batch.plan_batch_with_steps`` jitted, config and lanes static.

    One jitted function for every flat-batch test, so tests that plan the same shapes with the
    same settings share one compilation (a flat batch takes ~40 s to compile on a CPU).
    """
    return jax.jit(batch.plan_batch_with_steps, static_argnums=(0, 3, 4))


@functools.cache
def _grids():  # noqa: ANN201
    return jax.jit(jax.vmap(forest.forest_grid))


@functools.cache
def _requests():  # noqa: ANN201
    return jax.jit(jax.vmap(lambda s, g: ego.make_request(EGO, s, g)))


@functools.cache
def forest_set(density: str, count: int, seed: int, x64: bool = False) -> tuple:
    """(problems, grids, requests) of ``count`` seeded forest problems, batched.

    ``x64`` is only a cache key: call it inside ``jax.enable_x64(True)`` for float64 inputs.
    """
    problems = forest.forest_problems(jax.random.PRNGKey(seed), DENSITIES[density], count)
    return problems, _grids()(problems.scene), _requests()(problems.start, problems.goal)


# Scenes with one unambiguous route each (no near-symmetric choice of side), from x = 0 to 6.5.
SIMPLE = [
    [],  # empty
    [[3.0, 0.0, 0.5, 0.0, 3.0]],  # one pillar
    [[2.6, 0.6, 0.4, 0.0, 3.0], [4.4, -0.5, 0.35, 0.0, 3.0]],  # two pillars
]


@functools.cache
def simple_set() -> tuple:
    """(problems, grids, requests) of the SIMPLE scenes, batched (mid forests' capacities)."""
    cap = DENSITIES["mid"]
    scenes = [scene.make_scene(c, capacity=(cap.n_cylinders, max(cap.n_walls, 1))) for c in SIMPLE]
    stacked = jax.tree_util.tree_map(lambda *x: jnp.stack(x), *scenes)
    starts = jnp.array([[0.0, 0.0, 1.0], [0.0, 0.4, 1.0], [0.0, 0.0, 1.0]])
    goals = jnp.array([[6.5, 0.3, 1.0], [6.5, 0.0, 1.0], [6.5, -0.2, 1.1]])
    problems = forest.ForestProblem(stacked, starts, goals)
    return problems, _grids()(stacked), _requests()(starts, goals)


def index(tree, i: int):  # noqa: ANN001, ANN201
    """Element i of a batched pytree."""
    return jax.tree_util.tree_map(lambda x: x[i], tree)


def dense_samples(spline: bspline.Spline, count: int = 600) -> jnp.ndarray:
    """Positions along the whole span."""
    times = jnp.linspace(0.0, 1.0, count) * spline.duration
    return bspline.sample(spline, times)


def min_clearance(problem_scene: scene.Scene, spline: bspline.Spline) -> float:
    """Exact minimum distance from the sampled trajectory to the scene's primitives."""
    return float(jnp.min(geometry.distances(problem_scene, dense_samples(spline))))
