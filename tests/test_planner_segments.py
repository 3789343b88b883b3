"""Segment detection against loop transcriptions of ``bspline_optimizer.cpp``, and the mask helpers.

The references below walk the samples and control points one at a time exactly as EGO's
``initControlPoints`` and ``check_collision_and_rebound`` do (occupancy looked up with the
planner's own ``is_occupied``, so only the loop logic is under test).
"""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from planner_fixtures import forest_set, index

from jaxfly.planner import costs, ego, guide, occupancy, segments, wavefront
from jaxfly.planner.bspline import ORDER
from jaxfly.planner.config import ENOUGH_INTERVAL, EgoConfig, EgoParameters, SolverOptions
from jaxfly.planner.numerics import masks

CASES = 24  # forest problems; each is checked on its initial polygon and two perturbed ones


def ego_init_segments(occ: np.ndarray, n: int, i_end: int, enough: int) -> list:
    """``initControlPoints``' segment loop; ``occ[i - 1, k]`` is sample k of interval i."""
    m = occ.shape[1]
    in_id = out_id = -1
    found = []
    same = enough + 1
    last_occ = got_start = got_end = end_maybe = False
    for i in range(ORDER, i_end + 1):
        for k in range(m):
            o = bool(occ[i - 1, k])
            if o and not last_occ:
                if same > enough or i == ORDER:
                    in_id, got_start = i - 1, True
                same, end_maybe = 0, False
            elif not o and last_occ:
                out_id, end_maybe, same = i, True, 0
            else:
                same += 1
            if end_maybe and (same > enough or i == n - ORDER):
                end_maybe, got_end = False, True
            last_occ = o
            if got_start and got_end:
                got_start = got_end = False
                found.append((in_id, out_id))
    return found


def ego_rebound_segments(
    occ: np.ndarray, handled: np.ndarray, n: int, i_end: int
) -> tuple[list, bool]:
    """``check_collision_and_rebound``'s loop: (segments, terminal point in obstacle)."""
    found = []
    i = ORDER - 1
    while i <= i_end:
        if occ[i] and not handled[i]:
            j = i - 1
            while j >= 0 and occ[j]:
                j -= 1
            in_id = j if j >= 0 else 0
            j = i + 1
            while j < n and occ[j]:
                j += 1
            if j >= n:
                return found, True
            found.append((in_id, j))
            i = j + 1
        i += 1
    return found, False


@functools.cache
def _polygons() -> list:
    """(grid, control points, n) for forest problems: initial fits and perturbed copies."""
    cfg = EgoConfig()
    _, grids, requests = forest_set("high", CASES, 11)
    init = jax.jit(lambda r: ego.initial_spline(cfg, r)[0])
    out = []
    for i in range(CASES):
        sp = init(index(requests, i))
        grid = index(grids, i)
        for scale in (0.0, 0.25, 0.5):
            noise = jax.random.normal(jax.random.PRNGKey(100 + i), sp.ctrl.shape) * scale
            out.append((grid, sp.ctrl + noise, sp.n))
    return out


@pytest.mark.parametrize("fraction", [2.0 / 3.0, 1.0])
def test_polyline_segments_follow_init_control_points(fraction: float) -> None:
    """Same segments as EGO's sample loop, including debounced gaps, at 2/3 and full checks."""
    cfg = EgoConfig(parameters=EgoParameters(check_fraction=fraction))
    m = cfg.capacities.samples_per_interval
    detect = jax.jit(lambda g, q, n: segments.polyline_segments(cfg, q, n, g))
    a = 1.0 - jnp.arange(m) / m
    total = merged = 0
    for grid, q, n in _polygons():
        count = int(n)
        pts = a[None, :, None] * q[:-1, None, :] + (1.0 - a)[None, :, None] * q[1:, None, :]
        occ = np.asarray(occupancy.is_occupied(grid, pts))
        i_end = count - ORDER - (int((count - 2 * ORDER) * (1.0 - fraction) + 1e-4))
        ref = ego_init_segments(occ, count, i_end, ENOUGH_INTERVAL)[: cfg.capacities.max_segments]
        seg, ok = detect(grid, q, n)
        got = [tuple(int(v) for v in row) for row in np.asarray(seg)[np.asarray(ok)]]
        assert got == ref
        total += len(ref)
        # Coverage: short free gaps inside an obstacle that EGO's debouncing merges.
        flat = occ[ORDER - 1 : i_end].reshape(-1)
        runs = np.diff(np.flatnonzero(np.diff(flat.astype(int))))
        merged += int(np.any((runs <= ENOUGH_INTERVAL + 1) & (runs > 0)))
    assert total >= 20 and merged >= 3, (total, merged)


def test_new_obstacle_segments_follow_check_collision_and_rebound() -> None:
    """Same segments and terminal flag as EGO's rebound scan (which skips past each segment)."""
    cfg = EgoConfig()
    detect = jax.jit(lambda g, q, n, pr: segments.new_obstacle_segments(cfg, q, n, g, pr))
    # The optimiser's stop test, on axis-major points and pairs.
    stop_test = jax.jit(
        lambda g, q, n, pr: segments.has_new_obstacle(cfg, q.T, n, g, costs.pairs_axis_major(pr))
    )
    total = terminals = 0
    cases = list(_polygons())
    for grid, q, n in cases[:6]:
        # The end of the polygon sunk below the virtual ground: a terminal point in obstacle.
        count = int(n)
        tail = jnp.arange(q.shape[0]) >= count - ORDER - (count - 2 * ORDER) // 3 - 1
        cases.append((grid, jnp.where(tail[:, None], q.at[:, 2].set(-1.0), q), n))
    for k, (grid, q, n) in enumerate(cases):
        count, cap = int(n), q.shape[0]
        key = jax.random.PRNGKey(k)
        # Random pairs: about half the points carry one, pushing some of them out of "new".
        p = q[:, None, :] + 0.3 * jax.random.normal(key, (cap, 4, 3))
        v = jax.random.normal(jax.random.fold_in(key, 1), (cap, 4, 3))
        v = v / jnp.linalg.norm(v, axis=-1, keepdims=True)
        valid = jax.random.uniform(jax.random.fold_in(key, 2), (cap, 4)) < 0.15
        occ = np.asarray(occupancy.is_occupied(grid, q)) & (np.arange(cap) < count)
        d = np.asarray(jnp.sum((q[:, None, :] - p) * v, axis=-1))
        handled = np.any(np.asarray(valid) & (d < float(grid.resolution)), axis=1)
        i_end = count - ORDER - (count - 2 * ORDER) // 3
        ref, ref_terminal = ego_rebound_segments(occ, handled, count, i_end)
        seg, ok, found, terminal = detect(grid, q, n, (p, v, valid))
        assert bool(terminal) == ref_terminal
        assert bool(found) == bool(stop_test(grid, q, n, (p, v, valid))) == (len(ref) > 0)
        if not ref_terminal:
            got = [tuple(int(x) for x in row) for row in np.asarray(seg)[np.asarray(ok)]]
            assert got == ref[: cfg.capacities.max_segments]
        total += len(ref)
        terminals += ref_terminal
    assert total >= 10 and terminals >= 1, (total, terminals)


def test_mask_helpers_match_numpy() -> None:
    """The cumulative-op-free index helpers against plain numpy on random masks."""
    rng = np.random.default_rng(0)
    before = jax.jit(masks.nearest_before, static_argnums=1)
    after = jax.jit(masks.nearest_after, static_argnums=1)
    first = jax.jit(masks.first_true, static_argnums=1)
    for _ in range(20):
        flags = rng.random(32) < rng.uniform(0.0, 0.5)
        idx = np.flatnonzero(flags)
        for inclusive in (False, True):
            want_b = [
                max([j for j in idx if j < i or (inclusive and j == i)], default=-1)
                for i in range(32)
            ]
            want_a = [
                min([j for j in idx if j > i or (inclusive and j == i)], default=32)
                for i in range(32)
            ]
            np.testing.assert_array_equal(before(jnp.asarray(flags), inclusive), want_b)
            np.testing.assert_array_equal(after(jnp.asarray(flags), inclusive), want_a)
        pos, ok = first(jnp.asarray(flags), 4)
        np.testing.assert_array_equal(np.asarray(ok), np.arange(4) < len(idx))
        np.testing.assert_array_equal(np.asarray(pos)[np.asarray(ok)], idx[:4])
        np.testing.assert_array_equal(np.asarray(pos)[~np.asarray(ok)], 0)
        np.testing.assert_array_equal(
            np.asarray(masks.all_so_far(jnp.asarray(flags[:6]))), np.cumprod(flags[:6]) > 0
        )
        shifted = np.asarray(masks.shift(jnp.asarray(flags), 2, False))
        np.testing.assert_array_equal(shifted, np.concatenate([[False, False], flags[:-2]]))
        shifted = np.asarray(masks.shift(jnp.asarray(flags), -3, True))
        np.testing.assert_array_equal(shifted, np.concatenate([flags[3:], [True] * 3]))


def test_first_index_and_argmin_match_jnp() -> None:
    """The min-reduction stand-ins for argmax/argmin: first hit, 0 when none, ties to the first."""
    rng = np.random.default_rng(1)
    first = jax.jit(masks.first_index, static_argnums=1)
    for density in (0.0, 0.05, 0.5, 1.0):
        flags = rng.random((5, 40)) < density
        for axis in (0, 1):
            np.testing.assert_array_equal(
                first(jnp.asarray(flags), axis), np.argmax(flags, axis=axis)
            )
    none = jnp.zeros(9, bool)
    assert int(masks.first_index(none, missing=8)) == 8
    assert int(masks.first_index(none.at[3].set(True), missing=8)) == 3
    values = rng.integers(0, 5, 64).astype(np.float32)  # many ties
    values[rng.random(64) < 0.3] = np.inf
    np.testing.assert_array_equal(jax.jit(masks.argmin)(jnp.asarray(values)), np.argmin(values))
    assert int(masks.argmin(jnp.full(8, jnp.inf))) == 0


@functools.partial(jax.jit, static_argnums=0)  # op by op these take longer than compiling
def _bent_search(
    cfg: EgoConfig,
    grid: occupancy.OccupancyGrid,
    request: ego.PlanRequest,
    seg_in: jax.Array,
    seg_out: jax.Array,
) -> tuple:
    """The initial control points bent sideways, and the guide search between two of them."""
    prep = ego.prepare(cfg, grid, request)
    bend = (
        jnp.asarray([0.0, 0.15, 0.0]) * jnp.sin(jnp.arange(cfg.capacities.control_points))[:, None]
    )
    q = prep.spline.ctrl + bend
    nodes, count, ok = wavefront.search(cfg, grid, q[seg_in], q[seg_out], prep.problem.coarse)
    return q, nodes, count, ok


@functools.partial(jax.jit, static_argnums=0)
def _every_point_pairs(
    cfg: EgoConfig,
    grid: occupancy.OccupancyGrid,
    q: jax.Array,
    nodes: jax.Array,
    count: jax.Array,
) -> tuple:
    """Cuts and anchors of every control point at once (the reference of the chunked pass)."""
    cap = q.shape[0]
    j = jnp.arange(cap)
    normals = q[jnp.clip(j + 1, 0, cap - 1)] - q[jnp.clip(j - 1, 0, cap - 1)]
    cuts, found = jax.vmap(lambda pt, nm: guide._cut(nodes, count, pt, nm))(q, normals)
    p, v, anchored = jax.vmap(lambda c, pt: guide._anchor(cfg, grid, c, pt))(cuts, q)
    return p, v, found, anchored


@pytest.mark.parametrize("span", [(3, 5), (2, 11), (1, 14)])  # 1, 8 and 12 interior points
def test_chunked_interior_pairs_equal_every_point_at_once(span: tuple) -> None:
    # guide._interior_pairs computes cuts and anchors CHUNK points at a time; the reference
    # computes them for every control point in one vmap and keeps the interior ones.
    cfg = EgoConfig()
    _, grids, requests = forest_set("high", 1, 3)
    grid = index(grids, 0)
    seg_in, seg_out = jnp.asarray(span[0]), jnp.asarray(span[1])
    q, nodes, count, ok = _bent_search(cfg, grid, index(requests, 0), seg_in, seg_out)
    assert bool(ok)
    got = jax.jit(guide._interior_pairs, static_argnums=0)(
        cfg, grid, q, nodes, count, seg_in, seg_out
    )
    j = jnp.arange(q.shape[0])
    p, v, found, anchored = _every_point_pairs(cfg, grid, q, nodes, count)
    own = (j > seg_in) & (j < seg_out) & found & anchored
    np.testing.assert_array_equal(np.asarray(got[2]), np.asarray(own))
    assert int(np.sum(own)) >= 1
    keep = np.asarray(own)
    np.testing.assert_allclose(np.asarray(got[0])[keep], np.asarray(p)[keep], atol=1e-6)
    np.testing.assert_allclose(np.asarray(got[1])[keep], np.asarray(v)[keep], atol=1e-6)


@pytest.mark.parametrize("stride", [1, 2, 3, 4])
def test_coarse_map_matches_a_block_any_in_numpy(stride: int) -> None:
    # wavefront.coarse_map reads a z-run of 2 or 4 voxels as one integer word; the reference is
    # a plain any() over every cell's block, with the virtual ground and ceiling applied.
    rng = np.random.default_rng(stride)
    shape = (26, 21, 18)  # not multiples of 4: the partial cells at the far ends are dropped
    occupied = rng.random(shape) < 0.02
    grid = occupancy.OccupancyGrid(
        occupied=jnp.asarray(occupied),
        origin=jnp.asarray([-1.0, 2.0, -0.3]),
        ground=jnp.asarray(0.0),
        ceiling=jnp.asarray(1.0),
    )
    cfg = EgoConfig(solver=SolverOptions(search_stride=stride))
    got = np.asarray(jax.jit(wavefront.coarse_map, static_argnums=0)(cfg, grid).free)
    cells = tuple(s // stride for s in shape)
    blocks = occupied[: cells[0] * stride, : cells[1] * stride, : cells[2] * stride]
    blocks = blocks.reshape(cells[0], stride, cells[1], stride, cells[2], stride)
    any_occupied = blocks.any(axis=(1, 3, 5))
    z_lo = -0.3 + (np.arange(cells[2]) * stride + 0.5) * 0.1
    outside = (z_lo < 0.0) | (z_lo + (stride - 1) * 0.1 >= 1.0)
    want = ~(any_occupied | outside[None, None, :])
    assert got.shape == want.shape
    np.testing.assert_array_equal(got, want)
    assert 0 < want.sum() < want.size  # both kinds of cell occur
