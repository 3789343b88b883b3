"""The stack's planner tick (replan FSM, then the tracking bridge) flown by a kinematic vehicle.

The vehicle is where the bridge's setpoint puts it, so the tick alone is judged: a goal behind a
pillar is planned around and reached, a goal inside the pillar is rejected and held, and drones
batched with ``vmap`` fly as they would alone. One compiled program serves every check (the
planner inside it takes about a minute to compile on a CPU).
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxfly.hw.onboard.planner_stage import PlannerStage
from jaxfly.planner import BridgeConfig, FsmConfig, Mode, Report, Status, occupancy
from jaxfly.sim import vln
from jaxfly.sim.episode import _programs
from jaxfly.sim.vln_program import VlnProgram
from jaxfly.stack import tick as stack_tick
from jaxfly.world import geometry, scene

CFG = stack_tick.TickConfig()
TICKS = 300  # 3 s
PILLAR = scene.make_scene(cylinders=[[1.3, 0.05, 0.25, 0.0, 3.0]])
MAP = occupancy.MapConfig(shape=(48, 32, 24))
GRID = occupancy.grid_from_scene(MAP, PILLAR, jnp.array([-0.8, -1.6, -0.2]))
START = jnp.array([0.0, 0.0, 1.0])
REACHABLE, INSIDE = jnp.array([2.6, 0.0, 1.0]), jnp.array([1.3, 0.05, 1.0])
GOAL_TOL = 0.05  # FsmConfig.goal_tolerance: where DONE leaves the vehicle [m]


def _fly(start: jax.Array, goal: jax.Array, key: jax.Array) -> stack_tick.TickOutputs:
    """One drone: the goal on the first tick, then ``TICKS`` ticks of the kinematic loop."""
    state = stack_tick.init(CFG, start, key)

    def body(carry: tuple, k: jax.Array) -> tuple:
        state, position, velocity = carry
        inputs = stack_tick.TickInputs(position, velocity, goal, k == 0, GRID)
        state, out = stack_tick.tick(CFG, state, inputs)
        return (state, out.setpoint.position, out.setpoint.velocity), out

    _, outs = jax.lax.scan(body, (state, start, jnp.zeros(3)), jnp.arange(TICKS))
    return outs


@functools.cache
def _flights():  # noqa: ANN202 - one compiled, batched flight
    return jax.jit(jax.vmap(_fly))


KEYS = jax.random.split(jax.random.PRNGKey(0), 2)  # one planner key per drone


def _run(goals: list[jax.Array], keys: jax.Array) -> stack_tick.TickOutputs:
    outs = _flights()(jnp.stack([START] * len(goals)), jnp.stack(goals), keys)
    return jax.tree.map(np.asarray, outs)


@pytest.fixture(scope="module")
def pair() -> stack_tick.TickOutputs:
    return _run([REACHABLE, INSIDE], KEYS)


def test_a_goal_behind_a_pillar_is_planned_around_and_reached(pair) -> None:  # noqa: ANN001
    out = jax.tree.map(lambda x: x[0], pair)
    # The goal plans on its first tick; failed plans (the straight start runs through the pillar)
    # retry from a random initialisation on the next ticks until one succeeds and is loaded.
    first_ok = np.flatnonzero(out.planned & (out.status == Status.OK))[0]
    assert out.planned[0] and np.all(out.planned[: first_ok + 1]) and first_ok < 50
    assert np.array_equal(np.flatnonzero(out.new_trajectory[: first_ok + 1]), [first_ok])
    assert np.all(out.mode[first_ok:] != Mode.GEN_NEW_TRAJ)
    done = np.flatnonzero(out.report == Report.DONE)
    assert done.size == 1 and not np.isin(out.report, [Report.REJECTED, Report.FAILED]).any()
    path = out.setpoint.position
    np.testing.assert_allclose(path[done[0]], REACHABLE, atol=GOAL_TOL)
    assert out.mode[done[0]] == Mode.WAIT_TARGET
    clearance = np.asarray(geometry.distances(PILLAR, jnp.asarray(path)))
    assert clearance.min() > MAP.inflation - MAP.resolution  # kept off the inflated pillar
    steps = np.linalg.norm(np.diff(path, axis=0), axis=1)
    assert steps.max() <= CFG.ego.parameters.max_vel * np.sqrt(3) * CFG.fsm.tick * 1.05  # no jumps


def test_a_goal_inside_the_pillar_is_rejected_and_the_vehicle_holds(pair) -> None:  # noqa: ANN001
    out = jax.tree.map(lambda x: x[1], pair)
    assert out.report[0] == Report.REJECTED and out.status[0] == Status.GOAL_IN_OBSTACLE
    assert np.all(out.report[1:] == Report.NONE) and np.all(out.mode[1:] == Mode.WAIT_TARGET)
    np.testing.assert_allclose(out.setpoint.position, np.broadcast_to(START, (TICKS, 3)), atol=1e-6)


def test_batched_drones_fly_as_they_would_alone(pair) -> None:  # noqa: ANN001
    swapped = _run([INSIDE, REACHABLE], KEYS[::-1])  # each drone keeps its key
    for lane, other in ((0, 1), (1, 0)):
        for got, want in zip(jax.tree.leaves(swapped), jax.tree.leaves(pair), strict=True):
            np.testing.assert_array_equal(got[lane], want[other])


def test_the_bridge_must_run_at_the_fsm_rate() -> None:
    with pytest.raises(ValueError, match="rate_hz"):
        stack_tick.TickConfig(fsm=FsmConfig(tick=0.02), bridge=BridgeConfig(rate_hz=100.0))
    assert stack_tick.TickConfig(fsm=FsmConfig(tick=0.02), bridge=BridgeConfig(rate_hz=50.0))


def test_the_simulator_and_the_onboard_stack_fly_the_same_indoor_limits():

    indoor = stack_tick.indoor_config()
    assert (
        indoor.ego.parameters.max_vel,
        indoor.ego.parameters.max_acc,
        indoor.ego.solver.max_refines,
    ) == (1.0, 2.0, 12)
    assert VlnProgram(vln.VlnConfig()).fc == indoor
    assert _programs("crazyflie", "raptor", 0.25, 5.0).flight_cfg == indoor
    assert PlannerStage(np.zeros(3), 0.0).config == indoor
    assert PlannerStage(np.zeros(3), 0.0, max_vel=0.5).config.ego.parameters.max_vel == 0.5
    assert stack_tick.indoor_config(0.5).fsm == FsmConfig()
    assert stack_tick.indoor_config(0.5).bridge == BridgeConfig(rate_hz=1.0 / FsmConfig().tick)
