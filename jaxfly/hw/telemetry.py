"""Vehicle telemetry in jaxfly's frames: PX4's messages decoded into ENU/FLU; the setpoint type.

Pure functions from a pymavlink message (and the previous snapshot) to the next snapshot; the
bridge's receive thread applies them. Every field carries the monotonic time it was received, so the
failsafe can judge staleness without trusting the vehicle's clock.
"""

from __future__ import annotations

import math
from typing import Any, NamedTuple

import numpy as np

from jaxfly.dynamics import Setpoint
from jaxfly.hw import frames, px4

MAV_AUTOPILOT_INVALID = 8
MAV_TYPE_GCS = 6
MAV_TYPE_ONBOARD_CONTROLLER = 18
LANDED_STATES = {0: "UNDEFINED", 1: "ON_GROUND", 2: "IN_AIR", 3: "TAKEOFF", 4: "LANDING"}
NEVER = -math.inf


def make_setpoint(position: Any, velocity: Any = (0.0, 0.0, 0.0), yaw: float = 0.0) -> Setpoint:
    """A validated :class:`Setpoint` (fail closed: non-finite values never reach the link).

    Raises:
        ValueError: For a wrong shape or a NaN/inf anywhere.
    """
    p = np.asarray(position, dtype=np.float64).reshape(-1)
    v = np.asarray(velocity, dtype=np.float64).reshape(-1)
    if p.shape != (3,) or v.shape != (3,):
        raise ValueError(
            f"setpoint position and velocity must be 3-vectors, got {p.shape}, {v.shape}"
        )
    if not (np.all(np.isfinite(p)) and np.all(np.isfinite(v)) and math.isfinite(yaw)):
        raise ValueError(f"setpoint must be finite, got p={p}, v={v}, yaw={yaw}")
    return Setpoint(position=p, velocity=v, acceleration=np.zeros(3), yaw=float(yaw))


class Telemetry(NamedTuple):
    """The latest vehicle state, ENU/FLU, with receive times (``time.monotonic``).

    Attributes:
        position: Position [m] (ENU).
        velocity: Velocity [m/s] (ENU).
        quaternion: Attitude (w, x, y, z), FLU body to ENU world.
        angular_velocity: Body rates [rad/s] (FLU).
        position_time: When position/velocity last arrived (LOCAL_POSITION_NED or ODOMETRY).
        attitude_time: When the attitude last arrived (ATTITUDE_QUATERNION or ODOMETRY).
        mode: PX4 custom mode from the vehicle's HEARTBEAT.
        armed: Armed flag from the HEARTBEAT.
        heartbeat_time: When the vehicle's HEARTBEAT last arrived.
        landed_state: EXTENDED_SYS_STATE landed state name.
        message_time: When any accepted message from the vehicle last arrived.
    """

    position: np.ndarray = np.zeros(3)
    velocity: np.ndarray = np.zeros(3)
    quaternion: np.ndarray = np.array([1.0, 0.0, 0.0, 0.0])
    angular_velocity: np.ndarray = np.zeros(3)
    position_time: float = NEVER
    attitude_time: float = NEVER
    mode: px4.Px4Mode = px4.Px4Mode(0, 0)
    armed: bool = False
    heartbeat_time: float = NEVER
    landed_state: str = "UNDEFINED"
    message_time: float = NEVER

    @property
    def mode_name(self) -> str:
        """The PX4 mode name (e.g. ``OFFBOARD``, ``AUTO.LOITER``)."""
        return px4.mode_name(self.mode)

    @property
    def yaw(self) -> float:
        """Heading [rad], ENU."""
        return float(frames.yaw_of_quaternion(self.quaternion))


def is_vehicle_heartbeat(msg: Any) -> bool:
    """True for a HEARTBEAT from an autopilot (not a GCS or another companion)."""
    return (
        msg.get_type() == "HEARTBEAT"
        and msg.autopilot != MAV_AUTOPILOT_INVALID
        and msg.type not in (MAV_TYPE_GCS, MAV_TYPE_ONBOARD_CONTROLLER)
    )


def _finite(*values: float) -> bool:
    return all(math.isfinite(v) for v in values)


def apply_message(tele: Telemetry, msg: Any, now: float) -> Telemetry:
    """The snapshot after one accepted message from the vehicle.

    Non-finite fields (PX4 sends NaN for unknown values) leave the previous value in place and do
    not refresh its time, so unknown data ages into the failsafe instead of being trusted.
    """
    kind = msg.get_type()
    tele = tele._replace(message_time=now)
    if kind == "HEARTBEAT":
        if not is_vehicle_heartbeat(msg):
            return tele
        return tele._replace(
            mode=px4.decode_custom_mode(msg.custom_mode),
            armed=bool(msg.base_mode & px4.MAV_MODE_FLAG_SAFETY_ARMED),
            heartbeat_time=now,
        )
    if kind == "LOCAL_POSITION_NED":
        if not _finite(msg.x, msg.y, msg.z, msg.vx, msg.vy, msg.vz):
            return tele
        return tele._replace(
            position=frames.ned_to_enu([msg.x, msg.y, msg.z]),
            velocity=frames.ned_to_enu([msg.vx, msg.vy, msg.vz]),
            position_time=now,
        )
    if kind == "ATTITUDE_QUATERNION":
        q = [msg.q1, msg.q2, msg.q3, msg.q4]
        rates = [msg.rollspeed, msg.pitchspeed, msg.yawspeed]
        if not _finite(*q, *rates) or np.linalg.norm(q) < 0.5:
            return tele
        return tele._replace(
            quaternion=frames.quaternion_ned_frd_to_enu_flu(q),
            angular_velocity=frames.frd_to_flu(rates),
            attitude_time=now,
        )
    if kind == "ODOMETRY":
        return _apply_odometry(tele, msg, now)
    if kind == "EXTENDED_SYS_STATE":
        return tele._replace(landed_state=LANDED_STATES.get(msg.landed_state, "UNDEFINED"))
    return tele


def _apply_odometry(tele: Telemetry, msg: Any, now: float) -> Telemetry:
    # Only the NED-local / FRD-body pair PX4 publishes is understood; anything else is ignored
    # rather than guessed at.
    if msg.frame_id != px4.MAV_FRAME_LOCAL_NED or msg.child_frame_id != px4.MAV_FRAME_BODY_FRD:
        return tele
    pos, vel = [msg.x, msg.y, msg.z], [msg.vx, msg.vy, msg.vz]
    q, rates = list(msg.q), [msg.rollspeed, msg.pitchspeed, msg.yawspeed]
    if _finite(*pos, *vel):
        # ODOMETRY velocity is in the child (body FRD) frame; rotate it into the world.
        if _finite(*q) and np.linalg.norm(q) > 0.5:
            q_enu = frames.quaternion_ned_frd_to_enu_flu(q)
            r_enu = _rotation(q_enu)
            tele = tele._replace(
                position=frames.ned_to_enu(pos),
                velocity=r_enu @ frames.frd_to_flu(vel),
                position_time=now,
            )
    if _finite(*q, *rates) and np.linalg.norm(q) > 0.5:
        tele = tele._replace(
            quaternion=frames.quaternion_ned_frd_to_enu_flu(q),
            angular_velocity=frames.frd_to_flu(rates),
            attitude_time=now,
        )
    return tele


def _rotation(q: np.ndarray) -> np.ndarray:
    w, x, y, z = q
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def rotation_matrix(q: Any) -> np.ndarray:
    """Body-to-world rotation matrix of a (w, x, y, z) quaternion (numpy)."""
    return _rotation(frames.canonical_quaternion(q))
