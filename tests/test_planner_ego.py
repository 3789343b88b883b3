"""The EGO optimiser end to end on random forests of cylinders and walls."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from planner_fixtures import EGO, MAP, dense_samples, forest_set, index, min_clearance, plan_many, plan_one

from jaxfly.planner import bspline, ego, forest, guide, occupancy, scene, segments, wavefront
from jaxfly.planner.config import Status

N_FOREST = 9  # plus three simple scenes: one batch of 12, one compilation
SIMPLE = [
    [],  # empty
    [[3.0, 0.0, 0.5, 0.0, 3.0]],  # one pillar
    [[2.6, 0.6, 0.4, 0.0, 3.0], [4.4, -0.5, 0.35, 0.0, 3.0]],  # two pillars
]


def _simple_set() -> tuple:
    cap = forest.DENSITIES["mid"]
    scenes = [scene.make_scene(c, capacity=(cap.n_cylinders, max(cap.n_walls, 1))) for c in SIMPLE]
    stacked = jax.tree_util.tree_map(lambda *x: jnp.stack(x), *scenes)
    starts = jnp.array([[0.0, 0.0, 1.0], [0.0, 0.4, 1.0], [0.0, 0.0, 1.0]])
    goals = jnp.array([[6.5, 0.3, 1.0], [6.5, 0.0, 1.0], [6.5, -0.2, 1.1]])
    grids = jax.vmap(forest.forest_grid)(stacked)
    requests = jax.vmap(lambda s, g: ego.make_request(EGO, s, g))(starts, goals)
    return forest.ForestProblem(stacked, starts, goals), grids, requests


@pytest.fixture(scope="module")
def batch() -> dict:
    problems, grids, requests = forest_set("mid", N_FOREST, 7)
    simple = _simple_set()
    cat = lambda a, b: jax.tree_util.tree_map(lambda x, y: jnp.concatenate([x, y]), a, b)  # noqa: E731
    problems, grids, requests = cat(problems, simple[0]), cat(grids, simple[1]), cat(requests, simple[2])
    result = plan_many()(EGO, grids, requests)
    jax.block_until_ready(result)
    return dict(problems=problems, grids=grids, requests=requests, result=result)


def test_forest_success_rate(batch: dict) -> None:
    status = np.asarray(batch["result"].status)[:N_FOREST]
    assert np.all(np.isin(status, [s.value for s in Status]))
    # EGO-Planner reports 0.89 on its random maps; ours are at least as sparse.
    assert np.mean(status == Status.OK) >= 0.75, status


def test_successful_plans_keep_clearance_and_limits(batch: dict) -> None:
    res, probs = batch["result"], batch["problems"]
    ok = np.flatnonzero(np.asarray(res.status) == Status.OK)  # forest and simple scenes
    assert ok.size > 0
    for i in ok:
        sp = index(res.spline, i)
        pts = np.asarray(dense_samples(sp))
        assert np.all(np.isfinite(pts))
        np.testing.assert_allclose(pts[0], probs.start[i], atol=1e-3)
        np.testing.assert_allclose(pts[-1], probs.goal[i], atol=2e-3)
        # The map inflates obstacles by the clearance radius; sampling and voxels cost <= 1 voxel.
        assert min_clearance(index(probs.scene, i), sp) >= MAP.inflation - MAP.resolution
        feasible, _ = bspline.check_feasibility(sp, EGO.max_vel, EGO.max_acc, EGO.feasibility_tolerance)
        assert bool(feasible)
        # Convex hull: the curve's per-axis speed is bounded by its velocity control points.
        t = jnp.linspace(0.0, 1.0, 400) * sp.duration
        vel = np.abs(np.asarray(bspline.sample(sp, t, 1)))
        acc = np.abs(np.asarray(bspline.sample(sp, t, 2)))
        assert vel.max() <= EGO.max_vel * (1 + EGO.feasibility_tolerance) + 1e-3
        assert acc.max() <= EGO.max_acc * (1 + EGO.feasibility_tolerance) + 1e-3


def test_obstacles_bend_the_path(batch: dict) -> None:
    res = batch["result"]
    iters = np.asarray(res.iterations)
    bent = [i for i in range(N_FOREST) if int(res.status[i]) == Status.OK]
    assert iters.max() > 0
    # At least one successful plan detours: its samples leave the straight start-goal line.
    probs = batch["problems"]
    offsets = []
    for i in bent:
        pts = np.asarray(dense_samples(index(res.spline, i)))
        a, b = np.asarray(probs.start[i]), np.asarray(probs.goal[i])
        u = (b - a) / np.linalg.norm(b - a)
        rel = pts - a
        offsets.append(np.max(np.linalg.norm(rel - np.outer(rel @ u, u), axis=1)))
    assert max(offsets) > 0.3


def test_vmap_equals_loop_first_round(batch: dict) -> None:
    # The deterministic front end (initial spline, colliding segments, guide paths, pairs).
    def first_round(grid, req):  # noqa: ANN001, ANN202
        sp, _ = ego.initial_spline(EGO, req)
        seg, ok = segments.polyline_segments(EGO, sp.ctrl, sp.n, grid)
        spans = segments.separate(seg, ok)
        return sp.ctrl, seg, ok, guide.pairs_for_segments(EGO, grid, sp.ctrl, seg, spans, ok, True)

    batched = jax.jit(jax.vmap(first_round))(batch["grids"], batch["requests"])
    single = jax.jit(first_round)
    assert bool(jnp.any(batched[2])), "some problem must have a colliding segment"
    for i in range(N_FOREST):
        one = single(index(batch["grids"], i), index(batch["requests"], i))
        for a, b in zip(jax.tree_util.tree_leaves(one), jax.tree_util.tree_leaves(index(batched, i))):
            np.testing.assert_allclose(np.asarray(a, float), np.asarray(b, float), atol=1e-5)


def test_vmap_equals_loop_plans(batch: dict) -> None:
    # Whole plans: batched and single programs differ in the last bits (float reassociation), and
    # a few hundred ill-conditioned L-BFGS iterations amplify that (float64 too: the jerk cost is
    # nearly flat along the path and the solver stops at |g| < 0.5), so two runs end a few
    # centimetres apart (measured: up to 8 cm). Same status, same route: 1.5 voxels.
    single = plan_one()
    for i in range(N_FOREST, N_FOREST + len(SIMPLE)):
        one = single(EGO, index(batch["grids"], i), index(batch["requests"], i))
        assert int(one.status) == int(batch["result"].status[i]) == Status.OK
        np.testing.assert_allclose(one.spline.ctrl, batch["result"].spline.ctrl[i], atol=0.15)
        np.testing.assert_allclose(one.spline.dt, batch["result"].spline.dt[i], rtol=1e-2)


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
    sp = res.spline
    pts = np.asarray(dense_samples(sp))
    assert np.min(np.hypot(pts[:, 0] - 3.0, pts[:, 1])) >= 0.5 + MAP.inflation - MAP.resolution
    assert int(res.rebounds) + int(res.restarts) >= 0 and int(res.iterations) > 0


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
    assert not np.any(np.asarray(occupancy.is_occupied(grid, inner)))
    # The wall reaches above the ceiling, so the detour must leave its y-span (1.5 + 0.2 m).
    crossing = path[np.abs(path[:, 0] - 3.0) < 0.3]
    assert np.all(np.abs(crossing[:, 1]) > 1.6)
