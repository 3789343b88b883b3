"""Finding the colliding stretches of a control polygon (EGO's segment detection), vectorised.

A segment is a pair ``(in_id, out_id)`` of control-point indices bracketing a collision; the
points strictly between receive {p, v} pairs. Two detectors, as in ``bspline_optimizer.cpp``:

* :func:`polyline_segments` (``initControlPoints``): dense samples of the polygon over the checked
  span, with EGO's ``ENOUGH_INTERVAL`` debouncing (free gaps of at most ``enough + 1`` samples
  inside an obstacle merge; a segment counts once ``enough + 2`` free samples follow it).
* :func:`new_obstacle_segments` (``check_collision_and_rebound``): control points in the inflated
  map that no existing pair handles yet (all their pairs have ``d >= resolution``); the segment
  runs from the nearest free point before to the nearest free point after.

Fixed shapes: at most ``max_segments`` segments, in order along the curve, with a validity mask.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from jaxfly.planner import costs
from jaxfly.planner.bspline import ORDER
from jaxfly.planner.config import ENOUGH_INTERVAL, EgoConfig
from jaxfly.planner.numerics import masks
from jaxfly.planner.occupancy import OccupancyGrid, is_occupied_axis_major


def check_end(n: jax.Array, fraction: float) -> jax.Array:
    """Last control-point index of the checked span: EGO's ``i_end`` for ``fraction`` = 2/3."""
    free = jnp.asarray(n) - 2 * ORDER
    skipped = jnp.floor(free.astype(jnp.float32) * (1.0 - fraction) + 1e-4).astype(jnp.int32)
    return n - ORDER - skipped


def polyline_segments(
    cfg: EgoConfig, q: jax.Array, n: jax.Array, grid: OccupancyGrid
) -> tuple[jax.Array, jax.Array]:
    """``initControlPoints``' segmentation of the polygon ``q[:n]``.

    Returns:
        ``(segments, valid)``: (S, 2) int32 ``[in_id, out_id]`` and (S,) bool.
    """
    cap = q.shape[0]
    m = cfg.capacities.samples_per_interval
    a = 1.0 - jnp.arange(m, dtype=q.dtype) / m  # EGO walks a = 1 -> 0 (excluded)
    # Axis-major samples (3, intervals, m): each coordinate contiguous, so the lookups vectorise.
    qt = q.T
    pts = a[None, None, :] * qt[:, :-1, None] + (1.0 - a)[None, None, :] * qt[:, 1:, None]
    interval = jnp.arange(1, cap)  # block b holds interval i = b + 1: [Q_{i-1}, Q_i]
    i_end = check_end(n, cfg.parameters.check_fraction)
    in_range = jnp.repeat((interval >= ORDER) & (interval <= i_end), m)
    occ = is_occupied_axis_major(grid, pts).reshape(-1) & in_range
    length = occ.shape[0]
    idx = jnp.arange(length)
    gap = ENOUGH_INTERVAL + 1
    # A free sample is filled when the free run holding it is bounded by occupied samples on
    # both sides and at most `gap` long: occupied at i - u and i + v with u + v - 1 <= gap.
    filled = jnp.zeros_like(occ)
    for u in range(1, gap + 1):
        for v in range(1, gap + 2 - u):
            filled = filled | (masks.shift(occ, u, False) & masks.shift(occ, -v, False))
    run = occ | filled
    before = masks.shift(run, 1, False)
    starts = run & ~before
    ends = ~run & before & in_range
    # An end counts once enough + 2 free in-range samples follow it (or it lies in the last
    # checked interval, EGO's "i == cols - order" flush).
    range_stop = jnp.max(jnp.where(in_range, idx, -1)) + 1
    block = idx // m + 1
    free_ahead = jnp.ones_like(occ)  # occ[i .. i + gap] all free
    for k in range(gap + 1):
        free_ahead = free_ahead & ~masks.shift(occ, -k, False)
    long_gap = free_ahead & (idx + gap < range_stop)
    closed = ends & (long_gap | (block == n - ORDER))
    s_pos, s_ok = masks.first_true(starts, cfg.capacities.max_segments)
    e_pos, e_ok = masks.first_true(ends, cfg.capacities.max_segments)
    seg_in = s_pos // m  # interval i = s // m + 1, in_id = i - 1
    seg_out = e_pos // m + 1
    # Drop everything after the first unclosed segment (EGO stops recording there).
    valid = masks.all_so_far(s_ok & e_ok & closed[e_pos])
    return jnp.stack([seg_in, seg_out], axis=1).astype(jnp.int32), valid


def _new_obstacles(
    cfg: EgoConfig,
    x: jax.Array,
    n: jax.Array,
    grid: OccupancyGrid,
    pairs: tuple[jax.Array, jax.Array, jax.Array],
) -> tuple[jax.Array, jax.Array]:
    """(occupied, new) of axis-major points (3, N) and pairs (3, K, N), (3, K, N), (K, N).

    Control points in the map, and those no pair handles (all their pairs have ``d >=
    resolution``) within the checked span. Axis-major, the optimiser's layout: with the points
    as the minor dimension the lookups and pair distances vectorise, where rows of three do not.
    """
    pair_p, pair_v, pair_valid = pairs
    idx = jnp.arange(x.shape[1])
    occ = is_occupied_axis_major(grid, x) & (idx < n)
    d = sum((x[k][None, :] - pair_p[k]) * pair_v[k] for k in range(3))  # (K, N)
    handled = jnp.any(pair_valid & (d < grid.resolution), axis=0)
    in_range = (idx >= ORDER - 1) & (idx <= check_end(n, cfg.parameters.check_fraction))
    return occ, occ & ~handled & in_range


def has_new_obstacle(
    cfg: EgoConfig,
    x: jax.Array,
    n: jax.Array,
    grid: OccupancyGrid,
    pairs: tuple[jax.Array, jax.Array, jax.Array],
) -> jax.Array:
    """Whether a control point entered an obstacle no pair handles (the rebound trigger).

    Axis-major points (3, N) and pairs (see :func:`jaxfly.planner.costs.axis_major`): the
    optimiser's stop test runs this at every evaluation on its own variables.
    """
    return jnp.any(_new_obstacles(cfg, x, n, grid, pairs)[1])


def new_obstacle_segments(
    cfg: EgoConfig,
    q: jax.Array,
    n: jax.Array,
    grid: OccupancyGrid,
    pairs: tuple[jax.Array, jax.Array, jax.Array],
) -> tuple[jax.Array, jax.Array, jax.Array, jax.Array]:
    """``check_collision_and_rebound``'s detection of obstacles no pair handles yet.

    EGO's loop: from the first new point, the segment runs from the nearest free control point
    before it to the nearest free one after it, and the scan resumes two points after that one
    (the C++ sets ``i = j + 1`` and then increments). Here that is ``max_segments`` sequential
    steps; later segments are left for the next rebound.

    Returns:
        ``(segments, valid, found, terminal)``: segments (S, 2) and validity as in
        :func:`polyline_segments`; ``found`` is True if any new obstacle exists; ``terminal`` is
        True if a detected new obstacle has no free control point after it (EGO's "terminal
        point in obstacle", which ends the plan).
    """
    cap = q.shape[0]
    idx = jnp.arange(cap)
    occ, new = _new_obstacles(cfg, q.T, n, grid, costs.pairs_axis_major(pairs))
    free = (idx < n) & ~occ
    prev_free = masks.nearest_before(free)  # strictly before
    next_free = masks.nearest_after(free)  # strictly after
    rows, valid, terminal = [], [], jnp.asarray(False)
    resume = jnp.asarray(0)
    for _ in range(cfg.capacities.max_segments):
        first = jnp.min(jnp.where(new & (idx >= resume), idx, cap))
        found = first < cap
        i = jnp.minimum(first, cap - 1)
        seg_out = next_free[i]
        rows.append(jnp.stack([jnp.maximum(prev_free[i], 0), jnp.minimum(seg_out, n - 1)]))
        valid.append(found & (seg_out < n))  # EGO: no free point before -> in_id = 0
        terminal = terminal | (found & (seg_out >= n))
        resume = seg_out + 2
    segments = jnp.stack(rows).astype(jnp.int32)
    return segments, jnp.stack(valid) & ~terminal, jnp.any(new), terminal


def separate(segments: jax.Array, valid: jax.Array) -> jax.Array:
    """EGO's "avoid overlap": consecutive segments sharing points meet in the middle."""
    seg = segments
    for k in range(1, seg.shape[0]):
        prev_out, cur_in = seg[k - 1, 1], seg[k, 0]
        clash = valid[k - 1] & valid[k] & (prev_out >= cur_in)
        middle = 0.5 * (prev_out + cur_in).astype(jnp.float32)
        new_prev = jnp.floor(middle - 0.1).astype(jnp.int32)
        new_cur = jnp.floor(middle + 1.1).astype(jnp.int32)
        seg = seg.at[k - 1, 1].set(jnp.where(clash, new_prev, prev_out))
        seg = seg.at[k, 0].set(jnp.where(clash, new_cur, cur_in))
    return seg
