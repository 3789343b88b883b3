"""The EGO optimiser end to end on random forests of cylinders and walls."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from planner_fixtures import EGO, MAP, forest_set, index, plan_one

from jaxfly.planner import bspline, ego, guide, occupancy, segments, wavefront
from jaxfly.planner.config import Capacities, EgoConfig, EgoParameters, SolverOptions, Status
from jaxfly.world import geometry, scene

N_FOREST = 16
END_TOLERANCE_M = 3e-3  # start and end of a plan against the request (a refit: 2.07 mm seen)


@pytest.fixture(scope="module")
def batch() -> dict:
    """Forest problems, each planned by the single-problem function (fast on the CPU)."""
    problems, grids, requests = forest_set("mid", N_FOREST, 7)
    single = plan_one()
    results = [single(EGO, index(grids, i), index(requests, i)) for i in range(N_FOREST)]
    result = jax.tree_util.tree_map(lambda *x: jnp.stack(x), *results)
    return dict(problems=problems, grids=grids, requests=requests, result=result)


def test_forest_success_rate(batch: dict) -> None:
    status = np.asarray(batch["result"].status)
    assert np.all(np.isin(status, [s.value for s in Status]))
    # EGO-Planner reports 0.89 on its random maps; ours are at least as sparse.
    assert np.mean(status == Status.OK) >= 0.75, status


@jax.jit
def _quality(sc: scene.Scene, sp: bspline.Spline) -> tuple:
    """Samples, exact clearance, per-axis peak speed and acceleration along the whole span."""
    t = jnp.linspace(0.0, 1.0, 600) * sp.duration
    pts = bspline.sample(sp, t)
    clearance = jnp.min(geometry.distances(sc, pts))
    vel = jnp.max(jnp.abs(bspline.sample(sp, t, 1)))
    acc = jnp.max(jnp.abs(bspline.sample(sp, t, 2)))
    feasible, _ = bspline.check_feasibility(
        sp, EGO.parameters.max_vel, EGO.parameters.max_acc, EGO.parameters.feasibility_tolerance
    )
    return pts, clearance, vel, acc, feasible


def test_successful_plans_keep_clearance_and_limits(batch: dict) -> None:
    res, probs = batch["result"], batch["problems"]
    ok = np.flatnonzero(np.asarray(res.status) == Status.OK)
    assert ok.size > 0
    for i in ok:
        pts, clearance, vel, acc, feasible = _quality(index(probs.scene, i), index(res.spline, i))
        pts = np.asarray(pts)
        assert np.all(np.isfinite(pts))
        # EGO's fits are least squares over more rows than points, so the ends carry the fit's
        # residual (float32 solves themselves are good to ~1e-5 m, tests/test_planner_givens.py).
        np.testing.assert_allclose(pts[0], probs.start[i], atol=END_TOLERANCE_M)
        np.testing.assert_allclose(pts[-1], probs.goal[i], atol=END_TOLERANCE_M)
        # The map inflates obstacles by the clearance radius; sampling and voxels cost <= 1 voxel.
        assert float(clearance) >= MAP.inflation - MAP.resolution
        assert bool(feasible)
        # Convex hull: the curve's per-axis speed is bounded by its velocity control points.
        assert (
            float(vel) <= EGO.parameters.max_vel * (1 + EGO.parameters.feasibility_tolerance) + 1e-3
        )
        assert (
            float(acc) <= EGO.parameters.max_acc * (1 + EGO.parameters.feasibility_tolerance) + 1e-3
        )


def test_obstacles_bend_the_path(batch: dict) -> None:
    res, probs = batch["result"], batch["problems"]
    assert int(np.max(np.asarray(res.iterations))) > 0
    # Every accepted iteration is an evaluation; a planned problem runs at least one round.
    planned = np.asarray(res.iterations) > 0
    assert np.all(np.asarray(res.evaluations) >= np.asarray(res.iterations))
    assert np.all(np.asarray(res.rounds)[planned] >= 1)
    # At least one successful plan detours: its samples leave the straight start-goal line.
    offsets = []
    for i in np.flatnonzero(np.asarray(res.status) == Status.OK):
        pts = np.asarray(_quality(index(probs.scene, i), index(res.spline, i))[0])
        a, b = np.asarray(probs.start[i]), np.asarray(probs.goal[i])
        u = (b - a) / np.linalg.norm(b - a)
        rel = pts - a
        offsets.append(np.max(np.linalg.norm(rel - np.outer(rel @ u, u), axis=1)))
    assert max(offsets) > 0.3


def test_plan_result_reads_its_packed_counts_by_name(batch: dict) -> None:
    # Each count lands in its own column, for one result and for a stacked batch of them.
    outcome = (
        bspline.hover_spline(jnp.zeros(3), EGO.capacities.control_points),
        jnp.int32(Status.OK),
    )
    outcome += ((jnp.int32(1), jnp.int32(2), jnp.int32(3), jnp.int32(4), jnp.int32(5)),)
    one = ego.to_result((*outcome, jnp.asarray(True)))
    got = [int(getattr(one, name)) for name in ego.COUNT_FIELDS]
    assert got == [1, 2, 3, 4, 5, 1] and one.refined.dtype == jnp.bool_
    res = batch["result"]
    assert res.counts.shape == (N_FOREST, len(ego.COUNT_FIELDS))
    assert res.refined.shape == (N_FOREST,) and res.rounds.shape == (N_FOREST,)
    # A jitted plan returns five buffers: the spline's three, the status and the counts.
    assert len(jax.tree_util.tree_leaves(index(res, 0))) == 5


def test_vmap_equals_loop_pairs(batch: dict) -> None:
    # The deterministic front end: colliding segments, guide paths and {p, v} pairs, batched
    # over problems against one problem at a time.
    init = jax.jit(lambda r: ego.initial_spline(EGO, r)[0])
    splines = [init(index(batch["requests"], i)) for i in range(6)]
    ctrl = jnp.stack([sp.ctrl for sp in splines])
    n = jnp.stack([sp.n for sp in splines])
    grids = jax.tree_util.tree_map(lambda x: x[:6], batch["grids"])

    def front(grid, q, count):  # noqa: ANN001, ANN202
        seg, ok = segments.polyline_segments(EGO, q, count, grid)
        spans = segments.separate(seg, ok)
        return seg, ok, guide.pairs_for_segments(EGO, grid, q, seg, spans, ok, jnp.asarray(True))

    batched = jax.jit(jax.vmap(front))(grids, ctrl, n)
    single = jax.jit(front)
    assert bool(jnp.any(batched[1])), "some problem must have a colliding segment"
    for i in range(6):
        one = single(index(grids, i), ctrl[i], n[i])
        pairs = zip(
            jax.tree_util.tree_leaves(one),
            jax.tree_util.tree_leaves(index(batched, i)),
            strict=True,
        )
        for a, b in pairs:
            np.testing.assert_allclose(np.asarray(a, float), np.asarray(b, float), atol=1e-5)


def test_no_recompilation(batch: dict) -> None:
    single = plan_one()
    single(EGO, index(batch["grids"], 5), index(batch["requests"], 5))
    before = single._cache_size()
    single(EGO, index(batch["grids"], 6), index(batch["requests"], 6))
    assert single._cache_size() == before


@pytest.fixture(scope="module")
def pillar_grid() -> occupancy.OccupancyGrid:
    pillar = scene.make_scene(cylinders=[[3.0, 0.0, 0.5, 0.0, 3.0]])
    return occupancy.grid_from_scene(MAP, pillar, jnp.asarray([-1.5, -4.0, 0.0]))


@pytest.mark.parametrize(
    "start, goal, expected",
    [
        ([0.0, 0.0, 1.0], [3.0, 0.0, 1.0], Status.GOAL_IN_OBSTACLE),  # inside the pillar
        ([0.0, 0.0, 1.0], [30.0, 0.0, 1.0], Status.GOAL_IN_OBSTACLE),  # outside the map
        ([0.0, 0.0, 1.0], [6.0, 0.0, 2.9], Status.GOAL_IN_OBSTACLE),  # above the ceiling
        ([0.0, 0.0, 1.0], [0.1, 0.0, 1.0], Status.INFEASIBLE),  # closer than 0.2 m
        ([3.0, 0.4, 1.0], [6.0, 0.0, 1.0], Status.INFEASIBLE),  # start in the inflated pillar
        ([np.nan, 0.0, 1.0], [6.0, 0.0, 1.0], Status.INFEASIBLE),
    ],
)
def test_bad_requests_return_a_status(pillar_grid, start, goal, expected) -> None:
    res = plan_one()(EGO, pillar_grid, ego.make_request(EGO, start, goal))
    assert int(res.status) == expected
    assert np.all(np.isfinite(np.asarray(res.spline.ctrl)))


def test_pillar_is_avoided(pillar_grid) -> None:
    res = plan_one()(EGO, pillar_grid, ego.make_request(EGO, [0.0, 0.05, 1.0], [6.0, 0.0, 1.0]))
    assert int(res.status) == Status.OK
    pillar = scene.make_scene(cylinders=[[3.0, 0.0, 0.5, 0.0, 3.0]])
    pts, clearance, *_ = _quality(pillar, res.spline)
    assert float(clearance) >= MAP.inflation - MAP.resolution
    # The straight line would cross the pillar's axis; the plan passes beside it.
    near = np.asarray(pts)[np.abs(np.asarray(pts)[:, 0] - 3.0) < 0.1]
    assert np.all(np.abs(near[:, 1]) > 0.5 + MAP.inflation - MAP.resolution)


def test_wavefront_path_goes_around_a_wall() -> None:
    wall = scene.make_scene(boxes=[[3.0, 0.0, 1.5, 0.1, 1.5, 1.5, 0.0]])
    grid = occupancy.grid_from_scene(MAP, wall, jnp.asarray([-1.5, -4.0, 0.0]))
    start, goal = jnp.array([1.0, 0.2, 1.0]), jnp.array([5.0, -0.1, 1.0])
    nodes, count, ok = jax.jit(wavefront.search, static_argnums=0)(EGO, grid, start, goal)
    assert bool(ok)
    path = np.asarray(nodes[: int(count)])
    np.testing.assert_allclose(path[0], start)
    np.testing.assert_allclose(path[-1], goal)
    steps = np.linalg.norm(np.diff(path, axis=0), axis=1)
    assert steps.max() <= 0.2 * np.sqrt(3) + 0.2  # neighbouring cells (ends: exact points)
    inner = jnp.asarray(path[1:-1])
    assert not np.any(np.asarray(jax.jit(occupancy.is_occupied)(grid, inner)))
    # The wall reaches above the ceiling, so the detour must leave its y-span (1.5 + 0.2 m).
    crossing = path[np.abs(path[:, 0] - 3.0) < 0.3]
    assert np.all(np.abs(crossing[:, 1]) > 1.6)


@pytest.mark.parametrize("unroll", [2, 3])
def test_unrolled_wavefront_equals_the_plain_loop(unroll: int) -> None:
    # search_unroll runs several guarded steps per loop iteration (for GPUs); the paths, their
    # lengths and the failures must be the plain loop's exactly, also for depths it does not
    # divide and for searches that never reach the start (vmapped, as plan_batch runs them).

    problems, grids, _ = forest_set("high", 1, 5)
    grid = index(grids, 0)
    coarse = wavefront.coarse_map(EGO, grid)
    key = jax.random.PRNGKey(unroll)
    starts = jax.random.uniform(
        key, (24, 3), minval=jnp.array([0.0, -2.5, 0.5]), maxval=jnp.array([3.0, 2.5, 2.0])
    )
    goals = starts + jax.random.uniform(
        jax.random.fold_in(key, 1), (24, 3), minval=-3.0, maxval=3.0
    ) * jnp.array([1.0, 1.0, 0.3])

    def run(cfg):  # noqa: ANN001, ANN202
        return jax.jit(jax.vmap(lambda s, g: wavefront.search(cfg, grid, s, g, coarse)))(
            starts, goals
        )

    plain = run(EGO)
    unrolled = run(
        dataclasses.replace(EGO, solver=dataclasses.replace(EGO.solver, search_unroll=unroll))
    )
    for a, b in zip(plain, unrolled, strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    ok, count = np.asarray(plain[2]), np.asarray(plain[1])
    assert ok.any() and (~ok).any(), "the set should hold found and failed searches"
    assert len(set(count[ok] % unroll)) > 1, "the depths should not all divide by the unroll"


@pytest.mark.parametrize("products", ["fused", "fused_reduce"])
def test_fused_solver_products_plan_the_same(pillar_grid, products: str) -> None:
    """The solver's fused memory passes (a GPU path) give the default solver's plan."""
    solver = dataclasses.replace(
        EGO.solver,
        rebound=dataclasses.replace(EGO.solver.rebound, products=products),
        refine=dataclasses.replace(EGO.solver.refine, products=products),
    )
    other = dataclasses.replace(EGO, solver=solver)
    request = ego.make_request(EGO, [0.0, 0.05, 1.0], [6.0, 0.0, 1.0])
    base = plan_one()(EGO, pillar_grid, request)
    got = plan_one()(other, pillar_grid, request)
    assert int(got.status) == int(base.status) == Status.OK
    assert int(got.spline.n) == int(base.spline.n)
    # Rounding moves a run that stops at a gradient tolerance by centimetres (6 cm here); the
    # batch tests allow the same 0.15 m between programs that only reassociate sums.
    np.testing.assert_allclose(got.spline.ctrl, base.spline.ctrl, atol=0.15)
    np.testing.assert_allclose(got.spline.dt, base.spline.dt, rtol=2e-2)


def test_bad_planner_settings_raise_value_error() -> None:

    with pytest.raises(ValueError, match="search_window z"):
        EgoConfig(capacities=Capacities(search_window=(8, 8, 40))).validate()
    with pytest.raises(ValueError, match="search_unroll"):
        EgoConfig(solver=SolverOptions(search_unroll=0)).validate()
    with pytest.raises(ValueError, match="check_fraction"):
        EgoConfig(parameters=EgoParameters(check_fraction=0.0)).validate()


@pytest.mark.parametrize(
    "hop, start_vel",
    [(0.5, 0.0), (1.0, 0.0), (1.5, 0.0), (2.0, 0.0), (1.5, 1.0), (2.5, 1.5)],
)
def test_short_hops_plan_within_the_limits(hop: float, start_vel: float) -> None:
    """One EGO reallocation leaves short hops up to 2.5x over a_max; the extra rounds fix it."""
    empty = occupancy.grid_from_scene(MAP, scene.make_scene(), jnp.asarray([-1.5, -4.0, 0.0]))
    start = jnp.array([0.0, 0.0, 1.0])
    goal = start + jnp.array([hop, 0.3 * hop, 0.2])
    req = ego.make_request(EGO, start, goal, start_vel=[start_vel, 0.0, 0.0])
    res = plan_one()(EGO, empty, req)
    assert int(res.status) == Status.OK, Status(int(res.status)).name
    sp = res.spline
    feasible, _ = bspline.check_feasibility(
        sp, EGO.parameters.max_vel, EGO.parameters.max_acc, EGO.parameters.feasibility_tolerance
    )
    assert bool(feasible)
    p0, v0, _ = bspline.state_at(sp, 0.0)
    np.testing.assert_allclose(p0, start, atol=2e-2)  # least-squares refit, as EGO's
    np.testing.assert_allclose(v0, [start_vel, 0.0, 0.0], atol=0.05)  # no jump in velocity
    np.testing.assert_allclose(bspline.evaluate(sp, sp.duration), goal, atol=2e-2)
