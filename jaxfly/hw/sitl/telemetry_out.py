"""The simulated vehicle's outgoing telemetry: per-message rates, SET_MESSAGE_INTERVAL, requests.

Default rates follow PX4 SITL's onboard link (50 Hz position and attitude). All values are converted
from the simulation's ENU/FLU to NED/FRD here, through :mod:`jaxfly.hw.frames`. A changed interval
applies at once (the stream is due now), so a stream set back to its default after a long interval
does not stay silent for the rest of the old one. Integer fields are clipped to their wire ranges,
and a message that still cannot be packed is counted (``pack_failures``), never raised.
"""

from __future__ import annotations

import math
import time
from typing import TYPE_CHECKING

import numpy as np

from jaxfly.hw import frames, px4
from jaxfly.hw.sitl import commander as cmdr
from jaxfly.hw.telemetry import rotation_matrix

if TYPE_CHECKING:
    from jaxfly.hw.sitl.vehicle import SitlVehicle

MAV_TYPE_QUADROTOR = 2
MAV_AUTOPILOT_PX4 = 12
MAV_STATE_STANDBY = 3
MAV_STATE_ACTIVE = 4
MAV_STATE_EMERGENCY = 6
INT16, INT32 = (-(2**15), 2**15 - 1), (-(2**31), 2**31 - 1)
MAV_MODE_FLAG_STABILIZE_ENABLED = 16
MAV_MODE_FLAG_GUIDED_ENABLED = 8
MAV_MODE_FLAG_AUTO_ENABLED = 4
LANDED_ON_GROUND, LANDED_IN_AIR, LANDED_TAKEOFF, LANDED_LANDING = 1, 2, 3, 4
# Gyro, accel, mag, baro, GPS, rate/attitude/yaw/z/xy control, motors, AHRS, pre-arm check.
SENSORS_OK = 1 | 2 | 4 | 8 | 32 | 1024 | 2048 | 4096 | 8192 | 16384 | 32768 | 2097152 | 268435456
CAPABILITIES = (
    8192 | 16 | 128 | 8
)  # MAVLINK2, PARAM_ENCODE_BYTEWISE, SET_POSITION_TARGET_LOCAL_NED, COMMAND_INT
PX4_VERSION = (1 << 24) | (15 << 16) | (0 << 8) | 255  # v1.15.0, official release
HOME = (47.397742, 8.545594, 488.0)  # PX4 SITL's default home (lat, lon deg, alt m AMSL)
EARTH_RADIUS_M = 6_378_137.0
UNKNOWN_COVARIANCE = [math.nan] + [0.0] * 20  # MAVLink: NaN in the first element = unknown

# message id -> (name, default rate in Hz)
DEFAULT_RATES: dict[int, tuple[str, float]] = {
    0: ("HEARTBEAT", 1.0),
    1: ("SYS_STATUS", 1.0),
    30: ("ATTITUDE", 20.0),
    31: ("ATTITUDE_QUATERNION", 50.0),
    32: ("LOCAL_POSITION_NED", 50.0),
    33: ("GLOBAL_POSITION_INT", 10.0),
    242: ("HOME_POSITION", 0.5),
    245: ("EXTENDED_SYS_STATE", 5.0),
    331: ("ODOMETRY", 30.0),
}
AUTOPILOT_VERSION_ID = 148


def _int(value: float, bounds: tuple[int, int]) -> int:
    """``value`` as an integer field: rounded towards zero, clipped to the field's range."""
    if not math.isfinite(value):
        return 0
    return int(min(max(value, bounds[0]), bounds[1]))


class TelemetryStreams:
    """Schedules and encodes the vehicle's telemetry."""

    def __init__(self, vehicle: SitlVehicle) -> None:
        self.vehicle = vehicle
        self.intervals = {mid: 1.0 / hz for mid, (_, hz) in DEFAULT_RATES.items()}
        self.next_due = {mid: 0.0 for mid in DEFAULT_RATES}
        self.pack_failures = 0
        self.senders = {
            0: self.send_heartbeat,
            1: self._sys_status,
            30: self._attitude,
            31: self._attitude_quaternion,
            32: self._local_position,
            33: self._global_position,
            242: self._home_position,
            245: self._extended_sys_state,
            331: self._odometry,
            AUTOPILOT_VERSION_ID: self._autopilot_version,
        }

    def send_due(self, now: float) -> None:
        """Sends every stream whose interval has elapsed."""
        for mid, interval in self.intervals.items():
            if interval > 0 and now >= self.next_due[mid]:
                self._send_one(mid)
                # Keep the phase but never queue a burst after a stall.
                self.next_due[mid] = max(self.next_due[mid] + interval, now)

    def _send_one(self, mid: int) -> None:
        try:
            self.senders[mid]()
        except Exception:  # noqa: BLE001 - a value that does not fit: counted, streams go on
            self.pack_failures += 1

    def handle_command(self, command: int, p: tuple[float, ...], now: float) -> int:
        """SET_MESSAGE_INTERVAL, REQUEST_MESSAGE, REQUEST_AUTOPILOT_CAPABILITIES -> MAV_RESULT."""
        if command == px4.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES:
            self._send_one(AUTOPILOT_VERSION_ID)
            return cmdr.RESULT_ACCEPTED
        mid = int(p[0])
        if mid not in self.senders:
            return cmdr.RESULT_UNSUPPORTED
        if command == px4.MAV_CMD_REQUEST_MESSAGE:
            self._send_one(mid)
            return cmdr.RESULT_ACCEPTED
        if mid not in self.intervals:
            return cmdr.RESULT_DENIED
        us = p[1]
        if us == -1:
            self.intervals[mid] = 0.0  # disabled
        elif us == 0:
            self.intervals[mid] = 1.0 / DEFAULT_RATES[mid][1]
        elif us > 0:
            self.intervals[mid] = max(us * 1e-6, 0.005)  # at most 200 Hz
        else:
            return cmdr.RESULT_DENIED
        self.next_due[mid] = now  # the new interval applies at once, not after the old one
        return cmdr.RESULT_ACCEPTED

    # ---- encoders --------------------------------------------------------------------------

    def _send(self, name: str, *args: object) -> None:
        self.vehicle.endpoint.send(self.vehicle.endpoint.encode(name, *args))

    def send_heartbeat(self) -> None:
        """HEARTBEAT with PX4's autopilot id, base mode flags and custom mode."""
        c = self.vehicle.commander
        base = px4.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | MAV_MODE_FLAG_STABILIZE_ENABLED
        if c.mode in (cmdr.OFFBOARD, cmdr.HOLD, cmdr.LAND, cmdr.TAKEOFF):
            base |= MAV_MODE_FLAG_GUIDED_ENABLED
        if c.mode.main == px4.MAIN_AUTO:
            base |= MAV_MODE_FLAG_AUTO_ENABLED
        if c.armed:
            base |= px4.MAV_MODE_FLAG_SAFETY_ARMED
        status = MAV_STATE_ACTIVE if c.armed else MAV_STATE_STANDBY
        if c.crashed:
            status = MAV_STATE_EMERGENCY
        self._send(
            "heartbeat", MAV_TYPE_QUADROTOR, MAV_AUTOPILOT_PX4, base, self.vehicle.custom_mode(),
            status,
        )  # fmt: skip

    def _sys_status(self) -> None:
        self._send("sys_status", SENSORS_OK, SENSORS_OK, SENSORS_OK, 100, 16200, -1, 100,
                   0, 0, 0, 0, 0, 0)  # fmt: skip

    def _ned_state(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        s = self.vehicle.snapshot
        return (
            frames.enu_to_ned(s.position),
            frames.enu_to_ned(s.velocity),
            frames.quaternion_enu_flu_to_ned_frd(s.quaternion),
            frames.flu_to_frd(s.angular_velocity),
        )

    def _local_position(self) -> None:
        p, v, _, _ = self._ned_state()
        self._send("local_position_ned", self.vehicle.time_boot_ms(), *p, *v)

    def _attitude_quaternion(self) -> None:
        _, _, q, w = self._ned_state()
        self._send("attitude_quaternion", self.vehicle.time_boot_ms(), *q, *w)

    def _attitude(self) -> None:
        _, _, q, w = self._ned_state()
        self._send("attitude", self.vehicle.time_boot_ms(), *frames.quaternion_to_euler(q), *w)

    def _odometry(self) -> None:
        p, v, q, w = self._ned_state()
        v_body = rotation_matrix(q).T @ v  # ODOMETRY velocity is in the child (body FRD) frame
        self._send(
            "odometry", int(time.monotonic() * 1e6), px4.MAV_FRAME_LOCAL_NED,
            px4.MAV_FRAME_BODY_FRD, *p, q, *v_body, *w, UNKNOWN_COVARIANCE, UNKNOWN_COVARIANCE,
        )  # fmt: skip

    def _global_position(self) -> None:
        p, v, q, _ = self._ned_state()
        lat0, lon0, alt0 = HOME
        lat = lat0 + math.degrees(p[0] / EARTH_RADIUS_M)
        lon = lon0 + math.degrees(p[1] / (EARTH_RADIUS_M * math.cos(math.radians(lat0))))
        heading = float(frames.yaw_of_quaternion(q)) % (2 * math.pi)
        self._send(
            "global_position_int", self.vehicle.time_boot_ms(), _int(lat * 1e7, INT32),
            _int(lon * 1e7, INT32), _int((alt0 - p[2]) * 1000, INT32), _int(-p[2] * 1000, INT32),
            *(_int(x * 100, INT16) for x in v), _int(math.degrees(heading) * 100, INT32) % 36000,
        )  # fmt: skip

    def _home_position(self) -> None:
        lat0, lon0, alt0 = HOME
        self._send("home_position", int(lat0 * 1e7), int(lon0 * 1e7), int(alt0 * 1000),
                   0.0, 0.0, 0.0, [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0)  # fmt: skip

    def _extended_sys_state(self) -> None:
        c = self.vehicle.commander
        if not c.armed or self.vehicle.landed():
            state = LANDED_ON_GROUND
        elif c.mode == cmdr.LAND:
            state = LANDED_LANDING
        elif c.mode == cmdr.TAKEOFF:
            state = LANDED_TAKEOFF
        else:
            state = LANDED_IN_AIR
        self._send("extended_sys_state", 0, state)

    def _autopilot_version(self) -> None:
        self._send("autopilot_version", CAPABILITIES, PX4_VERSION, 0, 0, 0, [0] * 8, [0] * 8,
                   [0] * 8, 0, 0, self.vehicle.config.system_id)  # fmt: skip
