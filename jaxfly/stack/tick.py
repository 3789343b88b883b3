"""The planner tick the vehicle flies: EGO's replan FSM, then the tracking bridge, for one drone.

One 100 Hz tick takes odometry, an optional new goal and the current inflated map, runs the
replan state machine (:func:`jaxfly.planner.fsm_step`, planning when it must) and turns its
active B-spline into a setpoint (:func:`jaxfly.planner.bridge_step`). The same function flies
in simulation (:mod:`jaxfly.stack.flight`, under ``lax.scan`` and ``vmap``) and on board
(:class:`jaxfly.hw.onboard.planner_stage.PlannerStage`, jitted once and called from the control
thread), so the two cannot drift apart. Pure: ``tick(cfg, state, inputs) -> (state, outputs)``;
the configuration is static (hashable), the state and inputs are pytrees of arrays.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp
from flax import struct

from jaxfly.dynamics import Setpoint
from jaxfly.planner import (
    BridgeConfig,
    BridgeState,
    EgoConfig,
    EgoParameters,
    FsmConfig,
    FsmInput,
    FsmState,
    OccupancyGrid,
    SolverOptions,
    bridge_init,
    bridge_step,
    fsm_init,
    fsm_step,
)
from jaxfly.planner.bspline import Spline


@dataclasses.dataclass(frozen=True)
class TickConfig:
    """Planner, FSM and bridge settings (hashable: a static jit argument).

    Attributes:
        ego: The planner's settings (limits, horizon, optimiser).
        fsm: The replan state machine's settings; ``fsm.tick`` is the tick period.
        bridge: The tracking bridge's settings; its rate must be the FSM's.

    Raises:
        ValueError: If the bridge's period is not the FSM's tick (the bridge would advance
            along the trajectory at another speed than the FSM believes it does).
    """

    ego: EgoConfig = EgoConfig()
    fsm: FsmConfig = FsmConfig()
    bridge: BridgeConfig = BridgeConfig()

    def __post_init__(self) -> None:
        if abs(self.bridge.period - self.fsm.tick) > 1e-9 * self.fsm.tick:
            raise ValueError(
                f"the bridge runs at {self.bridge.rate_hz} Hz but the FSM ticks every "
                f"{self.fsm.tick} s; set BridgeConfig(rate_hz=1 / FsmConfig.tick)"
            )


# Indoor limits of the plans RAPTOR tracks, on board and in simulation alike: RAPTOR was trained
# from initial speeds up to 1 m/s and PX4's observation clips its velocity error at 1 m/s, so a
# faster plan is tracked with a lag it then overshoots (0.25 m past a 1.5 m/s plan's end on a
# Crazyflie, into what the goal stood off from).
INDOOR_MAX_VEL_M_S = 1.0
INDOOR_MAX_ACC_M_S2 = 2.0
# Under these limits a 3 m plan through clutter can take more than EGO's default 4 time
# reallocations to end feasible (EGO itself accepts the refined curve unchecked; jaxfly's
# planner calls it INFEASIBLE after ``max_refines``).
INDOOR_MAX_REFINES = 12


def indoor_config(
    max_vel: float = INDOOR_MAX_VEL_M_S, max_acc: float = INDOOR_MAX_ACC_M_S2
) -> TickConfig:
    """The tick's settings for indoor flight (the onboard stack's and the simulator's).

    EGO plans within ``max_vel`` / ``max_acc`` per axis with ``INDOOR_MAX_REFINES`` reallocations;
    the FSM keeps its defaults and the bridge runs at the FSM's rate.
    """
    fsm = FsmConfig()
    return TickConfig(
        ego=EgoConfig(
            parameters=EgoParameters(max_vel=max_vel, max_acc=max_acc),
            solver=SolverOptions(max_refines=INDOOR_MAX_REFINES),
        ),
        fsm=fsm,
        bridge=BridgeConfig(rate_hz=1.0 / fsm.tick),
    )


@struct.dataclass
class TickState:
    """What the tick remembers: the replan FSM's and the bridge's state."""

    fsm: FsmState
    bridge: BridgeState


class TickInputs(NamedTuple):
    """One tick's inputs (world ENU).

    Attributes:
        position: Odometry position (3,).
        velocity: Odometry velocity (3,).
        goal: Goal position (3,), read only when ``new_goal``.
        new_goal: A goal (a first one, or a refinement) arrives this tick (bool scalar).
        grid: The inflated occupancy map the planner and the safety check read.
    """

    position: jax.Array
    velocity: jax.Array
    goal: jax.Array
    new_goal: jax.Array
    grid: OccupancyGrid


class TickOutputs(NamedTuple):
    """One tick's outputs.

    Attributes:
        setpoint: Position, velocity and acceleration feed-forward, yaw and yaw rate.
        report: The planner's verdict on the active goal, a :class:`jaxfly.planner.Report` code
            (int32; ``NONE`` on most ticks); the supervisor consumes it as it is.
        mode: The FSM's :class:`jaxfly.planner.Mode` after the tick.
        planned: Whether the planner ran this tick.
        status: The plan's :class:`jaxfly.planner.Status` (``OK`` when none ran).
        new_trajectory: A plan (or a hold) replaced the active trajectory.
        trajectory: The active trajectory after the tick.
    """

    setpoint: Setpoint
    report: jax.Array
    mode: jax.Array
    planned: jax.Array
    status: jax.Array
    new_trajectory: jax.Array
    trajectory: Spline


def init(
    cfg: TickConfig, position: jax.Array, key: jax.Array, yaw: jax.Array | float = 0.0
) -> TickState:
    """Hovering at ``position`` with heading ``yaw``, no goal yet.

    Args:
        cfg: The settings.
        position: Hover position (3,).
        key: PRNG key of the planner's random initialisation.
        yaw: Heading [rad].

    Returns:
        The state.
    """
    fsm = fsm_init(cfg.ego, position, key)
    return TickState(fsm=fsm, bridge=bridge_init(fsm.traj, yaw))


def tick(cfg: TickConfig, state: TickState, inputs: TickInputs) -> tuple[TickState, TickOutputs]:
    """One tick: the replan FSM (planning when it must), then the tracking bridge.

    Args:
        cfg: The settings (static).
        state: The tick's state.
        inputs: Odometry, the goal and the map.

    Returns:
        ``(state, outputs)``.
    """
    obs = FsmInput(
        position=inputs.position,
        velocity=inputs.velocity,
        traj_time=state.bridge.time,
        goal=inputs.goal,
        new_goal=jnp.asarray(inputs.new_goal, bool),
    )
    fsm, out = fsm_step(cfg.fsm, cfg.ego, state.fsm, obs, inputs.grid)
    bridge, setpoint, report = bridge_step(cfg.bridge, state.bridge, out, inputs.position)
    outputs = TickOutputs(
        setpoint=setpoint,
        report=report,
        mode=fsm.mode,
        planned=out.planned,
        status=out.status,
        new_trajectory=out.new_trajectory,
        trajectory=out.trajectory,
    )
    return TickState(fsm=fsm, bridge=bridge), outputs
