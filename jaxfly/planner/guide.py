"""{p, v} pairs from the guide path around each colliding segment (EGO's ``initControlPoints``).

For each control point inside a segment, the plane through it normal to ``Q_{j+1} - Q_{j-1}`` cuts
the guide path (:mod:`jaxfly.planner.wavefront`); ``v`` points from the control point to the cut,
and ``p`` is the obstacle surface found by marching from the cut back toward the control point,
one voxel at a time, to the first occupied spot and one voxel back. Points of the segment without a
cut copy their neighbour's pair, as the C++ does.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax import lax

from jaxfly.planner import wavefront
from jaxfly.planner.config import EgoConfig
from jaxfly.planner.numerics import masks
from jaxfly.planner.occupancy import OccupancyGrid, is_occupied_axis_major


def _cut(
    nodes: jax.Array, count: jax.Array, point: jax.Array, normal: jax.Array
) -> tuple[jax.Array, jax.Array]:
    """Where the plane through ``point`` with ``normal`` cuts the path.

    Walks from the middle node the way EGO does; returns (intersection, found).
    """
    length = nodes.shape[0]
    val = (nodes - point) @ normal
    k = jnp.arange(1, length)
    valid = k < count
    # Neighbouring nodes as two static slices: indexed as val[k - 1] and val[k], XLA kept two
    # gathers and fused them into every consumer (CPU, 2048 problems on 512 lanes: two such
    # selects were 3.6 % of the batch's time).
    before, after = val[:-1], val[1:]
    cross = valid & (before * after <= 0.0) & ((before != 0.0) | (after != 0.0))
    mid = count // 2
    down = val[jnp.clip(mid, 0, length - 1)] >= 0.0
    # Walking down from mid meets crossings (k-1, k) with k <= mid first at the largest such k;
    # walking up meets those with k >= mid + 1 at the smallest.
    cand_down = jnp.where(cross & (k <= mid), k, -1)
    cand_up = jnp.where(cross & (k >= mid + 1), k, length)
    kd, ku = jnp.max(cand_down), jnp.min(cand_up)
    kk = jnp.where(down, kd, ku)
    found = jnp.where(down, kd >= 1, ku < length)
    kk = jnp.clip(kk, 1, length - 1)
    a, b = nodes[kk], nodes[kk - 1]
    denom = jnp.dot(normal, a - b)
    t = jnp.dot(normal, point - a) / jnp.where(jnp.abs(denom) > 1e-12, denom, 1e-12)
    return a + (a - b) * t, found


def _anchor(
    cfg: EgoConfig, grid: OccupancyGrid, cut: jax.Array, point: jax.Array
) -> tuple[jax.Array, jax.Array, jax.Array]:
    """EGO's base point p and direction v for one control point.

    Marches from the cut toward the control point in steps of one voxel to the first occupied
    spot, then steps back one voxel; returns (p, v, ok).
    """
    res = grid.resolution
    diff = cut - point
    length = jnp.linalg.norm(diff)
    a = length - jnp.arange(cfg.capacities.march_steps, dtype=point.dtype) * res
    frac = a / jnp.maximum(length, 1e-9)
    # Axis-major (3, steps): each coordinate a contiguous row, so the lookups vectorise.
    pts = frac[None, :] * cut[:, None] + (1.0 - frac)[None, :] * point[:, None]
    occ = is_occupied_axis_major(grid, pts)
    stop = (occ | (a < res)) & (a >= 0.0)
    first = masks.first_index(stop)
    a_stop = jnp.where(occ[first], a[first] + res, a[first])
    frac_stop = a_stop / jnp.maximum(length, 1e-9)
    p = frac_stop * cut + (1.0 - frac_stop) * point
    v = diff / jnp.maximum(length, 1e-9)
    return p, v, (length > 1e-5) & jnp.any(stop)


CHUNK = 8  # interior points per pass of _interior_pairs (most segments have fewer)


def _interior_pairs(
    cfg: EgoConfig,
    grid: OccupancyGrid,
    q: jax.Array,
    nodes: jax.Array,
    count: jax.Array,
    seg_in: jax.Array,
    seg_out: jax.Array,
) -> tuple[jax.Array, jax.Array, jax.Array]:
    """Cut and anchor of each interior point ``seg_in < j < seg_out``: (p, v, own) per point.

    Computed ``CHUNK`` points at a time in a ``while_loop`` over the interior, not for all N
    points: a plan's segments are a few points long, and each point's march is 80 map lookups
    (one problem: ~50 of ~100 us per segment saved; under ``vmap`` the loop runs the batch's
    longest interior, at most N / CHUNK passes).
    """
    cap = q.shape[0]
    j = jnp.arange(cap)
    first = seg_in + 1
    passes = (jnp.maximum(seg_out - first, 0) + CHUNK - 1) // CHUNK

    def one_pass(c: tuple) -> tuple:
        k, p, v, own = c
        idx = jnp.clip(first + k * CHUNK + jnp.arange(CHUNK), 0, cap - 1)
        normals = q[jnp.minimum(idx + 1, cap - 1)] - q[jnp.maximum(idx - 1, 0)]
        cuts, found = jax.vmap(lambda pt, nm: _cut(nodes, count, pt, nm))(q[idx], normals)
        p_c, v_c, anchored = jax.vmap(lambda c_, pt: _anchor(cfg, grid, c_, pt))(cuts, q[idx])
        # Scatter by gather: point j takes chunk entry j - first - k CHUNK when in this pass.
        w = j - first - k * CHUNK
        here = (w >= 0) & (w < CHUNK) & (j < seg_out)
        w = jnp.clip(w, 0, CHUNK - 1)
        p = jnp.where(here[:, None], p_c[w], p)
        v = jnp.where(here[:, None], v_c[w], v)
        own = jnp.where(here, (found & anchored)[w], own)
        return k + 1, p, v, own

    zero = jnp.zeros_like(q)
    init = (jnp.asarray(0, passes.dtype), zero, zero, jnp.zeros((cap,), bool))
    _, p, v, own = lax.while_loop(lambda c: c[0] < passes, one_pass, init)
    return p, v, own


def segment_pairs(
    cfg: EgoConfig,
    grid: OccupancyGrid,
    q: jax.Array,
    segment: jax.Array,
    span: jax.Array,
    active: jax.Array,
    short_case: jax.Array,
    coarse: wavefront.CoarseMap | None = None,
) -> tuple[jax.Array, jax.Array, jax.Array]:
    """New {p, v} pairs for the control points of one segment ``[in_id, out_id]``.

    Args:
        cfg: Planner configuration.
        grid: Inflated occupancy.
        q: Control points (N, 3).
        segment: ``[in_id, out_id]`` as detected (the search ends and the interior points).
        span: The segment after :func:`jaxfly.planner.segments.separate` (the points that may
            receive copied pairs).
        active: Whether the segment is real.
        short_case: Apply EGO's corner case for segments one index long (initControlPoints
            only; a traced bool).
        coarse: The search cells of ``grid`` (:func:`jaxfly.planner.wavefront.coarse_map`;
            built here if not given).

    Returns:
        ``(p, v, has)``: per control point (N, 3), (N, 3), (N,) bool.
    """
    cap = q.shape[0]
    seg_in, seg_out = segment[0], segment[1]
    nodes, count, ok = wavefront.search(cfg, grid, q[seg_in], q[seg_out], coarse)
    j = jnp.arange(cap)
    p, v, own = _interior_pairs(cfg, grid, q, nodes, count, seg_in, seg_out)
    mid = 0.5 * (q[seg_in] + q[seg_out])
    cut_m, found_m = _cut(nodes, count, mid, q[seg_out] - q[seg_in])
    gap = jnp.linalg.norm(cut_m - mid)
    use = short_case & (seg_out - seg_in == 1) & found_m & (gap > 0.01)
    v_m = (cut_m - mid) / jnp.maximum(gap, 1e-9)
    at_in = use & (j == seg_in)
    p = jnp.where(at_in[:, None], q[seg_in], p)
    v = jnp.where(at_in[:, None], v_m, v)
    own = own | at_in
    # EGO step 3: points of [in_id, out_id] without their own pair copy the nearest one
    # (after the last intersected point: the last; before it: the next one to the right).
    in_span = (j >= span[0]) & (j <= span[1])
    own = own & in_span
    last = jnp.max(jnp.where(own, j, -1))
    right = masks.nearest_after(own, inclusive=True)
    source = jnp.where(j > last, last, right)
    has = in_span & (last >= 0) & ok & active
    source = jnp.clip(jnp.where(own, j, source), 0, cap - 1)
    return p[source], v[source], has


def append_pairs(
    pairs: tuple[jax.Array, jax.Array, jax.Array, jax.Array],
    p_new: jax.Array,
    v_new: jax.Array,
    has: jax.Array,
) -> tuple[jax.Array, jax.Array, jax.Array, jax.Array]:
    """Adds one pair per flagged control point into its next slot (overwriting the oldest)."""
    pair_p, pair_v, pair_valid, pair_count = pairs
    slots = pair_p.shape[1]
    slot = pair_count % slots
    write = has[:, None] & (jnp.arange(slots)[None, :] == slot[:, None])
    pair_p = jnp.where(write[..., None], p_new[:, None, :], pair_p)
    pair_v = jnp.where(write[..., None], v_new[:, None, :], pair_v)
    return pair_p, pair_v, pair_valid | write, pair_count + has.astype(pair_count.dtype)


def pairs_for_segments(
    cfg: EgoConfig,
    grid: OccupancyGrid,
    q: jax.Array,
    segments: jax.Array,
    spans: jax.Array,
    valid: jax.Array,
    short_case: jax.Array,
    coarse: wavefront.CoarseMap | None = None,
) -> tuple[jax.Array, jax.Array, jax.Array]:
    """All segments' new pairs merged per control point (spans do not overlap).

    One problem runs its segments one after another (``lax.map``), skipping empty slots, so it
    pays only for its real segments. With ``cfg.select_branches`` (code that is vmapped anyway,
    where the skip would become a select and every slot run) the segments are searched side by
    side (``vmap``): their wavefronts then grow in one loop, whose steps a batch pays once
    instead of once per slot (on a GPU every step of a batched loop is a round trip to the host).
    """
    cap = q.shape[0]
    coarse = wavefront.coarse_map(cfg, grid) if coarse is None else coarse

    def run(seg: jax.Array, span: jax.Array, active: jax.Array) -> tuple:
        return segment_pairs(cfg, grid, q, seg, span, active, short_case, coarse)

    if cfg.select_branches:
        p, v, has = jax.vmap(run)(segments, spans, valid)
    else:

        def one(args: tuple) -> tuple[jax.Array, jax.Array, jax.Array]:
            def skip(*_: jax.Array) -> tuple:
                return jnp.zeros_like(q), jnp.zeros_like(q), jnp.zeros((cap,), bool)

            return lax.cond(args[2], run, skip, *args)

        p, v, has = lax.map(one, (segments, spans, valid))
    return merge_segment_pairs(p, v, has)


def merge_segment_pairs(
    p: jax.Array, v: jax.Array, has: jax.Array
) -> tuple[jax.Array, jax.Array, jax.Array]:
    """Per-segment pairs ``(S, N, 3), (S, N, 3), (S, N)`` merged per control point.

    A point takes the pair of the first segment that has one (spans do not overlap, so at
    most one does).
    """
    pick = masks.first_index(has, axis=0)
    cols = jnp.arange(p.shape[1])
    return p[pick, cols], v[pick, cols], jnp.any(has, axis=0)
