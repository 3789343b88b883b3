"""Guide-path search: a bit-packed grid wavefront (breadth-first search) in a fixed window.

EGO-Planner runs A* (0.1 m steps, a 100^3-node pool centred on the segment, 26-connected, 0.2 s
limit) between the free ends of a colliding segment. A* needs a priority queue and a
data-dependent number of sequential expansions, which vmap turns into the batch's worst case. A
wavefront instead grows the set of cells reachable in k steps by one 26-neighbour dilation per
step: a fixed amount of dense work, the same for every problem, and as many steps as the path has
cells. The window (default 32 x 32 x 16 cells of 2 map voxels: 6.4 x 6.4 x 3.2 m, centred on the
segment like EGO's pool) is stored as one bit word per (x, y) column, so a step is ~10 integer
operations on 1024 words. To read the path back only the wavefront distance **modulo 3** is kept
(three bit planes): neighbouring reachable cells differ by at most one step, so the neighbours of
a cell at distance d that lie on plane (d - 1) mod 3 are exactly those at distance d - 1. From the
start the path steps to such a neighbour, preferring the one nearest the goal (the A* heuristic's
tie-break role); paths are shortest in 26-connected steps. The loop state stays a few KB, which
matters under ``vmap``, where a batched ``while_loop`` selects its whole state every step.

Cells are occupied if any of their voxels is (conservative); the two end cells are forced free
(EGO pushes end points out of obstacles). The search fails if an end lies outside the window
(EGO's "ran out of pool") or the wavefront does not reach the start within ``search_steps``.
"""

from __future__ import annotations

from collections.abc import Callable

import jax
import jax.numpy as jnp
from flax import struct
from jax import lax

from jaxfly.planner.config import EgoConfig
from jaxfly.planner.numerics import masks
from jaxfly.planner.occupancy import OccupancyGrid


@struct.dataclass
class CoarseMap:
    """The map in search cells of ``search_stride`` voxels (aligned to the map origin).

    Built once per planning problem (:func:`coarse_map`); every guide-path search slices its
    window from it, where building each window from the voxels cost ~0.1 ms per search on the
    CPU, several times per plan.
    """

    free: jax.Array  # (X // s, Y // s, Z // s) bool: no occupied voxel, inside ground/ceiling
    origin: jax.Array  # world position of cell (0, 0, 0)'s min corner
    cell: float = struct.field(pytree_node=False, default=0.2)  # cell size [m] (static)
    layer: jax.Array | None = None  # as OccupancyGrid.layer: ``free`` is a shared stack (P, ...)


_WORDS = {2: jnp.uint16, 4: jnp.uint32}  # search strides whose z-run of voxels is one word


def _occupied_cells(fine: jax.Array, st: int) -> jax.Array:
    """Cells of ``st``^3 voxels holding any occupied voxel (``fine``'s shape divides by ``st``).

    The ``st`` voxels of a cell's z-run are adjacent bytes, so for strides 2 and 4 they are
    read as one integer word (a bitcast, no work), and the words of a cell's x and y runs are
    reduced with ``max`` over a reshape (non-zero iff any voxel is): one plan's 240k-voxel map
    in ~65 % of the time of ORing ``st``^2 strided slices on the CPU, where XLA's bool
    reductions (``any``) over the same reshape are slower still.
    """
    x, y, z = fine.shape
    if st in _WORDS:
        runs = fine.astype(jnp.uint8).reshape(x, y, z // st, st)
        words = lax.bitcast_convert_type(runs, _WORDS[st])
        return jnp.max(words.reshape(x // st, st, y // st, st, z // st), axis=(1, 3)) != 0
    return jnp.any(fine.reshape(x // st, st, y // st, st, z // st, st), axis=(1, 3, 5))


def coarse_map(cfg: EgoConfig, grid: OccupancyGrid) -> CoarseMap:
    """Free search cells: a cell is occupied if any of its voxels is (conservative)."""
    st = cfg.solver.search_stride
    cells = tuple(s // st for s in grid.shape)
    fine = grid.occupied[: cells[0] * st, : cells[1] * st, : cells[2] * st]
    occupied = _occupied_cells(fine, st)
    # Virtual ground/ceiling: a cell is out if any of its voxel centres is.
    res = grid.resolution
    z_lo = grid.origin[2] + (jnp.arange(cells[2]) * st + 0.5) * res
    z_hi = z_lo + (st - 1) * res
    outside_z = (z_lo < grid.ground) | (z_hi >= grid.ceiling)
    return CoarseMap(free=~(occupied | outside_z[None, None, :]), origin=grid.origin, cell=st * res)


def free_window(
    cfg: EgoConfig, coarse: CoarseMap, center: jax.Array
) -> tuple[jax.Array, jax.Array, float]:
    """Free cells of the search window centred on ``center``: (cells, world min corner, size)."""
    shape = coarse.free.shape[-3:]
    dims = tuple(min(w, s) for w, s in zip(cfg.capacities.search_window, shape, strict=True))
    start = jnp.floor((center - coarse.origin) / coarse.cell).astype(jnp.int32)
    start = start - jnp.asarray(dims) // 2
    start = jnp.clip(start, 0, jnp.asarray(shape) - jnp.asarray(dims))
    if coarse.layer is None:
        free = lax.dynamic_slice(coarse.free, tuple(start), dims)
    else:
        if coarse.free.ndim != 4:
            raise ValueError(
                "search cells with a layer read a stack: free must be (P, X, Y, Z),"
                f" got shape {coarse.free.shape}"
            )
        free = lax.dynamic_slice(coarse.free, (coarse.layer, *start), (1, *dims))[0]
    return free, coarse.origin + start.astype(center.dtype) * coarse.cell, coarse.cell


def _word_dtype(depth: int) -> jnp.dtype:
    if depth > 32:
        raise ValueError(
            f"search_window z must be <= 32 cells (one bit word per column), got {depth}"
        )
    return jnp.uint16 if depth <= 16 else jnp.uint32


def pack(free: jax.Array) -> jax.Array:
    """Bool (X, Y, Z) -> one word per column, bit z set where free."""
    dtype = _word_dtype(free.shape[2])
    bits = jnp.left_shift(jnp.ones((), dtype), jnp.arange(free.shape[2], dtype=dtype))
    return jnp.sum(jnp.where(free, bits, jnp.zeros((), dtype)), axis=2, dtype=dtype)


def _shift(w: jax.Array, axis: int, up: bool) -> jax.Array:
    """``out[i] = w[i - 1]`` (up) or ``w[i + 1]`` along axis, zero filled."""
    size = w.shape[axis]
    pad = [(0, 0)] * w.ndim
    pad[axis] = (1, 0) if up else (0, 1)
    p = jnp.pad(w, pad)
    start = 0 if up else 1
    return lax.slice_in_dim(p, start, start + size, axis=axis)


def _dilate(w: jax.Array, mask: jax.Array) -> jax.Array:
    """26-neighbour dilation of packed columns (separable: z bits, then y, then x)."""
    w = (w | (w << 1) | (w >> 1)) & mask
    w = w | _shift(w, 1, True) | _shift(w, 1, False)
    return w | _shift(w, 0, True) | _shift(w, 0, False)


def _bit(words: jax.Array, cell: jax.Array) -> jax.Array:
    one = jnp.ones((), words.dtype)
    return ((words[cell[0], cell[1]] >> cell[2].astype(words.dtype)) & one) == one


def _unrolled_while(cond: Callable, body: Callable, init: tuple, unroll: int) -> tuple:
    """``lax.while_loop(cond, body, init)`` with ``unroll`` guarded steps per loop iteration.

    Each step runs only while ``cond`` holds (a select otherwise), so the result is the loop's
    exactly. Under ``vmap`` on a GPU every iteration of a batched loop copies its predicate to
    the host and waits for it; ``unroll`` steps per iteration pay that once per ``unroll``.
    """
    if unroll <= 1:
        return lax.while_loop(cond, body, init)

    def steps(c: tuple) -> tuple:
        c = body(c)  # the loop's own test holds here
        for _ in range(unroll - 1):
            go = cond(c)
            c = jax.tree_util.tree_map(lambda a, b, go=go: jnp.where(go, a, b), body(c), c)
        return c

    return lax.while_loop(cond, steps, init)


def search(
    cfg: EgoConfig,
    grid: OccupancyGrid,
    start: jax.Array,
    goal: jax.Array,
    coarse: CoarseMap | None = None,
) -> tuple[jax.Array, jax.Array, jax.Array]:
    """Guide path from ``start`` to ``goal`` (world points).

    ``coarse`` is :func:`coarse_map` of ``grid``, built here when not given (a planner builds it
    once per problem).

    Returns:
        ``(nodes, count, ok)``: nodes (search_steps + 1, 3) from start to goal (the first ``count``
        valid, the rest repeat the goal); ok is False when an end lies outside the window or the
        wavefront does not reach the start within ``search_steps`` steps.
    """
    coarse = coarse_map(cfg, grid) if coarse is None else coarse
    free, corner, cell = free_window(cfg, coarse, 0.5 * (start + goal))
    dims = jnp.asarray(free.shape)
    s_cell = jnp.floor((start - corner) / cell).astype(jnp.int32)
    g_cell = jnp.floor((goal - corner) / cell).astype(jnp.int32)
    inside = jnp.all((s_cell >= 0) & (s_cell < dims)) & jnp.all((g_cell >= 0) & (g_cell < dims))
    s_cell = jnp.clip(s_cell, 0, dims - 1)
    g_cell = jnp.clip(g_cell, 0, dims - 1)
    free = free.at[tuple(s_cell)].set(True).at[tuple(g_cell)].set(True)
    words = pack(free)
    dtype = words.dtype
    mask = jnp.asarray((1 << free.shape[2]) - 1, dtype)
    steps = cfg.capacities.search_steps
    seed = (
        jnp.zeros_like(words)
        .at[g_cell[0], g_cell[1]]
        .set(jnp.left_shift(jnp.ones((), dtype), g_cell[2].astype(dtype)))
    )
    seed = jnp.where(inside, seed, jnp.zeros_like(seed))
    planes = jnp.zeros((3,) + words.shape, dtype).at[0].set(seed)  # distance mod 3

    def growing(c: tuple) -> jax.Array:
        k, visited, front, _ = c
        return (k < steps) & ~_bit(visited, s_cell) & jnp.any(front != 0)

    def grow(c: tuple) -> tuple:
        k, visited, front, planes = c
        new = _dilate(front, mask) & words & ~visited
        # A select over the three planes, not ``planes.at[r].set``: XLA:CPU copies the planes
        # for the dynamic update (one plan: ~1 of ~3 us per step).
        on_plane = (jnp.arange(3) == (k + 1) % 3)[:, None, None]
        return k + 1, visited | new, new, jnp.where(on_plane, planes | new[None], planes)

    k_end, visited, _, planes = _unrolled_while(
        growing, grow, (jnp.asarray(0), seed, seed, planes), cfg.solver.search_unroll
    )
    reached = inside & _bit(visited, s_cell)
    depth = jnp.where(reached, k_end, 0)  # the start lies k_end steps from the goal
    nodes = _descend(
        planes, s_cell, g_cell, depth, free.shape[2], steps + 1, cfg.solver.search_unroll
    )
    world = corner + (nodes.astype(start.dtype) + 0.5) * cell
    count = depth + 1
    k = jnp.arange(steps + 1)
    world = jnp.where((k == 0)[:, None], start, world)
    world = jnp.where((k >= count - 1)[:, None], goal, world)
    return world, count, reached


def _descend(
    planes: jax.Array,
    s_cell: jax.Array,
    g_cell: jax.Array,
    depth: jax.Array,
    z_cells: int,
    length: int,
    unroll: int = 1,
) -> jax.Array:
    """Cells of the path: from the start (distance ``depth``) one step closer at a time."""
    dims = jnp.asarray(planes.shape[1:] + (z_cells,))
    offs = jnp.stack(
        jnp.meshgrid(jnp.arange(-1, 2), jnp.arange(-1, 2), jnp.arange(-1, 2), indexing="ij"), -1
    ).reshape(27, 3)
    goal_f = g_cell.astype(jnp.float32)
    one = jnp.ones((), planes.dtype)

    def step(c: tuple) -> tuple:
        k, cur, nodes = c
        plane = planes[(depth - k - 1) % 3]
        nb = cur[None, :] + offs
        inb = jnp.all((nb >= 0) & (nb < dims), axis=1)
        nb_c = jnp.clip(nb, 0, dims - 1)
        words = plane[nb_c[:, 0], nb_c[:, 1]]
        on = inb & (((words >> nb_c[:, 2].astype(planes.dtype)) & one) == one)
        score = jnp.sum((nb_c.astype(jnp.float32) - goal_f) ** 2, axis=1)
        best = masks.argmin(jnp.where(on, score, jnp.inf))
        nxt = jnp.where(jnp.any(on), nb_c[best], cur)
        return k + 1, nxt, nodes.at[k + 1].set(nxt)

    nodes = jnp.broadcast_to(s_cell, (length, 3))
    _, last, nodes = _unrolled_while(
        lambda c: c[0] < depth, step, (jnp.asarray(0), s_cell, nodes), unroll
    )
    k = jnp.arange(length)
    return jnp.where((k > depth)[:, None], last, nodes)
