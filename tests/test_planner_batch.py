"""The flat batched planner (``jaxfly.planner.batch``) against the single-problem planner."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from planner_fixtures import EGO, forest_set, index, plan_many, plan_one
from test_planner_ego import _simple_set

from jaxfly.planner import batch, ego
from jaxfly.planner.config import Status


def _with_rejected_lane() -> tuple:
    """The simple scenes plus a request whose goal lies inside the one-pillar scene's pillar."""
    _, grids, requests = _simple_set()
    bad = ego.make_request(EGO, jnp.array([0.0, 0.4, 1.0]), jnp.array([3.0, 0.0, 1.0]))
    grids = jax.tree_util.tree_map(lambda g: jnp.concatenate([g, g[1:2]]), grids)
    requests = jax.tree_util.tree_map(
        lambda r, b: jnp.concatenate([r, b[None]]), requests, bad
    )
    return grids, requests


@pytest.mark.parametrize(
    "cfg", [batch.BatchConfig(), batch.BatchConfig(sync_fraction=1.0, max_wait=3)]
)
def test_flat_batch_equals_single_plans(cfg: batch.BatchConfig) -> None:
    # Same functions as ego.plan, different program: statuses equal, trajectories within the
    # float-reassociation tolerance of test_vmap_equals_loop_plans.
    grids, requests = _with_rejected_lane()
    got, steps = jax.jit(lambda g, r: batch.plan_batch_with_steps(EGO, g, r, cfg))(grids, requests)
    single = plan_one()
    lanes = int(got.status.shape[0])
    for i in range(lanes):
        one = single(EGO, index(grids, i), index(requests, i))
        assert int(got.status[i]) == int(one.status), i
        np.testing.assert_allclose(got.spline.ctrl[i], one.spline.ctrl, atol=0.15)
        np.testing.assert_allclose(got.spline.dt[i], one.spline.dt, rtol=1e-2)
    assert int(got.status[-1]) == Status.GOAL_IN_OBSTACLE and int(got.evaluations[-1]) == 0
    # The batch took about as many steps as its busiest lane had evaluations, not their sum.
    evals = np.asarray(got.evaluations)
    assert evals.max() <= int(steps) < evals.sum()


def test_flat_batch_on_forests_equals_vmap() -> None:
    # Against vmap(plan), the other batched program: on these forests two single-problem plans
    # end FAILED where both batched ones end OK (last-bit differences on marginal problems),
    # so the batched programs are compared with each other.
    _, grids, requests = forest_set("mid", 16, 7)
    got = jax.jit(lambda g, r: batch.plan_batch(EGO, g, r))(grids, requests)
    want = plan_many()(EGO, grids, requests)
    np.testing.assert_array_equal(got.status, want.status)
    ok = np.asarray(want.status) == Status.OK
    np.testing.assert_allclose(
        np.asarray(got.spline.ctrl)[ok], np.asarray(want.spline.ctrl)[ok], atol=0.15
    )


def test_batch_config_is_validated() -> None:
    with pytest.raises(ValueError, match="sync_fraction"):
        batch.BatchConfig(sync_fraction=0.0).validate()
    with pytest.raises(ValueError, match="max_wait"):
        batch.BatchConfig(max_wait=0).validate()
