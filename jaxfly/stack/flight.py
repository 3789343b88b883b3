"""Closed loop of the onboard stack's lower half: EGO planner -> tracking bridge -> policy -> drone.

Every 10 ms tick: the replan FSM (:func:`jaxfly.planner.fsm_step`) sees the drone's odometry and
may plan; the bridge turns the active B-spline into a position + velocity setpoint; the low-level
policy (RAPTOR, or any :mod:`jaxfly.policy` entry) maps the setpoint-relative state to motor
commands; the l2f-exact dynamics advance 10 ms. Written for one drone; :func:`advance` runs ticks
in one ``lax.scan``, so a flight is a few jitted calls (the map is an argument: swap it between
calls as the sensor sees more).
"""

from __future__ import annotations

import dataclasses
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
from flax import struct

from jaxfly.dynamics import Airframe, QuadState, step
from jaxfly.planner import (
    BridgeConfig,
    BridgeState,
    EgoConfig,
    FsmConfig,
    FsmInput,
    FsmState,
    OccupancyGrid,
    bridge_init,
    bridge_step,
    fsm_init,
    fsm_step,
)
from jaxfly.planner.bspline import Spline
from jaxfly.policy import Policy, Setpoint


@dataclasses.dataclass(frozen=True)
class FlightConfig:
    """Planner, FSM and bridge settings of the loop (hashable: a static jit argument)."""

    ego: EgoConfig = EgoConfig()
    fsm: FsmConfig = FsmConfig()
    bridge: BridgeConfig = BridgeConfig()


@struct.dataclass
class FlightCarry:
    """State of the loop between ticks."""

    quad: QuadState
    policy: Any
    fsm: FsmState
    bridge: BridgeState


class FlightTrace(NamedTuple):
    """Per-tick record of a flight (stacked along time by :func:`advance`)."""

    position: jax.Array  # flown position after the tick
    setpoint: jax.Array  # commanded position
    report: jax.Array  # jaxfly.planner.Report
    mode: jax.Array  # jaxfly.planner.Mode
    new_trajectory: jax.Array  # a plan (or a hold) replaced the active trajectory
    trajectory: Spline  # the active trajectory after the tick


def init(
    cfg: FlightConfig,
    policy: Policy,
    policy_params: Any,
    airframe: Airframe,
    quad: QuadState,
    key: jax.Array,
) -> FlightCarry:
    """A loop at ``quad`` with no goal yet (the FSM holds the current position)."""
    fsm = fsm_init(cfg.ego, quad.position, key)
    return FlightCarry(
        quad=quad,
        policy=policy.init(policy.config, policy_params, airframe, quad),
        fsm=fsm,
        bridge=bridge_init(fsm.traj),
    )


def tick(
    cfg: FlightConfig,
    policy: Policy,
    policy_params: Any,
    airframe: Airframe,
    carry: FlightCarry,
    grid: OccupancyGrid,
    goal: jax.Array,
    new_goal: jax.Array,
) -> tuple[FlightCarry, FlightTrace]:
    """One 10 ms tick of plan -> setpoint -> policy -> dynamics."""
    quad = carry.quad
    obs = FsmInput(quad.position, quad.velocity, carry.bridge.time, goal, new_goal)
    fsm, out = fsm_step(cfg.fsm, cfg.ego, carry.fsm, obs, grid)
    bridge, sp, report = bridge_step(cfg.bridge, carry.bridge, out, quad.position)
    target = Setpoint(
        position=sp.position, velocity=sp.velocity, acceleration=sp.acceleration, yaw=sp.yaw
    )
    policy_carry, action = policy.step(policy.config, policy_params, carry.policy, quad, target)
    quad = step(airframe, quad, action, cfg.fsm.tick)
    trace = FlightTrace(
        position=quad.position,
        setpoint=sp.position,
        report=report,
        mode=fsm.mode,
        new_trajectory=out.new_trajectory,
        trajectory=out.trajectory,
    )
    return FlightCarry(quad=quad, policy=policy_carry, fsm=fsm, bridge=bridge), trace


def advance(
    cfg: FlightConfig,
    policy: Policy,
    policy_params: Any,
    airframe: Airframe,
    carry: FlightCarry,
    grid: OccupancyGrid,
    goal: jax.Array,
    new_goal: jax.Array,
    n_ticks: int,
) -> tuple[FlightCarry, FlightTrace]:
    """``n_ticks`` ticks in one ``lax.scan``; ``new_goal`` is delivered on the first tick only."""

    def body(c: FlightCarry, k: jax.Array) -> tuple[FlightCarry, FlightTrace]:
        fresh = jnp.asarray(new_goal) & (k == 0)
        return tick(cfg, policy, policy_params, airframe, c, grid, goal, fresh)

    return jax.lax.scan(body, carry, jnp.arange(n_ticks))
