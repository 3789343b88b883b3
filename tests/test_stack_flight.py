"""The planner -> bridge -> RAPTOR -> dynamics loop flies around an obstacle to the goal."""

import importlib.util

import jax
import jax.numpy as jnp
import numpy as np

from jaxfly.dynamics import get_preset, hover_state
from jaxfly.planner import Report, forest, occupancy
from jaxfly.policy import get_policy
from jaxfly.stack import flight
from jaxfly.world import geometry, scene


def test_raptor_flies_planned_trajectory_around_a_pillar() -> None:
    start, goal = jnp.array([0.0, 0.0, 1.0]), jnp.array([6.0, 0.1, 1.0])
    pillar = scene.make_scene(cylinders=[[3.0, 0.05, 0.4, 0.0, 3.0]])
    grid = occupancy.grid_from_scene(forest.FOREST_MAP, pillar, jnp.asarray(forest.FOREST_ORIGIN))
    airframe = get_preset("crazyflie")
    policy, shared = get_policy("raptor")
    params = policy.bind(policy.config, shared, airframe)
    cfg = flight.FlightConfig()
    key = jax.random.PRNGKey(0)
    carry = flight.init(cfg, policy, params, airframe, hover_state(airframe, start), key)
    run = jax.jit(
        lambda c, g, new: flight.advance(cfg, policy, params, airframe, c, g, goal, new, 100)
    )
    traces = []
    for second in range(7):
        carry, trace = run(carry, grid, jnp.asarray(second == 0))
        traces.append(jax.tree_util.tree_map(np.asarray, trace))
    trace = jax.tree_util.tree_map(lambda *x: np.concatenate(x), *traces)
    done = np.flatnonzero(trace.report == Report.DONE)
    assert done.size == 1 and not np.any(np.isin(trace.report, [Report.FAILED, Report.REJECTED]))
    # RAPTOR tracks the bridge's setpoints (the paper reports 17.6 cm mean tracking error).
    tracking = np.linalg.norm(trace.position - trace.setpoint, axis=1)
    assert tracking.mean() < 0.2
    clearance = np.asarray(jax.jit(geometry.distances)(pillar, jnp.asarray(trace.position)))
    # The plan keeps the 0.2 m inflation; the flown path may lag it by the tracking error.
    assert clearance.min() > 0.2 - 0.1
    np.testing.assert_allclose(trace.position[-1], goal, atol=0.2)


def test_the_forest_demo_flies_to_the_goal_and_draws_it(tmp_path) -> None:
    # scripts/fly_forest.py whole (the forest demo): 16 cylinders and a wall over 14 m, replanned.

    spec = importlib.util.spec_from_file_location("fly_forest", "scripts/fly_forest.py")
    script = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(script)
    png = tmp_path / "forest.png"
    summary = script.main(["--out", str(png)])
    assert summary["report"] == "DONE" and summary["final_error_m"] < 0.3
    # The map inflates obstacles by 0.2 m: clearance kept to within one 0.1 m voxel of it.
    assert summary["min_clearance_m"] >= forest.FOREST_MAP.inflation - forest.FOREST_MAP.resolution
    assert summary["trajectories"] >= 2 and summary["tracking_error_mean_m"] < 0.25
    assert png.stat().st_size > 20_000
