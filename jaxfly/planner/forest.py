"""Planning problems through the seeded random forests of :mod:`jaxfly.world.forest`.

Used by the planner tests, ``jaxfly bench plan`` and the forest demo: a problem is a forest, a
start and a goal, a pure function of its key (jit and vmap).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from jaxfly.planner.occupancy import MapConfig, OccupancyGrid, grid_from_scene
from jaxfly.world.forest import ForestSpec, random_forest
from jaxfly.world.scene import Scene

# The map of a forest problem: x in [-1.5, 8.5], y in [-4, 4], z in [0, 3] at 0.1 m, obstacles
# inflated by 0.2 m (the vehicle's clearance radius), EGO's virtual ceiling at 2.5 m.
FOREST_MAP = MapConfig(
    resolution=0.1, shape=(100, 80, 30), inflation=0.2, ground_height=0.0, ceiling_height=2.5
)
FOREST_ORIGIN = (-1.5, -4.0, 0.0)


class ForestProblem(NamedTuple):
    """One planning problem: fly from ``start`` to ``goal`` (at rest) through ``scene``."""

    scene: Scene
    start: jax.Array
    goal: jax.Array


def forest_problem(
    key: jax.Array,
    spec: ForestSpec,
    distance: float = 7.0,
    y_spread: float = 1.0,
    altitude: float = 1.0,
) -> ForestProblem:
    """A start at x = 0 and a goal ``distance`` ahead (random y in +-y_spread) through a forest."""
    k_start, k_goal, k_forest = jax.random.split(key, 3)
    y0 = jax.random.uniform(k_start, (), minval=-y_spread, maxval=y_spread)
    y1 = jax.random.uniform(k_goal, (), minval=-y_spread, maxval=y_spread)
    start = jnp.stack([jnp.zeros(()), y0, jnp.full((), altitude)])
    goal = jnp.stack([jnp.full((), distance), y1, jnp.full((), altitude)])
    scene = random_forest(k_forest, spec, jnp.stack([start, goal]))
    return ForestProblem(scene=scene, start=start, goal=goal)


def forest_grid(
    scene: Scene, cfg: MapConfig = FOREST_MAP, origin: tuple[float, float, float] = FOREST_ORIGIN
) -> OccupancyGrid:
    """The inflated occupancy grid of a forest (vmap over scenes for a batch)."""
    return grid_from_scene(cfg, scene, jnp.asarray(origin, jnp.result_type(float)))


def forest_problems(key: jax.Array, spec: ForestSpec, count: int, **kwargs: float) -> ForestProblem:
    """``count`` independent problems, batched on a leading axis (a fixed, seeded set)."""
    keys = jax.random.split(key, count)
    return jax.vmap(lambda k: forest_problem(k, spec, **kwargs))(keys)
