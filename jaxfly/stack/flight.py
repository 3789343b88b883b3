"""Closed loop of the onboard stack's lower half: EGO planner -> tracking bridge -> policy -> drone.

Every 10 ms tick: the stack's planner tick (:func:`jaxfly.stack.tick.tick`: the replan FSM sees
the drone's odometry and may plan, then the bridge turns the active B-spline into a position +
velocity setpoint), the low-level policy (RAPTOR, or any :mod:`jaxfly.policy` entry) maps the
setpoint-relative state to motor commands, and the l2f-exact dynamics advance 10 ms. Written for
one drone; :func:`advance` runs ticks in one ``lax.scan``, so a flight is a few jitted calls (the
map is an argument: swap it between calls as the sensor sees more, e.g. with :func:`fuse_view`,
the same fusion the onboard perception runs).
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
from flax import struct

from jaxfly.dynamics import Airframe, QuadState, step
from jaxfly.planner import LogOddsMap, MapConfig, OccupancyGrid
from jaxfly.planner.bspline import Spline
from jaxfly.policy import Policy
from jaxfly.stack import fusion
from jaxfly.stack import tick as stack_tick
from jaxfly.world.camera import CameraMount, Intrinsics, mounted_pose

# The loop's planner, FSM and bridge settings are the stack tick's (hashable: a static argument).
FlightConfig = stack_tick.TickConfig
indoor_config = stack_tick.indoor_config


@struct.dataclass
class FlightCarry:
    """State of the loop between ticks."""

    quad: QuadState
    policy: Any
    stack: stack_tick.TickState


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
    return FlightCarry(
        quad=quad,
        policy=policy.init(policy.config, policy_params, airframe, quad),
        stack=stack_tick.init(cfg, quad.position, key),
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
    inputs = stack_tick.TickInputs(quad.position, quad.velocity, goal, new_goal, grid)
    stack, out = stack_tick.tick(cfg, carry.stack, inputs)
    policy_carry, action = policy.step(
        policy.config, policy_params, carry.policy, quad, out.setpoint
    )
    quad = step(airframe, quad, action, cfg.fsm.tick)
    trace = FlightTrace(
        position=quad.position,
        setpoint=out.setpoint.position,
        report=out.report,
        mode=out.mode,
        new_trajectory=out.new_trajectory,
        trajectory=out.trajectory,
    )
    return FlightCarry(quad=quad, policy=policy_carry, stack=stack), trace


def fuse_view(
    map_cfg: MapConfig,
    log_map: LogOddsMap,
    quad: QuadState,
    depth: jax.Array,
    mount: CameraMount,
    intrinsics: Intrinsics,
) -> tuple[LogOddsMap, OccupancyGrid]:
    """Fuses a depth frame taken from the drone's mounted camera into its map.

    :func:`jaxfly.stack.fusion.fuse` (what the onboard perception runs) with the camera pose of
    ``quad`` and ``mount`` (static, as ``map_cfg`` and ``intrinsics`` are); ``depth`` is e.g.
    ``world.depth_model.sense_depth`` of a frame rendered from that pose.

    Returns:
        ``(log_map, grid)``: the map recentred on the drone with the frame fused, and its grid.
    """
    pose = mounted_pose(quad.position, quad.quaternion, mount)
    return fusion.fuse(map_cfg, log_map, depth, pose, intrinsics)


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
