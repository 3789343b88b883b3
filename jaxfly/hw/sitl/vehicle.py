"""``jaxfly sitl``'s vehicle: the PX4 MAVLink subset offboard clients use, over jaxfly's physics.

Like PX4 SITL, the vehicle sends to a target address (default ``127.0.0.1:14540``, where clients
listen with ``udpin:0.0.0.0:14540``) and answers whoever talks back. One thread runs everything in
real time: receive and handle MAVLink, step the physics every 10 ms (one jitted call per step:
controller + dynamics + ground), run the commander's timers, stream telemetry.

Spoken: HEARTBEAT (MAV_AUTOPILOT_PX4, PX4 custom modes), COMMAND_LONG/COMMAND_INT -> COMMAND_ACK
(DO_SET_MODE, COMPONENT_ARM_DISARM with arming checks, NAV_TAKEOFF, NAV_LAND,
SET_MESSAGE_INTERVAL, REQUEST_MESSAGE, REQUEST_AUTOPILOT_CAPABILITIES),
SET_POSITION_TARGET_LOCAL_NED, the offboard-loss failsafe, LOCAL_POSITION_NED,
ATTITUDE_QUATERNION, ATTITUDE, ODOMETRY, GLOBAL_POSITION_INT, HOME_POSITION, SYS_STATUS,
EXTENDED_SYS_STATE, AUTOPILOT_VERSION, STATUSTEXT, PARAM_REQUEST_LIST/READ, PARAM_SET ->
PARAM_VALUE; ODOMETRY / VISION_POSITION_ESTIMATE in (the external pose is recorded and counted; the
simulated estimator is perfect).

No datagram ends the process: malformed input is counted and dropped by the endpoint, a message
that cannot be handled is counted in :attr:`SitlVehicle.rejected` (with its reason in
:attr:`SitlVehicle.rejections`), setpoints are checked and limited as :mod:`.limits` says, and a
simulated crash (leaving the world, hitting the floor at speed, a non-finite state) is a state of
the vehicle: disarmed, on the floor, ``MAV_STATE_EMERGENCY`` in the heartbeat and a critical
STATUSTEXT, until MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN (param1 = 1) puts it back at its start.
"""

from __future__ import annotations

import collections
import dataclasses
import math
import threading
import time
from typing import Any

import jax
import numpy as np

from jaxfly.dynamics import get_preset, hover_state
from jaxfly.hw import frames, px4
from jaxfly.hw.endpoint import MavEndpoint
from jaxfly.hw.link import Address, UdpTransport
from jaxfly.hw.sitl import commander as cmdr
from jaxfly.hw.sitl import limits, offboard, params
from jaxfly.hw.sitl.physics import Controller, Reference, make_stepper
from jaxfly.hw.sitl.telemetry_out import TelemetryStreams

MAV_CMD_HANDLERS = (
    px4.MAV_CMD_DO_SET_MODE,
    px4.MAV_CMD_COMPONENT_ARM_DISARM,
    px4.MAV_CMD_NAV_TAKEOFF,
    px4.MAV_CMD_NAV_LAND,
    px4.MAV_CMD_SET_MESSAGE_INTERVAL,
    px4.MAV_CMD_REQUEST_MESSAGE,
    px4.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES,
)
MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN = 246
SEVERITY_CRITICAL = 2
STATUSTEXT_MIN_INTERVAL_S = 1.0  # one STATUSTEXT a second per kind of rejection, not a flood
MAX_REJECTION_REASONS = 256


@dataclasses.dataclass(frozen=True)
class SitlConfig:
    """Settings of the simulated vehicle.

    Attributes:
        target: Where to send (PX4 SITL's offboard link: 127.0.0.1:14540).
        bind: Local UDP address; port 0 picks an ephemeral one.
        system_id: MAVLink system id (PX4 MAV_SYS_ID).
        component_id: MAVLink component id (1 = autopilot).
        airframe: Preset name (``jaxfly.dynamics.PRESETS``).
        dt: Physics and control step [s] (RAPTOR's native 10 ms).
        max_catchup_steps: Most steps run in one loop pass to catch up after a stall; beyond it
            simulated time slips (counted as overruns) rather than bursting.
        initial_position: Start position (ENU), on the floor by default.
        crash_speed_m_s: Touching the floor faster than this is a crash.
    """

    target: Address = ("127.0.0.1", 14540)
    bind: Address = ("0.0.0.0", 0)
    system_id: int = 1
    component_id: int = 1
    airframe: str = "x500"
    dt: float = 0.01
    max_catchup_steps: int = 5
    initial_position: tuple[float, float, float] = (0.0, 0.0, 0.0)
    crash_speed_m_s: float = limits.CRASH_SPEED_M_S


class SitlVehicle:
    """A MAVLink vehicle over jaxfly dynamics (see the module docstring)."""

    def __init__(self, config: SitlConfig, controller: Controller) -> None:
        """Builds the vehicle and binds its socket (traffic starts with :meth:`run`)."""
        self.config = config
        self.controller = controller
        self.airframe = get_preset(config.airframe)
        self.endpoint = MavEndpoint(
            UdpTransport(config.bind, default_peer=config.target),
            config.system_id,
            config.component_id,
        )
        self._advance = make_stepper(controller.init_carry, controller.step, config.dt, 1)
        self._place(np.asarray(config.initial_position, np.float64))
        self._warm_up()
        self.params = params.defaults()
        self.params["MAV_SYS_ID"] = config.system_id
        self.commander = cmdr.Commander()
        self._offboard_sp: offboard.OffboardSetpoint | None = None
        self._tracked = offboard.Tracked(np.zeros(3), np.zeros(3), 0.0)
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._t0 = time.monotonic()
        self.sim_time = 0.0
        self.steps = 0
        self.overruns = 0
        self.external_pose: tuple[float, Any] | None = None
        self.external_poses = 0
        self.unsupported = 0
        self.peer_heartbeats = 0
        self.rejected = 0
        self.rejections: collections.Counter[str] = collections.Counter()
        self.crashes: list[str] = []
        self.statustext: collections.deque[str] = collections.deque(maxlen=1000)  # newest
        self._last_note: dict[str, float] = {}
        self.streams = TelemetryStreams(self)

    def _place(self, position: np.ndarray) -> None:
        """Puts the vehicle at rest, level and unpowered at ``position`` (start, reboot, crash)."""
        self.state = hover_state(self.airframe, np.asarray(position, np.float32))
        self.state = self.state.replace(rotor_state=self.state.rotor_state * 0.0)
        self.carry = self.controller.init_carry(self.controller.params, self.airframe, self.state)
        self._snapshot = jax.device_get(self.state)

    def _warm_up(self) -> None:
        # Compile (or fetch from jit's cache) before any traffic: a first compile inside the
        # real-time loop would stall telemetry long enough to look like a lost link.
        reference = Reference(np.zeros(3, np.float32), np.zeros(3, np.float32), np.float32(0.0))
        out = self._advance(
            self.airframe,
            self.controller.params,
            self.carry,
            self.state,
            reference,
            np.bool_(False),
        )
        jax.block_until_ready(out)

    # ---- lifecycle -------------------------------------------------------------------------

    @property
    def local_address(self) -> Address:
        """The bound UDP address (the real port when an ephemeral one was asked for)."""
        return self.endpoint.transport.local_address

    def start(self) -> SitlVehicle:
        """Runs the vehicle loop in a background thread."""
        self._thread = threading.Thread(target=self.run, name="jaxfly-sitl", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        """Stops the loop and closes the socket."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
        self.endpoint.close()

    def __enter__(self) -> SitlVehicle:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def run(self, duration: float | None = None) -> None:
        """The real-time loop; returns after ``duration`` s (None: until :meth:`stop`)."""
        dt = self.config.dt
        start = time.monotonic()
        self._t0 = start
        steps_at_start = self.steps
        while not self._stop.is_set():
            now = time.monotonic()
            if duration is not None and now - start >= duration:
                break
            for msg in self.endpoint.poll(0.0):
                self._handle(msg, now)
            due = int((now - start) / dt) - (self.steps - steps_at_start)
            if due > self.config.max_catchup_steps:
                self.overruns += due - self.config.max_catchup_steps
                steps_at_start -= due - self.config.max_catchup_steps  # let sim time slip
                due = self.config.max_catchup_steps
            for _ in range(max(due, 0)):
                self._physics_step(now)
            self.streams.send_due(now)
            next_step = start + (self.steps - steps_at_start + 1) * dt
            wait = min(next_step - time.monotonic(), 0.005)
            if wait > 0:
                for msg in self.endpoint.poll(wait):
                    self._handle(msg, time.monotonic())

    # ---- physics ---------------------------------------------------------------------------

    def kinematics(self) -> cmdr.Kinematics:
        """The commander's view of the vehicle (from the last physics step)."""
        s = self._snapshot
        position = np.asarray(s.position, np.float64)
        landed = position[2] <= 0.01 and float(np.linalg.norm(s.velocity)) < 0.3
        return cmdr.Kinematics(position, float(frames.yaw_of_quaternion(s.quaternion)), landed)

    def _physics_step(self, now: float) -> None:
        kin = self.kinematics()
        cp = params.commander_params(self.params)
        self.commander, notes = cmdr.tick(self.commander, cp, kin, now)
        for note in notes:
            self.send_statustext(note)
        active = offboard.controller_active(self.commander, kin.landed)
        if self._offboard_sp is not None and active and self.commander.mode == cmdr.OFFBOARD:
            sp_limits = params.setpoint_limits(self.params)
            self._tracked = offboard.track(self._tracked, self._offboard_sp, sp_limits,
                                           self.config.dt)  # fmt: skip
        else:
            # Not flying offboard: the reference waits where the vehicle is, moving as it moves,
            # so that engaging never steps it.
            velocity = np.asarray(self._snapshot.velocity, np.float64)
            self._tracked = offboard.Tracked(kin.position, velocity, kin.yaw)
        position, velocity, yaw = offboard.mode_reference(self.commander, cp, self._tracked, now)
        reference = Reference(
            np.asarray(position, np.float32), np.asarray(velocity, np.float32), np.float32(yaw)
        )
        previous = self._snapshot
        self.carry, self.state, _ = self._advance(
            self.airframe, self.controller.params, self.carry, self.state, reference,
            np.bool_(active),
        )  # fmt: skip
        self._snapshot = jax.device_get(self.state)
        self.steps += 1
        self.sim_time = self.steps * self.config.dt
        reason = limits.crash_reason(previous, self._snapshot, self.config.crash_speed_m_s)
        if reason:
            self._crash(reason, previous, now)

    def _crash(self, reason: str, previous: Any, now: float) -> None:
        """A simulated crash: disarmed, at rest on the floor where it came down, and reported."""
        self.crashes.append(reason)
        self._place(limits.world_clip(previous.position))
        self._offboard_sp = None
        kin = self.kinematics()
        self.commander = cmdr.crash(self.commander, reason, kin, now)
        self.send_statustext(f"Crash: {reason}", severity=SEVERITY_CRITICAL)
        self.streams.send_heartbeat()

    # ---- receive ---------------------------------------------------------------------------

    def _handle(self, msg: Any, now: float) -> None:
        try:
            self._dispatch(msg, now)
        except Exception as err:  # noqa: BLE001 - no message may end the vehicle's loop
            # A well-formed message with values we cannot use: refuse it, never crash.
            self._reject(msg.get_type(), f"{type(err).__name__}: {err}", now)

    def _reject(self, kind: str, why: str, now: float) -> None:
        """Counts a refused message with its reason; says so at most once a second per reason."""
        self.rejected += 1
        key = f"{kind}: {why}"[:120]
        if key not in self.rejections and len(self.rejections) >= MAX_REJECTION_REASONS:
            key = f"{kind}: other reasons"  # bounded memory under a flood of distinct values
        self.rejections[key] += 1
        topic = f"{kind}:{why.split(' ', 1)[0]}"
        if now - self._last_note.get(topic, -math.inf) >= STATUSTEXT_MIN_INTERVAL_S:
            self._last_note[topic] = now
            self.send_statustext(f"rejected {key}"[:50])

    def _dispatch(self, msg: Any, now: float) -> None:
        kind = msg.get_type()
        if kind == "HEARTBEAT":
            self.peer_heartbeats += 1
        elif kind in ("COMMAND_LONG", "COMMAND_INT"):
            self._handle_command(msg, now)
        elif kind == "SET_POSITION_TARGET_LOCAL_NED":
            self._handle_setpoint(msg, now)
        elif kind in ("PARAM_REQUEST_LIST", "PARAM_REQUEST_READ", "PARAM_SET"):
            names, note = params.answer(self.params, msg)
            if note:
                self.send_statustext(note)
            for name in names:
                fields = params.param_value_fields(self.params, name)
                self.endpoint.send(self.endpoint.encode("param_value", *fields))
        elif kind in ("ODOMETRY", "VISION_POSITION_ESTIMATE"):
            self.external_pose = (now, msg)
            self.external_poses += 1
        elif kind in ("SET_ATTITUDE_TARGET", "SET_POSITION_TARGET_GLOBAL_INT"):
            self.unsupported += 1

    def _handle_setpoint(self, msg: Any, now: float) -> None:
        kin = self.kinematics()
        try:
            setpoint = offboard.decode_setpoint(msg, kin.yaw)
        except limits.SetpointRejected as err:
            # Never flown, and no proof of life either: a stream of bad setpoints is no stream.
            self._reject("setpoint", str(err), now)
            return
        if setpoint is None:
            self.unsupported += 1
            return
        fresh_stream = now - self.commander.last_setpoint > cmdr.PROOF_OF_LIFE_S
        if fresh_stream or self._offboard_sp is None:
            # A new stream starts from where the vehicle is, moving as it moves.
            velocity = np.asarray(self._snapshot.velocity, np.float64)
            self._tracked = offboard.Tracked(kin.position, velocity, kin.yaw)
        self._offboard_sp = setpoint
        self.commander = cmdr.on_setpoint(self.commander, now)

    def _command_args(self, msg: Any) -> tuple[float, ...]:
        # Unused parameters are NaN by convention (MAVSDK sends them); read them as 0.
        if msg.get_type() == "COMMAND_INT":
            raw = (msg.param1, msg.param2, msg.param3, msg.param4, msg.x, msg.y, msg.z)
        else:
            raw = (msg.param1, msg.param2, msg.param3, msg.param4, msg.param5, msg.param6,
                   msg.param7)  # fmt: skip
        return tuple(float(v) if math.isfinite(v) else 0.0 for v in raw)

    def _handle_command(self, msg: Any, now: float) -> None:
        p = self._command_args(msg)
        command = int(msg.command)
        kin = self.kinematics()
        cp = params.commander_params(self.params)
        result, reason = cmdr.RESULT_UNSUPPORTED, ""
        if command == px4.MAV_CMD_DO_SET_MODE:
            if int(p[0]) & px4.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
                mode = px4.Px4Mode(int(p[1]), int(p[2]) if int(p[1]) == px4.MAIN_AUTO else 0)
                self.commander, result, reason = cmdr.request_mode(
                    self.commander, cp, mode, kin, now
                )
            else:
                result, reason = cmdr.RESULT_DENIED, "DO_SET_MODE needs a custom mode"
        elif command == px4.MAV_CMD_COMPONENT_ARM_DISARM:
            force = int(round(p[1])) == px4.ARM_FORCE_MAGIC
            self.commander, result, reason = cmdr.request_arm(
                self.commander, cp, p[0] > 0.5, force, kin, now
            )
        elif command == px4.MAV_CMD_NAV_TAKEOFF:
            self.commander, result, reason = cmdr.request_mode(
                self.commander, cp, cmdr.TAKEOFF, kin, now
            )
        elif command == px4.MAV_CMD_NAV_LAND:
            self.commander, result, reason = cmdr.request_mode(
                self.commander, cp, cmdr.LAND, kin, now
            )
        elif command == MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN:
            result, reason = self._reboot(int(p[0]), kin, now)
        elif command in MAV_CMD_HANDLERS:
            result = self.streams.handle_command(command, p, now)
        if reason:
            self.send_statustext(reason)
        ack = self.endpoint.encode(
            "command_ack", command, result, 0, 0, msg.get_srcSystem(), msg.get_srcComponent()
        )
        self.endpoint.send(ack)
        if command == px4.MAV_CMD_DO_SET_MODE or command == px4.MAV_CMD_COMPONENT_ARM_DISARM:
            self.streams.send_heartbeat()  # report the new state at once, as PX4 does

    def _reboot(self, action: int, kin: cmdr.Kinematics, now: float) -> tuple[int, str]:
        """PREFLIGHT_REBOOT_SHUTDOWN param1 = 1: back at the start, disarmed, crash cleared."""
        if action != 1:
            return cmdr.RESULT_UNSUPPORTED, ""
        if self.commander.armed:
            return cmdr.RESULT_DENIED, "Reboot denied: vehicle armed"
        self._place(np.asarray(self.config.initial_position, np.float64))
        self._offboard_sp = None
        self.commander = cmdr.enter_mode(cmdr.Commander(), cmdr.HOLD, self.kinematics(), now)
        return cmdr.RESULT_ACCEPTED, ""

    # ---- send ------------------------------------------------------------------------------

    def send_statustext(self, text: str, severity: int = 6) -> None:
        """Sends a STATUSTEXT (and keeps it in :attr:`statustext`); never raises."""
        self.statustext.append(text)
        try:
            msg = self.endpoint.encode("statustext", severity, text.encode()[:50])
            self.endpoint.send(msg)
        except ValueError:  # it is the report of a fault: it must not become one
            self.streams.pack_failures += 1

    def time_boot_ms(self) -> int:
        """Milliseconds since the loop started."""
        return int((time.monotonic() - self._t0) * 1000.0) & 0xFFFFFFFF

    @property
    def reference(self) -> offboard.Tracked:
        """The offboard reference the controller tracks in OFFBOARD (ENU, within PX4's limits)."""
        return self._tracked

    @property
    def snapshot(self) -> Any:
        """The latest physics state on the host (numpy leaves)."""
        return self._snapshot

    def landed(self) -> bool:
        """The landed flag the commander uses."""
        return self.kinematics().landed

    def custom_mode(self) -> int:
        """HEARTBEAT custom_mode of the current mode."""
        return px4.encode_custom_mode(self.commander.mode)
