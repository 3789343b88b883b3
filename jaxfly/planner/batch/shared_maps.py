"""Maps that many problems of a batch share: one stack that lanes read by layer.

A problem's maps (its inflated grid and the guide search's cells, ~0.3 MB at the default size)
are most of its bytes. :func:`jaxfly.planner.batch.plan_batch` keeps them out of its lanes: each
lane holds the few dozen numbers of the rest of its problem and a layer index, and reads the
maps from one stack, so refilling a lane or gathering the lanes of a round change copies no map.
The stack holds one map per *grid*, not per problem: a sweep of many start/goal pairs through
a few forests builds, stores and reads each forest once (``grid_index``).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from jaxfly.planner import ego, rounds, wavefront
from jaxfly.planner.config import EgoConfig, Status
from jaxfly.planner.occupancy import OccupancyGrid


def checked_index(grids: OccupancyGrid, total: int, grid_index: jax.Array | None) -> jax.Array:
    """Which grid each of ``total`` problems plans on (default: grid ``p`` for problem ``p``).

    Raises:
        ValueError: For an index of the wrong shape or type, or (when it is concrete) one
            naming a grid that does not exist. A traced index is checked when the problems
            are prepared: a problem naming no grid ends ``INFEASIBLE`` (:func:`prepare`).
    """
    count = int(grids.occupied.shape[0])
    if grid_index is None:
        if count != total:
            raise ValueError(
                f"got {count} grids for {total} requests: give one grid per request, or"
                " grid_index (one entry per request) to plan many requests on fewer grids"
            )
        return jnp.arange(total, dtype=jnp.int32)
    if tuple(grid_index.shape) != (total,) or not jnp.issubdtype(grid_index.dtype, jnp.integer):
        raise ValueError(
            f"grid_index must be an integer array of shape ({total},), one grid per request;"
            f" got {grid_index.dtype} {tuple(grid_index.shape)}"
        )
    if not isinstance(grid_index, jax.core.Tracer):
        values = np.asarray(grid_index)
        bad = np.flatnonzero((values < 0) | (values >= count))
        if bad.size:
            raise ValueError(
                f"grid_index names grids outside [0, {count}): request {int(bad[0])} asks for"
                f" grid {int(values[bad[0]])} ({bad.size} such requests)"
            )
    return jnp.asarray(grid_index, jnp.int32)


def prepare(
    cfg: EgoConfig, grids: OccupancyGrid, requests: ego.PlanRequest, grid_index: jax.Array
) -> tuple[ego.Prepared, tuple]:
    """``ego.prepare`` of every request on its grid, and the maps as stacks of one per grid.

    The returned problems hold no maps (their ``layer`` says which of the stacks' maps is
    theirs; :func:`with_maps` puts them back), so nothing here grows with the requests but
    their small fields. A request whose index names no grid is ``INFEASIBLE``.
    """
    count = grids.occupied.shape[0]
    coarse = jax.vmap(lambda g: wavefront.coarse_map(cfg, g))(grids)
    per_grid = grids.replace(occupied=None)
    per_coarse = coarse.replace(free=None)

    def one(index: jax.Array, req: ego.PlanRequest) -> ego.Prepared:
        named = (index >= 0) & (index < count)
        layer = jnp.clip(index, 0, count - 1)
        grid = take(per_grid, layer).replace(occupied=grids.occupied, layer=layer)
        cells = take(per_coarse, layer).replace(free=coarse.free, layer=layer)
        prep = ego.prepare(cfg, grid, req, cells)
        pre = jnp.where(named, prep.pre, Status.INFEASIBLE).astype(prep.pre.dtype)
        return prep._replace(pre=pre, problem=without_maps(prep.problem))

    return jax.vmap(one)(grid_index, requests), (grids.occupied, coarse.free)


def take(tree, idx: jax.Array):  # noqa: ANN001, ANN201 - any pytree of batched arrays
    """Rows ``idx`` of every leaf (one problem, or a chunk of problems, of a batch)."""
    return jax.tree_util.tree_map(lambda x: x[idx], tree)


def without_maps(problem: rounds.Problem) -> rounds.Problem:
    """A problem with its maps dropped (its layers stay)."""
    return problem._replace(
        grid=problem.grid.replace(occupied=None), coarse=problem.coarse.replace(free=None)
    )


def with_maps(small: rounds.Problem, maps: tuple) -> rounds.Problem:
    """A lane's problem: its own fields and its layer of the shared maps."""
    occupied, free = maps
    return small._replace(
        grid=small.grid.replace(occupied=occupied), coarse=small.coarse.replace(free=free)
    )
