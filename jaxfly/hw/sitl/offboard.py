"""Offboard setpoints as PX4 reads them, and the reference each flight mode hands the controller.

``SET_POSITION_TARGET_LOCAL_NED`` is decoded per its type mask into an :class:`OffboardSetpoint`
(ENU; ``None`` for ignored fields). PX4's multicopter combinations are honoured: position (with
optional velocity feed-forward), velocity only (the position reference then integrates the velocity
from where the vehicle was), yaw or yaw rate. Acceleration-only and attitude setpoints are not what
RAPTOR consumes and are refused (counted by the vehicle). Frames: ``MAV_FRAME_LOCAL_NED``, and
``MAV_FRAME_BODY_NED`` for velocities (rotated by the current heading, as PX4 does).

The fields a setpoint uses are checked first (:func:`jaxfly.hw.sitl.limits.check_fields`: finite as
float32, in range; else :class:`~jaxfly.hw.sitl.limits.SetpointRejected`), and the reference that
:func:`track` hands the controller obeys PX4's velocity and acceleration limits.
"""

from __future__ import annotations

import math
from typing import Any, NamedTuple

import numpy as np

from jaxfly.hw import frames, px4
from jaxfly.hw.sitl import commander as cmdr
from jaxfly.hw.sitl.limits import (
    SetpointLimits,
    approach_velocity,
    check_fields,
    limit_velocity,
    slew,
)


class OffboardSetpoint(NamedTuple):
    """A decoded offboard setpoint (ENU; None = not commanded)."""

    position: np.ndarray | None
    velocity: np.ndarray | None
    yaw: float | None
    yaw_rate: float | None


def decode_setpoint(msg: Any, current_yaw_enu: float) -> OffboardSetpoint | None:
    """Decodes a SET_POSITION_TARGET_LOCAL_NED, or returns None if PX4 would not use it.

    Raises:
        SetpointRejected: If a field it uses is not finite or out of range (see limits.py).
    """
    mask = int(msg.type_mask)
    use_pos = not mask & px4.IGNORE_POSITION
    use_vel = not mask & px4.IGNORE_VELOCITY
    if mask & px4.IGNORE_POSITION not in (0, px4.IGNORE_POSITION):
        return None  # partial position: not a PX4 combination
    if mask & px4.IGNORE_VELOCITY not in (0, px4.IGNORE_VELOCITY) or not (use_pos or use_vel):
        return None
    frame = int(msg.coordinate_frame)
    if frame not in (px4.MAV_FRAME_LOCAL_NED, px4.MAV_FRAME_BODY_NED):
        return None
    if frame == px4.MAV_FRAME_BODY_NED and use_pos:
        return None  # body-frame positions are not supported here (PX4 deprecates them)
    check_fields(msg)
    position = velocity = None
    if use_pos:
        position = frames.ned_to_enu([msg.x, msg.y, msg.z])
    if use_vel:
        velocity = frames.ned_to_enu([msg.vx, msg.vy, msg.vz])
        if frame == px4.MAV_FRAME_BODY_NED:
            # BODY_NED velocities are in the heading-aligned frame: (forward, right, down).
            c, s = math.cos(current_yaw_enu), math.sin(current_yaw_enu)
            fwd, right, down = msg.vx, msg.vy, msg.vz
            velocity = np.array([c * fwd + s * right, s * fwd - c * right, -down])
    yaw = (
        None
        if mask & px4.IGNORE_YAW or not math.isfinite(msg.yaw)
        else float(frames.yaw_ned_to_enu(msg.yaw))
    )
    yaw_rate = None
    if not mask & px4.IGNORE_YAW_RATE and math.isfinite(msg.yaw_rate):
        yaw_rate = -float(msg.yaw_rate)  # NED yaw rate (about down) -> ENU (about up)
    return OffboardSetpoint(position, velocity, yaw, yaw_rate)


class Tracked(NamedTuple):
    """The integrated offboard reference (what a velocity-only stream has accumulated)."""

    position: np.ndarray
    velocity: np.ndarray
    yaw: float


def track(
    previous: Tracked, setpoint: OffboardSetpoint, limits: SetpointLimits, dt: float
) -> Tracked:
    """Advances the offboard reference by ``dt`` towards the latest setpoint, within PX4's limits.

    A velocity-only setpoint is integrated from where the reference is; a position setpoint is
    approached (its velocity, if any, fed forward). Either way the reference's velocity stays
    within the velocity limits and changes within the acceleration limits.
    """
    feed_forward = np.zeros(3) if setpoint.velocity is None else setpoint.velocity
    if setpoint.position is None:
        desired = limit_velocity(feed_forward, limits)
    else:
        gap = np.asarray(setpoint.position, np.float64) - previous.position
        desired = approach_velocity(gap, feed_forward, limits, dt) if dt > 0 else previous.velocity
    velocity = slew(previous.velocity, desired, limits, dt)
    position = previous.position + velocity * dt
    if setpoint.yaw is not None:
        yaw = setpoint.yaw
    elif setpoint.yaw_rate is not None:
        rate = min(max(setpoint.yaw_rate, -limits.yaw_rate), limits.yaw_rate)
        yaw = float(frames.wrap_angle(previous.yaw + rate * dt))
    else:
        yaw = previous.yaw
    return Tracked(np.asarray(position, np.float64), np.asarray(velocity, np.float64), yaw)


def mode_reference(
    cmd: cmdr.Commander,
    params: cmdr.CommanderParams,
    offboard: Tracked,
    now: float,
) -> tuple[np.ndarray, np.ndarray, float]:
    """The (position, velocity, yaw) reference of the current mode (ENU)."""
    zero = np.zeros(3)
    if cmd.mode == cmdr.OFFBOARD:
        return offboard.position, offboard.velocity, offboard.yaw
    hold = np.asarray(cmd.hold_position, np.float64)
    if cmd.mode == cmdr.TAKEOFF:
        target = hold + np.array([0.0, 0.0, params.takeoff_altitude_m])
        return target, zero, cmd.hold_yaw
    if cmd.mode == cmdr.LAND:
        # The reference sinks at the landing speed to below the floor, so touch-down is firm.
        z = max(hold[2] - params.land_speed_m_s * (now - cmd.mode_entered), -0.3)
        vz = -params.land_speed_m_s if z > -0.3 else 0.0
        return np.array([hold[0], hold[1], z]), np.array([0.0, 0.0, vz]), cmd.hold_yaw
    return hold, zero, cmd.hold_yaw


def controller_active(cmd: cmdr.Commander, landed: bool) -> bool:
    """Whether the controller drives the motors (armed, and not idling on the ground)."""
    if not cmd.armed:
        return False
    idling = landed and cmd.mode in (cmdr.HOLD, cmdr.LAND)
    return not idling
