"""Replan FSM and tracking bridge in a closed loop with a vehicle that follows its setpoints.

The vehicle is kinematic (it is where the bridge tells it to be), so these tests exercise the
planner's state machine, not a controller: goal reached and reported, replanning along the way,
rejection of a goal in an obstacle, and an emergency stop when a wall appears ahead.
"""

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxfly.planner import bspline, forest, occupancy, replan, tracking
from jaxfly.planner.config import EgoConfig
from jaxfly.planner.replan import FsmConfig, FsmInput, Mode, Report
from jaxfly.world import geometry, scene
from jaxfly.world.forest import DENSITIES, random_forest

EGO = EgoConfig()  # EGO's defaults: 2/3 of each trajectory checked, replanning does the rest
FSM = FsmConfig(max_failures=10)
BRIDGE = tracking.BridgeConfig()
LONG_MAP = dataclasses.replace(forest.FOREST_MAP, shape=(180, 80, 30))
ORIGIN = jnp.asarray(forest.FOREST_ORIGIN, jnp.float32)
CHUNK = 100  # ticks per jitted call (1 s)
_EVAL = jax.jit(bspline.evaluate, static_argnums=2)


@functools.cache
def _chunk():  # noqa: ANN201
    def run(fs, bs, pos, vel, grid, goal, new_goal):
        def tick(carry, k):
            fs, bs, pos, vel = carry
            obs = FsmInput(
                position=pos,
                velocity=vel,
                traj_time=bs.time,
                goal=goal,
                new_goal=new_goal & (k == 0),
            )
            fs, out = replan.fsm_step(FSM, EGO, fs, obs, grid)
            bs, sp, report = tracking.bridge_step(BRIDGE, bs, out, pos)
            return (fs, bs, sp.position, sp.velocity), (sp.position, report, out.planned, fs.mode)

        (fs, bs, pos, vel), trace = jax.lax.scan(tick, (fs, bs, pos, vel), jnp.arange(CHUNK))
        return fs, bs, pos, vel, trace

    return jax.jit(run)


def _fly(start, goal, grids, seconds: int) -> dict:
    """Runs the loop; ``grids`` is one grid or a list giving the grid for each second."""
    start = jnp.asarray(start, jnp.float32)
    fs = replan.fsm_init(EGO, start, jax.random.PRNGKey(0))
    bs = tracking.bridge_init(fs.traj)
    pos, vel = start, jnp.zeros(3)
    traces = []
    for sec in range(seconds):
        grid = grids[min(sec, len(grids) - 1)] if isinstance(grids, list) else grids
        fs, bs, pos, vel, trace = _chunk()(
            fs, bs, pos, vel, grid, jnp.asarray(goal, jnp.float32), jnp.asarray(sec == 0)
        )
        traces.append(jax.tree_util.tree_map(np.asarray, trace))
    path, reports, planned, modes = (np.concatenate(x) for x in zip(*traces, strict=True))
    return dict(path=path, reports=reports, planned=planned, modes=modes, fsm=fs)


@pytest.fixture(scope="module")
def forest_flight() -> dict:
    spec = dataclasses.replace(DENSITIES["mid"], n_cylinders=16, x_range=(1.5, 12.5))
    start, goal = jnp.array([0.0, 0.0, 1.0]), jnp.array([14.0, 0.5, 1.0])
    sc = random_forest(jax.random.PRNGKey(3), spec, jnp.stack([start, goal]))
    grid = occupancy.grid_from_scene(LONG_MAP, sc, ORIGIN)
    flight = _fly(start, goal, grid, seconds=14)
    flight["scene"] = sc
    return flight


def test_reaches_goal_and_reports_done(forest_flight: dict) -> None:
    reports = forest_flight["reports"]
    done = np.flatnonzero(reports == Report.DONE)
    assert done.size == 1, np.unique(reports)
    assert not np.any(np.isin(reports, [Report.FAILED, Report.REJECTED]))
    np.testing.assert_allclose(forest_flight["path"][done[0]], [14.0, 0.5, 1.0], atol=0.05)
    assert forest_flight["modes"][-1] == Mode.WAIT_TARGET


def test_replans_along_the_way_and_keeps_clearance(forest_flight: dict) -> None:
    n_plans = int(forest_flight["planned"].sum())
    # 14 m with a replan every 1.5 m of travel: at least 8 plans (first plan included).
    assert n_plans >= 8
    clearance = np.asarray(
        geometry.distances(forest_flight["scene"], jnp.asarray(forest_flight["path"]))
    )
    assert clearance.min() >= LONG_MAP.inflation - LONG_MAP.resolution


def test_goal_in_obstacle_is_rejected() -> None:
    pillar = scene.make_scene(cylinders=[[5.0, 0.0, 0.5, 0.0, 3.0]])
    grid = occupancy.grid_from_scene(LONG_MAP, pillar, ORIGIN)
    flight = _fly([0.0, 0.0, 1.0], [5.0, 0.1, 1.0], grid, seconds=1)
    assert Report.REJECTED in flight["reports"]
    assert flight["modes"][-1] == Mode.WAIT_TARGET
    np.testing.assert_allclose(flight["path"][-1], [0.0, 0.0, 1.0], atol=1e-5)  # never left


def test_wall_ahead_triggers_emergency_stop() -> None:
    empty = occupancy.grid_from_scene(LONG_MAP, scene.make_scene(), ORIGIN)
    flight0 = _fly([0.0, 0.0, 1.0], [9.0, 0.0, 1.0], empty, seconds=2)
    x_after = flight0["path"][-1, 0]
    assert x_after > 1.0
    # The same flight, but after 2 s a wall spanning the map appears 1.3 m ahead.
    wall_x = float(x_after) + 1.3
    wall = scene.make_scene(boxes=[[wall_x, 0.0, 1.5, 0.05, 6.0, 2.0, 0.0]])
    blocked = occupancy.grid_from_scene(LONG_MAP, wall, ORIGIN)
    flight = _fly([0.0, 0.0, 1.0], [9.0, 0.0, 1.0], [empty, empty, blocked], seconds=5)
    modes = flight["modes"]
    assert Mode.EMERGENCY_STOP in modes[200:]
    assert Report.FAILED in flight["reports"], "repeated failures must be reported upward"
    assert flight["path"][:, 0].max() < wall_x - 0.05 - LONG_MAP.inflation + LONG_MAP.resolution
    assert modes[-1] == Mode.WAIT_TARGET


def test_bridge_resumes_from_nearest_point_and_streams_at_100hz() -> None:
    ctrl = np.stack([np.linspace(0.0, 4.0, 12), np.zeros(12), np.ones(12)], 1).astype(np.float32)
    traj = bspline.make_spline(ctrl, 12, 0.25)
    st = tracking.bridge_init(bspline.hover_spline(jnp.zeros(3), 12))
    out = replan.FsmOutput(
        new_trajectory=jnp.asarray(True),
        trajectory=traj,
        report=jnp.asarray(0),
        planned=jnp.asarray(True),
        status=jnp.asarray(0),
    )
    vehicle = jnp.array([1.3, 0.2, 1.0])  # beside the path, 1.3 m along it
    step = jax.jit(tracking.bridge_step, static_argnums=0)
    st, sp, _ = step(BRIDGE, st, out, vehicle)
    t0 = float(jax.jit(tracking.nearest_time, static_argnums=0)(BRIDGE, traj, vehicle))
    np.testing.assert_allclose(sp.position[0], 1.3, atol=0.03)
    np.testing.assert_allclose(sp.position, _EVAL(traj, t0, 0), atol=1e-6)
    keep = out._replace(new_trajectory=jnp.asarray(False))
    for k in range(1, 5):
        st, sp, _ = step(BRIDGE, st, keep, vehicle)
        np.testing.assert_allclose(sp.position, _EVAL(traj, t0 + 0.01 * k, 0), atol=1e-5)
        np.testing.assert_allclose(sp.velocity, _EVAL(traj, t0 + 0.01 * k, 1), atol=1e-4)
    st = st.replace(time=jnp.asarray(traj.duration + 0.5))
    _, sp, _ = step(BRIDGE, st, keep, vehicle)
    np.testing.assert_allclose(sp.velocity, 0.0)
    np.testing.assert_allclose(sp.position, _EVAL(traj, traj.duration, 0), atol=1e-6)


def test_bridge_yaw_turns_at_most_pi_per_second() -> None:
    # A path heading -x while the vehicle faces +x: the yaw must turn at the rate limit.
    ctrl = np.stack([np.linspace(0.0, -4.0, 12), np.zeros(12), np.ones(12)], 1).astype(np.float32)
    traj = bspline.make_spline(ctrl, 12, 0.25)
    st = tracking.bridge_init(traj, yaw=0.0)
    out = replan.FsmOutput(
        new_trajectory=jnp.asarray(False),
        trajectory=traj,
        report=jnp.asarray(0),
        planned=jnp.asarray(False),
        status=jnp.asarray(0),
    )
    step = jax.jit(tracking.bridge_step, static_argnums=0)
    yaws = []
    for _ in range(150):
        st, sp, _ = step(BRIDGE, st, out, jnp.zeros(3))
        yaws.append(float(sp.yaw))
    d = np.abs(np.angle(np.exp(1j * np.diff([0.0] + yaws))))
    assert d.max() <= np.pi * BRIDGE.period + 1e-5
    assert abs(abs(yaws[-1]) - np.pi) < 0.05  # settled facing -x
