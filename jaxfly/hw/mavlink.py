"""The MAVLink bridge to PX4: heartbeats, setpoint stream, commands, telemetry, failsafe.

Usage (the whole offboard handshake; all values ENU, the bridge converts at the link)::

    with MavlinkBridge("udpin:0.0.0.0:14540") as bridge:
        bridge.wait_vehicle(timeout=10)
        bridge.start_offboard()              # streams a hold setpoint >= 1 s, then OFFBOARD
        bridge.arm()
        bridge.set_setpoint(make_setpoint([0, 0, 1.5]))
        ...
        bridge.land()

Two threads: the receive thread decodes telemetry and command acks; the transmit thread sends the
1 Hz heartbeat and, once streaming, ``SET_POSITION_TARGET_LOCAL_NED`` at ``setpoint_hz`` (type mask
2496: position + velocity feed-forward + yaw, ``MAV_FRAME_LOCAL_NED``), and steps the failsafe at
the same rate. Commands (``COMMAND_LONG``) block the caller until ``COMMAND_ACK``, retried on
timeout. Everything fails closed: no telemetry -> no stream and no OFFBOARD switch; a lost link,
lost odometry or :meth:`MavlinkBridge.abort` -> hold at the last position, then PX4's AUTO.LAND.
"""

from __future__ import annotations

import collections
import math
import threading
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from jaxfly.dynamics import Setpoint
from jaxfly.hw import failsafe, frames, px4
from jaxfly.hw.bridge_config import BridgeEvent, MavlinkConfig
from jaxfly.hw.commands import CommandChannel, CommandError, mode_params
from jaxfly.hw.endpoint import LinkCounters, MavEndpoint
from jaxfly.hw.link import open_transport, parse_url
from jaxfly.hw.pose_out import encode_external_pose
from jaxfly.hw.telemetry import (
    MAV_AUTOPILOT_INVALID,
    MAV_TYPE_ONBOARD_CONTROLLER,
    Telemetry,
    apply_message,
    is_vehicle_heartbeat,
    make_setpoint,
)

MAV_STATE_ACTIVE = 4
__all__ = ["MavlinkConfig", "BridgeEvent", "CommandError", "MavlinkBridge"]


class MavlinkBridge:
    """A companion-side MAVLink link to a PX4 flight controller (see the module docstring)."""

    def __init__(
        self,
        url: str,
        config: MavlinkConfig | None = None,
        on_event: Callable[[BridgeEvent], None] | None = None,
    ) -> None:
        """Opens the link (no traffic until :meth:`start`, which ``with`` calls).

        Args:
            url: Connection string (``udpin:HOST:PORT``, ``udpout:HOST:PORT``, serial).
            config: Settings (default: :class:`MavlinkConfig`).
            on_event: Called (from the bridge threads) with every :class:`BridgeEvent`. If it
                raises, the error is counted in :attr:`callback_errors` (the last one kept in
                :attr:`last_callback_error`) and the bridge goes on: a caller's logging (a full
                disk) must never stop the heartbeat and setpoint stream.
        """
        config = MavlinkConfig() if config is None else config
        self.config = config
        systems = None if config.vehicle_system is None else [config.vehicle_system]
        self.endpoint = MavEndpoint(
            open_transport(parse_url(url)),
            config.source_system,
            config.source_component,
            accept_systems=systems,
            pin_first_peer=True,
            peer_timeout_s=max(1.0, 3.0 * config.failsafe.link_timeout_s),
        )
        self._on_event = on_event
        self.callback_errors = 0
        self.last_callback_error = ""
        self._lock = threading.Lock()
        self.commands = CommandChannel(
            self.endpoint,
            lambda: (self._target_system or 0, config.vehicle_component),
            config.command_timeout_s,
            config.command_retries,
        )
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self._t0 = time.monotonic()
        self._tele = Telemetry()
        self._target_system = config.vehicle_system
        self._setpoint: Setpoint | None = None
        self._setpoint_time = -math.inf
        self._streaming = False
        self._stream_since = math.inf
        self._engaged = False
        self._abort_reason = ""
        self._fs = failsafe.FailsafeState()
        self._link_up = False
        self._land_sent_at = -math.inf
        self.events: list[BridgeEvent] = []
        self.setpoints_sent = 0
        # Monotonic send times of the last setpoints (stream rate and jitter diagnostics).
        self.setpoint_times: collections.deque[float] = collections.deque(maxlen=65536)

    # ---- lifecycle -------------------------------------------------------------------------

    def start(self) -> MavlinkBridge:
        """Starts the receive and transmit threads."""
        if self._threads:
            return self
        for target, name in ((self._rx_loop, "mavlink-rx"), (self._tx_loop, "mavlink-tx")):
            thread = threading.Thread(target=target, name=name, daemon=True)
            thread.start()
            self._threads.append(thread)
        return self

    def close(self) -> None:
        """Stops the threads and closes the link (does not land: call :meth:`land` first)."""
        self._stop.set()
        for thread in self._threads:
            thread.join(timeout=2.0)
        self._threads.clear()
        self.endpoint.close()

    def __enter__(self) -> MavlinkBridge:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ---- state -----------------------------------------------------------------------------

    def telemetry(self) -> Telemetry:
        """The latest telemetry snapshot (ENU/FLU)."""
        with self._lock:
            return self._tele

    @property
    def counters(self) -> LinkCounters:
        """Link counters (garbage, wrong system ids, truncated frames, ...)."""
        return self.endpoint.counters

    @property
    def failsafe_state(self) -> failsafe.FailsafeState:
        """The failsafe state (phase, reason, hold point)."""
        with self._lock:
            return self._fs

    def link_alive(self) -> bool:
        """True while messages from the vehicle arrive within the link timeout."""
        age = time.monotonic() - self.telemetry().message_time
        return age <= self.config.failsafe.link_timeout_s

    def _event(self, kind: str, detail: str = "") -> None:
        event = BridgeEvent(time.monotonic(), kind, detail)
        self.events.append(event)
        if self._on_event is not None:
            try:
                self._on_event(event)
            except Exception as err:  # noqa: BLE001 - the stream outranks the caller's callback
                self.callback_errors += 1
                self.last_callback_error = f"{type(err).__name__}: {err}"

    # ---- receive ---------------------------------------------------------------------------

    def _rx_loop(self) -> None:
        while not self._stop.is_set():
            for msg in self.endpoint.poll(0.02):
                self._handle(msg, time.monotonic())

    def _handle(self, msg: Any, now: float) -> None:
        if self._target_system is None and is_vehicle_heartbeat(msg):
            self._target_system = msg.get_srcSystem()
            self.endpoint.set_accept_systems([self._target_system])
            self._event("vehicle", f"system {self._target_system}")
        if self._target_system is None:
            return
        with self._lock:
            before = self._tele
            self._tele = apply_message(self._tele, msg, now)
        if msg.get_type() == "COMMAND_ACK":
            self.commands.on_ack(msg, now)
        if msg.get_type() == "HEARTBEAT" and is_vehicle_heartbeat(msg):
            if before.mode != self._tele.mode or before.armed != self._tele.armed:
                self._event("vehicle_state", f"{self._tele.mode_name} armed={self._tele.armed}")

    # ---- transmit --------------------------------------------------------------------------

    def _tx_loop(self) -> None:
        period = 1.0 / self.config.setpoint_hz
        heartbeat_period = 1.0 / self.config.heartbeat_hz
        next_tick = next_heartbeat = time.monotonic()
        while not self._stop.is_set():
            now = time.monotonic()
            if now >= next_heartbeat:
                self._send_heartbeat()
                next_heartbeat += heartbeat_period
            self._watch_link(now)
            self._step_failsafe(now)
            self._send_setpoint(now)
            next_tick += period
            if next_tick < now:  # overrun (a stall): skip ahead instead of bursting
                next_tick = now + period
            self._stop.wait(max(0.0, next_tick - time.monotonic()))

    def _send_heartbeat(self) -> None:
        msg = self.endpoint.encode(
            "heartbeat", MAV_TYPE_ONBOARD_CONTROLLER, MAV_AUTOPILOT_INVALID, 0, 0, MAV_STATE_ACTIVE
        )
        self.endpoint.send(msg)

    def _watch_link(self, now: float) -> None:
        alive = now - self.telemetry().message_time <= self.config.failsafe.link_timeout_s
        if alive != self._link_up:
            self._link_up = alive
            age = now - self.telemetry().message_time
            self._event(
                "link_restored" if alive else "link_lost", f"{age:.3f} s since last message"
            )

    def _step_failsafe(self, now: float) -> None:
        tele = self.telemetry()
        inputs = failsafe.FailsafeInputs(
            now=now,
            link_age_s=now - tele.message_time,
            odometry_age_s=now - tele.position_time,
            heartbeat_age_s=now - tele.heartbeat_time,
            abort_reason=self._abort_reason,
            engaged=self._engaged,
            position_enu=tele.position,
        )
        with self._lock:
            before = self._fs
            self._fs = failsafe.failsafe_step(self.config.failsafe, self._fs, inputs)
            after = self._fs
        if after.phase != before.phase:
            self._event(f"failsafe_{after.phase.name.lower()}", after.reason)
        if after.phase == failsafe.Phase.LAND:
            self._command_land(now, tele)

    def _command_land(self, now: float, tele: Telemetry) -> None:
        # Fire-and-forget from the transmit thread (it must not block on acks): repeat every
        # 0.5 s until the heartbeat shows the landing mode (or the vehicle is already disarmed).
        if tele.mode == px4.MODES[px4.LAND] or not tele.armed or now - self._land_sent_at < 0.5:
            return
        self._land_sent_at = now
        self.commands.send(px4.MAV_CMD_DO_SET_MODE, mode_params(px4.LAND))

    def current_setpoint(self, now: float | None = None) -> Setpoint | None:
        """The setpoint the stream sends now: upstream, stale-held, failsafe hold, or None."""
        now = time.monotonic() if now is None else now
        with self._lock:
            fs, setpoint, set_time = self._fs, self._setpoint, self._setpoint_time
        if fs.phase == failsafe.Phase.LAND:
            return None
        if fs.phase == failsafe.Phase.HOLD:
            yaw = setpoint.yaw if setpoint is not None else self.telemetry().yaw
            return make_setpoint(fs.hold_position, (0.0, 0.0, 0.0), yaw)
        if setpoint is not None and now - set_time > self.config.setpoint_stale_s:
            return setpoint.replace(velocity=np.zeros(3))
        return setpoint

    def _send_setpoint(self, now: float) -> None:
        if not self._streaming:
            return
        setpoint = self.current_setpoint(now)
        if setpoint is None:
            return
        x, y, z = frames.enu_to_ned(setpoint.position)
        vx, vy, vz = frames.enu_to_ned(setpoint.velocity)
        yaw = float(frames.yaw_enu_to_ned(setpoint.yaw))
        msg = self.endpoint.encode(
            "set_position_target_local_ned",
            self._time_boot_ms(),
            self._target_system or 0,
            self.config.vehicle_component,
            px4.MAV_FRAME_LOCAL_NED,
            px4.TYPE_MASK_POS_VEL_YAW,
            x, y, z, vx, vy, vz, 0.0, 0.0, 0.0, yaw, 0.0,
        )  # fmt: skip
        if self.endpoint.send(msg):
            self.setpoints_sent += 1
            self.setpoint_times.append(time.monotonic())

    def _time_boot_ms(self) -> int:
        return int((time.monotonic() - self._t0) * 1000.0) & 0xFFFFFFFF

    # ---- setpoints -------------------------------------------------------------------------

    def set_setpoint(self, setpoint: Setpoint) -> None:
        """Sets the tracking reference the stream sends (ENU).

        Raises:
            ValueError: If it is outside the geofence (then the previous one stays).
        """
        setpoint = make_setpoint(setpoint.position, setpoint.velocity, setpoint.yaw)
        cfg = self.config
        if cfg.geofence_min is not None and cfg.geofence_max is not None:
            lo, hi = np.asarray(cfg.geofence_min), np.asarray(cfg.geofence_max)
            if np.any(setpoint.position < lo) or np.any(setpoint.position > hi):
                raise ValueError(f"setpoint {setpoint.position} outside the geofence {lo}..{hi}")
        with self._lock:
            self._setpoint = setpoint
            self._setpoint_time = time.monotonic()

    def send_external_pose(
        self,
        position: Any,
        quaternion: Any,
        velocity: Any | None = None,
        angular_velocity: Any | None = None,
        message: str = "odometry",
        frame_id: int = px4.MAV_FRAME_LOCAL_FRD,
    ) -> None:
        """Sends an external pose to PX4's EKF2, from ENU/FLU values (:mod:`jaxfly.hw.pose_out`).

        Raises:
            ValueError: For non-finite pose values or an unknown message.
        """
        msg = encode_external_pose(
            self.endpoint, position, quaternion, velocity, angular_velocity, message, frame_id
        )
        self.endpoint.send(msg)

    def abort(self, reason: str) -> None:
        """Supervisor/operator abort: hold at the current position, then land."""
        self._abort_reason = reason or "abort"

    # ---- commands --------------------------------------------------------------------------

    def command(self, command: int, *params: float) -> int:
        """Sends ``COMMAND_LONG`` and waits for its ``COMMAND_ACK``, retrying on timeouts.

        Returns:
            The ``MAV_RESULT`` (0 = accepted).

        Raises:
            CommandError: If no ack came after all retries.
        """
        return self.commands.command(command, *params)

    def _wait_for(self, predicate: Callable[[Telemetry], bool], what: str) -> None:
        deadline = time.monotonic() + self.config.mode_timeout_s
        while time.monotonic() < deadline:
            if predicate(self.telemetry()):
                return
            time.sleep(0.01)
        raise CommandError(f"timed out waiting for {what} (now {self.telemetry().mode_name})")

    def set_mode(self, name: str) -> None:
        """Switches PX4's mode (``MAV_CMD_DO_SET_MODE`` with the custom mode) and waits for it.

        Raises:
            CommandError: If refused, not acknowledged, or the heartbeat never shows it.
        """
        target = px4.mode_from_name(name)
        self.commands.require_accepted(px4.MAV_CMD_DO_SET_MODE, *mode_params(name))
        self._wait_for(lambda t: t.mode == target, f"mode {px4.mode_name(target)}")
        self._event("mode", px4.mode_name(target))

    def arm(self) -> None:
        """Arms (``MAV_CMD_COMPONENT_ARM_DISARM``) and waits for the heartbeat to show it."""
        self.commands.require_accepted(px4.MAV_CMD_COMPONENT_ARM_DISARM, 1.0)
        self._wait_for(lambda t: t.armed, "armed")

    def disarm(self, force: bool = False) -> None:
        """Disarms; ``force`` bypasses PX4's landed check (kills the motors in the air)."""
        magic = float(px4.ARM_FORCE_MAGIC) if force else 0.0
        self.commands.require_accepted(px4.MAV_CMD_COMPONENT_ARM_DISARM, 0.0, magic)
        self._wait_for(lambda t: not t.armed, "disarmed")

    def wait_vehicle(self, timeout: float = 10.0) -> Telemetry:
        """Waits for the vehicle's heartbeat and position telemetry.

        Raises:
            CommandError: If either has not arrived within ``timeout`` s.
        """
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            tele = self.telemetry()
            if tele.heartbeat_time > -math.inf and tele.position_time > -math.inf:
                return tele
            time.sleep(0.01)
        raise CommandError(f"no vehicle heartbeat and position on the link within {timeout} s")

    def start_offboard(self) -> None:
        """Streams setpoints for ``warmup_s``, then switches to OFFBOARD.

        Without a setpoint the stream holds the current pose. Refuses without fresh odometry (fail
        closed).

        Raises:
            CommandError: On stale odometry, a refused switch, or no confirmation.
        """
        tele = self.telemetry()
        age = time.monotonic() - tele.position_time
        if age > self.config.failsafe.odometry_timeout_s:
            raise CommandError(f"no fresh odometry ({age:.2f} s old): not switching to OFFBOARD")
        with self._lock:
            if self._setpoint is None:
                self._setpoint = make_setpoint(tele.position, (0.0, 0.0, 0.0), tele.yaw)
                self._setpoint_time = time.monotonic()
        if not self._streaming:
            self._stream_since = time.monotonic()
            self._streaming = True
            self._event("stream", f"{self.config.setpoint_hz:g} Hz")
        wait = self._stream_since + self.config.warmup_s - time.monotonic()
        if wait > 0:
            time.sleep(wait)
        self.set_mode("OFFBOARD")
        self._engaged = True

    def land(self) -> None:
        """Commands PX4's AUTO.LAND and stops the setpoint stream."""
        self.set_mode(px4.LAND)
        self._streaming = False
        self._engaged = False
