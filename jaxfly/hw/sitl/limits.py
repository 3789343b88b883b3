"""What ``jaxfly sitl`` takes from the link, how fast it lets the vehicle go, and what is a crash.

Each layer fails closed:

- **Field checks.** The fields a ``SET_POSITION_TARGET_LOCAL_NED`` uses are read as float32, the
  wire's type (a float64 from a Python client that does not fit becomes infinite there), and must
  be finite and in range: a position inside the world, speeds within ``SETPOINT_SPEED_RANGE_M_S``,
  a yaw within two turns, a yaw rate within ``SETPOINT_YAW_RATE_RANGE``. Anything else raises
  :class:`SetpointRejected` with the reason, and the setpoint is never flown.
- **PX4's limits** (:class:`SetpointLimits`, PX4's parameters and defaults): the offboard reference
  moves no faster than ``MPC_XY_VEL_MAX`` horizontally and ``MPC_Z_VEL_MAX_UP`` / ``_DN``
  vertically, its velocity changes no faster than ``MPC_ACC_HOR_MAX`` and ``MPC_ACC_UP_MAX`` /
  ``MPC_ACC_DOWN_MAX``, and yaw rates are cut to ``MC_YAWRATE_MAX``. A far position setpoint is
  approached on that profile, braking in time; a moving one with its velocity feed-forward is
  followed without lag. In range but above a limit is cut to the limit, as PX4 truncates.
- **Crashes** (:func:`crash_reason`): leaving the world, hitting the floor faster than a landing
  can, a non-finite state. The vehicle reports them; it never exits.
"""

from __future__ import annotations

import math
from typing import Any, NamedTuple

import numpy as np

from jaxfly.hw import px4

WORLD_XY_M = 1000.0  # the simulated world: |x|, |y| <= this [m] (ENU)
WORLD_CEILING_M = 1000.0  # and up to this altitude [m]
SETPOINT_FLOOR_M = -10.0  # lowest setpoint altitude: a target below the floor lands the vehicle
SETPOINT_SPEED_RANGE_M_S = 100.0  # beyond any limit PX4 allows (MPC_XY_VEL_MAX <= 20 m/s)
SETPOINT_YAW_RANGE = 4.0 * math.pi
SETPOINT_YAW_RATE_RANGE = 100.0  # rad/s (MC_YAWRATE_MAX <= 1800 deg/s = 31 rad/s)
CRASH_SPEED_M_S = 3.0  # touching the floor faster than this is a crash, not a landing


class SetpointRejected(ValueError):
    """A setpoint with a field that is not finite or out of range (the message says which)."""


class SetpointLimits(NamedTuple):
    """PX4's velocity, acceleration and yaw-rate limits (parameter names and PX4's defaults)."""

    xy_vel: float = 12.0  # MPC_XY_VEL_MAX [m/s]
    z_vel_up: float = 3.0  # MPC_Z_VEL_MAX_UP [m/s]
    z_vel_down: float = 1.5  # MPC_Z_VEL_MAX_DN [m/s]
    xy_acc: float = 5.0  # MPC_ACC_HOR_MAX [m/s^2]
    z_acc_up: float = 4.0  # MPC_ACC_UP_MAX [m/s^2]
    z_acc_down: float = 3.0  # MPC_ACC_DOWN_MAX [m/s^2]
    yaw_rate: float = math.radians(200.0)  # MC_YAWRATE_MAX [rad/s]


def _wire(msg: Any, name: str) -> float:
    """A field as the float32 the wire carries (a float64 that does not fit becomes infinite)."""
    with np.errstate(over="ignore"):
        return float(np.float32(getattr(msg, name)))


def _check(name: str, value: float, low: float, high: float) -> None:
    if not math.isfinite(value):
        raise SetpointRejected(f"{name} is {value}")
    if not low <= value <= high:
        raise SetpointRejected(f"{name} {value:.3g} outside [{low:g}, {high:g}]")


def check_fields(msg: Any) -> None:
    """Checks the fields a SET_POSITION_TARGET_LOCAL_NED's type mask uses (NED on the wire).

    A NaN yaw or yaw rate means "not commanded" (MAVSDK sends it) and passes.

    Raises:
        SetpointRejected: For the first field that is not finite or out of range.
    """
    mask = int(msg.type_mask)
    if not mask & px4.IGNORE_POSITION:
        _check("x", _wire(msg, "x"), -WORLD_XY_M, WORLD_XY_M)  # north
        _check("y", _wire(msg, "y"), -WORLD_XY_M, WORLD_XY_M)  # east
        _check("z", _wire(msg, "z"), -WORLD_CEILING_M, -SETPOINT_FLOOR_M)  # down
    if not mask & px4.IGNORE_VELOCITY:
        for name in ("vx", "vy", "vz"):
            _check(name, _wire(msg, name), -SETPOINT_SPEED_RANGE_M_S, SETPOINT_SPEED_RANGE_M_S)
    angles = (("yaw", px4.IGNORE_YAW, SETPOINT_YAW_RANGE),
              ("yaw_rate", px4.IGNORE_YAW_RATE, SETPOINT_YAW_RATE_RANGE))  # fmt: skip
    for name, bit, bound in angles:
        value = _wire(msg, name)
        if not mask & bit and not math.isnan(value):
            _check(name, value, -bound, bound)


def limit_velocity(velocity: np.ndarray, limits: SetpointLimits) -> np.ndarray:
    """``velocity`` (ENU) cut to the horizontal and vertical limits, keeping its direction."""
    v = np.array(velocity, np.float64)
    horizontal = math.hypot(v[0], v[1])
    if horizontal > limits.xy_vel:
        v[:2] *= limits.xy_vel / horizontal
    v[2] = min(max(v[2], -limits.z_vel_down), limits.z_vel_up)
    return v


def slew(
    previous: np.ndarray, desired: np.ndarray, limits: SetpointLimits, dt: float
) -> np.ndarray:
    """The velocity a step of ``dt`` from ``previous`` towards ``desired`` (acceleration limits)."""
    change = np.asarray(desired, np.float64) - previous
    horizontal = math.hypot(change[0], change[1])
    step = limits.xy_acc * dt
    if horizontal > step:
        change[:2] *= step / horizontal
    change[2] = min(max(change[2], -limits.z_acc_down * dt), limits.z_acc_up * dt)
    return previous + change


def _approach(gap: np.ndarray, acc: float, dt: float) -> np.ndarray:
    """The velocity that closes ``gap`` in one step, or from which braking at ``acc`` stops there.

    The braking speed is that of steps of ``dt``: slowing by ``acc * dt`` a step from ``v`` covers
    ``v^2 / (2 acc) + v dt / 2``, so ``v = -h + sqrt(h^2 + 2 acc d)`` with ``h = acc dt / 2`` (the
    continuous ``sqrt(2 acc d)`` asks for more than the acceleration limit gives, and overshoots).
    """
    distance = float(np.linalg.norm(gap))
    if distance == 0.0:
        return np.zeros_like(gap)
    h = 0.5 * acc * dt
    return gap / distance * min(distance / dt, math.sqrt(h * h + 2.0 * acc * distance) - h)


def approach_velocity(
    gap: np.ndarray, feed_forward: np.ndarray, limits: SetpointLimits, dt: float
) -> np.ndarray:
    """The reference velocity towards a position ``gap`` away (ENU), within the limits.

    The feed-forward carries the reference along with a moving setpoint; what it leaves of the
    gap after one step is closed (or approached, braking in time) on top of it.
    """
    v = np.array(feed_forward, np.float64)
    residual = np.asarray(gap, np.float64) - v * dt
    v[:2] += _approach(residual[:2], limits.xy_acc, dt)
    v[2:] += _approach(residual[2:], min(limits.z_acc_up, limits.z_acc_down), dt)
    return limit_velocity(v, limits)


def crash_reason(previous: Any, state: Any, crash_speed_m_s: float = CRASH_SPEED_M_S) -> str:
    """Why the step from ``previous`` to ``state`` (host snapshots, ENU) is a crash, or ""."""
    leaves = (state.position, state.velocity, state.quaternion, state.angular_velocity,
              state.rotor_state)  # fmt: skip
    if not all(np.all(np.isfinite(np.asarray(x))) for x in leaves):
        return "non-finite state"
    x, y, z = (float(c) for c in state.position)
    if max(abs(x), abs(y)) > WORLD_XY_M or z > WORLD_CEILING_M:
        return f"left the world at ({x:.0f}, {y:.0f}, {z:.0f}) m"
    speed = float(np.linalg.norm(previous.velocity))
    if z <= 0.0 < float(previous.position[2]) and speed > crash_speed_m_s:
        return f"hit the floor at {speed:.1f} m/s"
    return ""


def world_clip(position: np.ndarray) -> np.ndarray:
    """``position`` put inside the world and on its floor (where a crashed vehicle lies)."""
    p = np.nan_to_num(np.asarray(position, np.float64), nan=0.0, posinf=0.0, neginf=0.0)
    return np.array([np.clip(p[0], -WORLD_XY_M, WORLD_XY_M), np.clip(p[1], -WORLD_XY_M, WORLD_XY_M),
                     0.0])  # fmt: skip
