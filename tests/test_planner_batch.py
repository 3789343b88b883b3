"""The flat batched planner (``jaxfly.planner.batch``) against the single-problem planner."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from planner_fixtures import (
    EGO,
    MAP,
    forest_set,
    index,
    plan_flat,
    plan_many,
    plan_one,
    simple_set,
)
from test_planner_ego import _quality

from jaxfly.planner import batch, ego
from jaxfly.planner.config import Status


def _join(a, b):  # noqa: ANN001, ANN202 - pytrees of batched arrays
    """``a``'s problems followed by ``b``'s."""
    return jax.tree_util.tree_map(lambda x, y: jnp.concatenate([x, y]), a, b)


def _with_rejected_lane() -> tuple:
    """The simple scenes plus a request whose goal lies inside the one-pillar scene's pillar."""
    _, grids, requests = simple_set()
    bad = ego.make_request(EGO, jnp.array([0.0, 0.4, 1.0]), jnp.array([3.0, 0.0, 1.0]))
    bad = jax.tree_util.tree_map(lambda x: x[None], bad)
    return _join(grids, index(grids, np.array([1]))), _join(requests, bad)  # grid 1: one pillar


def _mixed_set() -> tuple:
    """The simple scenes, the rejected request, then 12 mid forests: one batch of 16.

    One shape for the flat batch, vmap(plan) and the forests' tests below, so each of the two
    batched programs compiles once for all of them (a batched plan compiles for ~40-60 s on a
    CPU).
    """
    grids, requests = _with_rejected_lane()
    _, forest_grids, forest_requests = forest_set("mid", 16, 7)
    first = np.arange(12)
    return _join(grids, index(forest_grids, first)), _join(requests, index(forest_requests, first))


# Every limit at its tightest, in one program: changes wait for every lane or 3 steps; one lane
# per round change, so the other waiting lanes change at later steps; a guide search per pass, so
# a change with several segments makes several passes. The mixed set's flat batch plans with it.
TIGHTEST = batch.BatchConfig(
    sync_fraction=1.0, max_wait=3, change_fraction=0.01, search_fraction=0.01
)


def test_batched_programs_equal_single_plans_and_each_other() -> None:
    # plan_batch and vmap(plan) run the same functions as plan in other programs: on the simple
    # scenes (an unambiguous route each) both equal the single plans within the float
    # reassociation that a few hundred ill-conditioned L-BFGS iterations amplify (float64 too:
    # the jerk cost is nearly flat along the path and the solver stops at |g| < 0.5; measured up
    # to 8 cm, so 1.5 voxels; dt, a peak ratio over control points, ~1 % apart). On forests two
    # single plans of these end FAILED where both batched ones end OK (last-bit differences on
    # marginal problems), so there the batched programs are compared with each other; a round's
    # Newton start goes straight to its minimiser, so a last-bit difference in whether a point
    # lies in an obstacle can send one plan round the other side of a tree: at most one may.
    grids, requests = _mixed_set()
    # With an explicit grid_index (each request its own grid) and the tightest settings: the
    # program of test_requests_sharing_grids_plan_as_with_a_copy_each (test_flat_batch_equals_
    # single_plans flies the default settings).
    got, counted = plan_flat()(EGO, grids, requests, TIGHTEST, None, jnp.arange(16))
    want = plan_many()(EGO, grids, requests)
    np.testing.assert_array_equal(got.status, want.status)
    single = plan_one()
    for i in range(3):  # the simple scenes
        one = single(EGO, index(grids, i), index(requests, i))
        assert int(one.status) == int(want.status[i]) == Status.OK, i
        for result in (got, want):
            np.testing.assert_allclose(result.spline.ctrl[i], one.spline.ctrl, atol=0.15)
            np.testing.assert_allclose(result.spline.dt[i], one.spline.dt, rtol=2e-2)
    for result in (got, want):  # the request whose goal lies in the pillar
        assert int(result.status[3]) == Status.GOAL_IN_OBSTACLE and int(result.evaluations[3]) == 0
    ok = np.asarray(want.status) == Status.OK
    gap = np.abs(np.asarray(got.spline.ctrl) - np.asarray(want.spline.ctrl)).max(axis=(1, 2))
    assert int(np.sum(gap[ok] > 0.15)) <= 1, gap[ok]
    assert int(np.sum(ok[4:])) >= 9, want.status
    # About as many steps as the busiest problem had evaluations, not their sum.
    evals = np.asarray(got.evaluations)
    assert evals.max() <= int(counted.steps) < evals.sum()


def test_flat_batch_equals_single_plans() -> None:
    # As test_batched_programs_equal_single_plans_and_each_other, with the default settings and
    # two lanes for four problems: lanes take the next problem when done.
    cfg, lanes = batch.BatchConfig(), 2
    grids, requests = _with_rejected_lane()
    # The slower of the two one-pillar problems first: lane 0 plans it, lane 1 the faster.
    order = np.array([1, 0, 2, 3])
    grids, requests = index(grids, order), index(requests, order)
    got, counted = plan_flat()(EGO, grids, requests, cfg, lanes)
    steps = counted.steps
    single = plan_one()
    for i in range(int(got.status.shape[0])):
        one = single(EGO, index(grids, i), index(requests, i))
        assert int(got.status[i]) == int(one.status), i
        np.testing.assert_allclose(got.spline.ctrl[i], one.spline.ctrl, atol=0.15)
        np.testing.assert_allclose(got.spline.dt[i], one.spline.dt, rtol=2e-2)
    assert int(got.status[-1]) == Status.GOAL_IN_OBSTACLE and int(got.evaluations[-1]) == 0
    evals = np.asarray(got.evaluations)
    # Two lanes and a work queue: lane 1 finishes first and takes the third problem, so the
    # batch does not pay lanes' fixed shares (lane 0: problems 0 and 2) of the work.
    assert evals[1] < evals[0], evals
    assert evals[1] + evals[2] <= int(steps) < evals[0] + evals[2], (evals, int(steps))


def test_flat_batch_with_fewer_lanes_plans_every_problem() -> None:
    # Eight lanes for sixteen forests (with test_the_tail_moves_to_a_smaller_batch's settings:
    # one compilation for both). Marginal problems flip between any two programs (single
    # against vmap: 2 of these 16), so the outcome is compared in bulk, and every plan called
    # OK is checked against the exact obstacles.
    problems, grids, requests = forest_set("mid", 16, 7)
    got, _ = plan_flat()(EGO, grids, requests, batch.BatchConfig(tail_fraction=0.25), 8)
    want = plan_many()(EGO, grids, requests)
    status, expected = np.asarray(got.status), np.asarray(want.status)
    assert np.mean(status == expected) >= 0.75, (status, expected)
    assert abs(int(np.sum(status == Status.OK)) - int(np.sum(expected == Status.OK))) <= 2
    assert np.all(np.asarray(got.evaluations)[status == Status.OK] > 0)
    for i in np.flatnonzero(status == Status.OK):
        _, clearance, _, _, feasible = _quality(index(problems.scene, i), index(got.spline, i))
        assert float(clearance) >= MAP.inflation - MAP.resolution and bool(feasible), i


def test_the_tail_moves_to_a_smaller_batch() -> None:
    # Once the queue is empty and at most a quarter of the 8 lanes plan, those 2 move onto a
    # batch of 2 lanes: fewer lane steps, the same plans as staying on 8 (last-bit differences
    # from the other batch size aside).
    _, grids, requests = forest_set("mid", 16, 7)

    def run(tail_fraction: float) -> tuple:
        return plan_flat()(EGO, grids, requests, batch.BatchConfig(tail_fraction=tail_fraction), 8)

    (stay, stay_steps), (moved, moved_steps) = run(1.0), run(0.25)
    assert int(stay_steps.lane_steps) == 8 * int(stay_steps.steps)
    assert int(moved_steps.lane_steps) < 0.95 * 8 * int(moved_steps.steps)
    # Every round a problem ends takes its lane through a change of at most 2 of the 8 lanes.
    for result, steps in ((stay, stay_steps), (moved, moved_steps)):
        assert 2 * int(steps.changes) >= int(np.sum(result.rounds)) > 0
        assert int(steps.changes) < int(steps.steps)
    np.testing.assert_array_equal(moved.status, stay.status)
    np.testing.assert_allclose(moved.spline.ctrl, stay.spline.ctrl, atol=0.15)
    evals = np.asarray(moved.evaluations)
    assert np.mean(evals == np.asarray(stay.evaluations)) >= 0.75, evals


def test_batch_config_is_validated() -> None:
    with pytest.raises(ValueError, match="sync_fraction"):
        batch.BatchConfig(sync_fraction=0.0).validate()
    with pytest.raises(ValueError, match="max_wait"):
        batch.BatchConfig(max_wait=0).validate()
    with pytest.raises(ValueError, match="change_fraction"):
        batch.BatchConfig(change_fraction=1.5).validate()
    with pytest.raises(ValueError, match="tail_fraction"):
        batch.BatchConfig(tail_fraction=0.0).validate()
    with pytest.raises(ValueError, match="search_fraction"):
        batch.BatchConfig(search_fraction=1.5).validate()
    grids, requests = _with_rejected_lane()
    with pytest.raises(ValueError, match="lanes"):
        batch.plan_batch(EGO, grids, requests, lanes=5)


def test_requests_sharing_grids_plan_as_with_a_copy_each() -> None:
    # The mixed set's request 3 plans on grid 3, a copy of grid 1. Sent to grid 1 instead (grid
    # 3 unread), with the stack of grids reversed and the index following it, every request
    # reads its own voxels through another layer, in the same program as the test above: every
    # plan is identical to the last bit (an index not followed would read other forests).
    grids, requests = _mixed_set()

    def plan_on(grid_index: np.ndarray, stack=grids):  # noqa: ANN001, ANN202 - a PlanResult
        return plan_flat()(EGO, stack, requests, TIGHTEST, None, jnp.asarray(grid_index))[0]

    own = plan_on(np.arange(16, dtype=np.int32))
    shared = np.arange(16, dtype=np.int32)
    shared[3] = 1
    reverse = np.arange(16)[::-1]  # grid g now sits at 15 - g
    got = plan_on((15 - shared).astype(np.int32), index(grids, reverse))
    jax.tree_util.tree_map(np.testing.assert_array_equal, got, own)
    # A traced index naming no grid makes its request INFEASIBLE, unplanned. The others plan
    # on, but one lane fewer changes when the batch's round changes fall, and a lane's last
    # bits depend on where in a change's gathered lanes it sits (XLA:CPU's vector loops and
    # their scalar remainder): measured, one of the 15 took 261 evaluations instead of 254.
    missing = np.arange(16, dtype=np.int32)
    missing[7] = 16  # no such grid
    got = plan_on(missing)
    assert int(got.status[7]) == Status.INFEASIBLE and int(got.evaluations[7]) == 0
    others = np.arange(16) != 7
    np.testing.assert_array_equal(np.asarray(got.status)[others], np.asarray(own.status)[others])
    same = np.asarray(got.evaluations)[others] == np.asarray(own.evaluations)[others]
    assert np.mean(same) >= 0.8, (got.evaluations, own.evaluations)
    ok = others & (np.asarray(own.status) == Status.OK)
    gap = np.abs(np.asarray(got.spline.ctrl) - np.asarray(own.spline.ctrl)).max(axis=(1, 2))
    assert int(np.sum(gap[ok] > 0.15)) <= 1, gap[ok]


def test_grid_index_is_checked() -> None:
    grids, requests = _with_rejected_lane()
    with pytest.raises(ValueError, match="4 grids for 3 requests"):
        batch.plan_batch(EGO, grids, index(requests, np.arange(3)))
    with pytest.raises(ValueError, match=r"grid_index must be an integer array of shape \(4,\)"):
        batch.plan_batch(EGO, grids, requests, grid_index=jnp.zeros(3, jnp.int32))
    with pytest.raises(ValueError, match="request 2 asks for grid 4"):
        batch.plan_batch(EGO, grids, requests, grid_index=jnp.array([0, 1, 4, 5]))
