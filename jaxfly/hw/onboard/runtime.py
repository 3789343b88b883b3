"""The onboard runtime: camera -> grounding -> supervisor -> planner -> bridge -> flight controller.

Threads:

- **perception** (camera rate): reads a frame, pairs it with the vehicle pose, and fuses its depth
  into the planner's map. It keeps the newest frame for grounding.
- **grounding** (``grounding_hz``, off the control thread, since a VLM query takes about a second):
  grounds the newest frame and steps the supervisor with the result. A published goal is handed to
  the control loop.
- **control** (the caller's thread, 100 Hz): one planner tick (replan FSM plus tracking bridge)
  from odometry. Its setpoint goes to the :class:`~jaxfly.hw.mavlink.MavlinkBridge`, and the
  planner's reports (done, rejected, failed) go back to the supervisor.

Mission: take off to ``takeoff_altitude_m`` above the start, centre the supervisor's operating box
on the hover position, then fly to the goal the supervisor publishes (and to its refinements, when
a new consensus moves it). On ``done`` it holds and lands.

It fails closed. A supervisor abort, a camera silent for ``camera_timeout_s``, a bridge failsafe,
the mission timeout, Ctrl-C and an exception in any stage (a driver error, a bad value, a bug) all
end in hold, then land, through the bridge's failsafe; the run then reports the exception (status
``error``, its traceback in the run log) rather than dropping the link with the vehicle in the
air. Every stage writes to the run log.
"""

from __future__ import annotations

import dataclasses
import threading
import time
import traceback
from collections.abc import Callable
from typing import Any

import numpy as np

from jaxfly.hw import failsafe
from jaxfly.hw.mavlink import MavlinkBridge
from jaxfly.hw.onboard.camera import Frame, FrameRecorder
from jaxfly.hw.onboard.grounding_stage import GroundingStage
from jaxfly.hw.onboard.planner_stage import PlannerStage
from jaxfly.hw.onboard.runlog import RunLog
from jaxfly.hw.telemetry import make_setpoint
from jaxfly.planner import Report
from jaxfly.stack.supervisor import PUBLISH, Abort, PlannerReport, init_supervisor, supervisor_step
from jaxfly.stack.supervisor_codes import code_name
from jaxfly.world.camera import make_camera_pose


@dataclasses.dataclass(frozen=True)
class RuntimeConfig:
    """Mission settings.

    Attributes:
        takeoff_altitude_m: Hover height above the start before grounding begins.
        grounding_hz: Grounding query rate (the paper: 0.5 Hz with the 2B VLM).
        camera_hz: Frame (and map fusion) rate.
        camera_timeout_s: No frame for this long while flying: abort.
        mission_timeout_s: Give up (hold, land) after this long.
        takeoff_timeout_s: Bound on reaching the take-off height.
        land_timeout_s: Bound on waiting for the landing to finish.
        max_speed_m_s: Per-axis speed limit of the planned trajectories.
    """

    takeoff_altitude_m: float = 1.0
    grounding_hz: float = 2.0
    camera_hz: float = 5.0
    camera_timeout_s: float = 3.0
    mission_timeout_s: float = 90.0
    takeoff_timeout_s: float = 20.0
    land_timeout_s: float = 30.0
    max_speed_m_s: float = 1.0


@dataclasses.dataclass
class Outcome:
    """How a run ended."""

    status: str = "running"  # done, aborted, timeout, interrupted, error
    reason: str = ""
    goal: tuple[float, float, float] | None = None
    final_position: tuple[float, float, float] | None = None
    goal_error_m: float | None = None


class OnboardRuntime:
    """Joins the stages (see the module docstring)."""

    def __init__(self, config: RuntimeConfig, bridge: MavlinkBridge, camera: Any,
                 grounding: GroundingStage, supervisor_config: Any, log: RunLog,
                 extrinsic: tuple[np.ndarray, np.ndarray],
                 recorder: FrameRecorder | None = None) -> None:  # fmt: skip
        self.config, self.bridge, self.camera = config, bridge, camera
        self.grounding, self.supervisor_config, self.log = grounding, supervisor_config, log
        self.extrinsic, self.recorder = extrinsic, recorder
        self.outcome = Outcome()
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self._frame: tuple[Frame, np.ndarray, np.ndarray] | None = None
        self._frame_time = time.monotonic()
        self._pending_goal: tuple[float, float, float] | None = None
        self._supervisor: Any = None
        self.planner: PlannerStage | None = None

    # ---- helpers ---------------------------------------------------------------------------

    def _pose(self) -> tuple[np.ndarray, np.ndarray]:
        tele = self.bridge.telemetry()
        return tele.position.copy(), tele.quaternion.copy()

    def _supervise(self, event: Any) -> Any:
        with self._lock:
            self._supervisor, record = supervisor_step(self.supervisor_config, self._supervisor,
                                                       event)  # fmt: skip
            if record.action == PUBLISH:
                self._pending_goal = record.goal
        entry = record.to_dict()
        self.log.record("supervisor", entry["action"], **entry)
        return record

    def _fault(self, stage: str, err: BaseException) -> None:
        """An exception in ``stage``: logged with its traceback, then the mission aborts."""
        reason = f"{stage}: {type(err).__name__}: {err}"
        if self.outcome.status == "running":
            self.outcome.status, self.outcome.reason = "error", reason
        trace = "".join(traceback.format_exception(err))
        self.log.record("runtime", "error", stage=stage, reason=reason, traceback=trace)
        self.abort(reason)

    def _guarded(self, loop: Callable[[], None], stage: str) -> Callable[[], None]:
        """``loop`` for a thread: an exception aborts the mission at once (not after a timeout)."""

        def run() -> None:
            try:
                loop()
            except Exception as err:  # noqa: BLE001 - any fault in a stage: hold, then land
                self._fault(stage, err)

        return run

    def abort(self, reason: str) -> None:
        """Ends the mission: supervisor abort, then the bridge holds and lands."""
        if self.outcome.status == "running":
            self.outcome.status, self.outcome.reason = "aborted", reason
        if self._supervisor is not None:
            self._supervise(Abort(time.monotonic(), reason))
        self.bridge.abort(reason)
        self.log.record("runtime", "abort", reason=reason)
        self._stop.set()

    # ---- threads ---------------------------------------------------------------------------

    def _perception_loop(self) -> None:
        period = 1.0 / self.config.camera_hz
        while not self._stop.is_set():
            t0 = time.monotonic()
            frame = self.camera.read()
            if frame is not None:
                self._frame_time = time.monotonic()  # the camera is alive, however slow fusion is
                position, quaternion = self._pose()
                t_fuse = time.perf_counter()
                self.planner.fuse(frame, make_camera_pose(position, quaternion, *self.extrinsic))
                fuse_ms = (time.perf_counter() - t_fuse) * 1e3
                with self._lock:
                    self._frame = (frame, position, quaternion)
                valid = float(np.mean(np.isfinite(frame.depth)))
                self.log.record("camera", "frame", frame_t=frame.t, fuse_ms=round(fuse_ms, 2),
                                position=position, valid_depth=valid)  # fmt: skip
                self.log.image("camera/rgb", frame.rgb)
                if self.recorder is not None:
                    self.recorder.write(frame)
            self._stop.wait(max(0.0, period - (time.monotonic() - t0)))

    def _grounding_loop(self) -> None:
        period = 1.0 / self.config.grounding_hz
        while not self._stop.is_set():
            t0 = time.monotonic()
            with self._lock:
                latest = self._frame
            if latest is not None:
                frame, position, quaternion = latest
                pose = make_camera_pose(position, quaternion, *self.extrinsic)
                result, raw = self.grounding.query(frame, pose)
                self.log.record("grounding", raw.stage, **raw.to_dict(),
                                standoff_goal=result.goal)  # fmt: skip
                self._supervise(result)
            self._stop.wait(max(0.0, period - (time.monotonic() - t0)))

    # ---- mission ---------------------------------------------------------------------------

    def _prepare(self) -> None:
        """Waits for the vehicle, then compiles every jitted stage on the ground (see warm_up)."""
        self.bridge.wait_vehicle(timeout=10.0)
        position, quaternion = self._pose()
        self.planner = PlannerStage(
            position, self.bridge.telemetry().yaw, max_vel=self.config.max_speed_m_s
        )
        frame = self.camera.read()
        if frame is None:
            raise RuntimeError("the camera delivered no frame before take-off")
        seconds = self.planner.warm_up(frame, *self.extrinsic)
        t0 = time.perf_counter()
        self.grounding.query(frame, make_camera_pose(position, quaternion, *self.extrinsic))
        self.grounding.queries = 0
        self.log.record("runtime", "compiled", planner_s=round(seconds, 2),
                        grounding_s=round(time.perf_counter() - t0, 2))  # fmt: skip

    def _take_off(self) -> np.ndarray:
        bridge, cfg = self.bridge, self.config
        start = bridge.telemetry()
        target = start.position + np.array([0.0, 0.0, cfg.takeoff_altitude_m])
        bridge.set_setpoint(make_setpoint(start.position, yaw=start.yaw))
        bridge.start_offboard()
        bridge.arm()
        bridge.set_setpoint(make_setpoint(target, yaw=start.yaw))
        self.log.record("runtime", "takeoff", target=target)
        deadline = time.monotonic() + cfg.takeoff_timeout_s
        while time.monotonic() < deadline and not self._stop.is_set():
            if np.linalg.norm(bridge.telemetry().position - target) < 0.15:
                return bridge.telemetry().position.copy()
            time.sleep(0.05)
        raise TimeoutError(f"take-off did not reach {target} within {cfg.takeoff_timeout_s} s")

    def run(self) -> Outcome:
        """Flies the mission; returns how it ended (the vehicle is landed or landing).

        Whatever happens after the vehicle is armed (Ctrl-C included), the run ends in the
        bridge's hold-then-land or a commanded landing, never by dropping the link.
        """
        threads: list[threading.Thread] = []
        try:
            self._prepare()
            hover = self._take_off()
            self._start_mission(hover, threads)
        except KeyboardInterrupt:
            self.outcome.status, self.outcome.reason = "interrupted", "Ctrl-C"
            self.abort("operator interrupt (Ctrl-C)")
        except (TimeoutError, RuntimeError) as err:  # CommandError is a RuntimeError
            self.abort(f"{type(err).__name__}: {err}")
        except Exception as err:  # noqa: BLE001 - a bad value or a bug: land before reporting it
            self._fault("control", err)
        finally:
            self._stop.set()
            for thread in threads:
                thread.join(timeout=10.0)
        return self._finish()

    def _start_mission(self, hover: np.ndarray, threads: list[threading.Thread]) -> None:
        self._supervisor = init_supervisor(tuple(float(x) for x in hover))
        self.planner.reset(hover, self.bridge.telemetry().yaw)
        self._frame_time = time.monotonic()
        loops = ((self._perception_loop, "perception"), (self._grounding_loop, "grounding"))
        threads += [
            threading.Thread(target=self._guarded(f, n), name=n, daemon=True) for f, n in loops
        ]
        for thread in threads:
            thread.start()
        self._control_loop()

    def _control_loop(self) -> None:
        cfg, planner = self.config, self.planner
        period = 1.0 / planner.rate_hz
        deadline = time.monotonic() + cfg.mission_timeout_s
        next_tick, ticks = time.monotonic(), 0
        while not self._stop.is_set():
            now = time.monotonic()
            if now > deadline:
                self.outcome.status = "timeout"
                self.outcome.reason = f"mission timeout ({cfg.mission_timeout_s} s)"
                self.abort(self.outcome.reason)
                return
            if now - self._frame_time > cfg.camera_timeout_s:
                self.abort(f"camera silent for {now - self._frame_time:.1f} s")
                return
            fs = self.bridge.failsafe_state
            if fs.phase != failsafe.Phase.NOMINAL:
                self.abort(f"bridge failsafe: {fs.reason}")
                return
            with self._lock:
                goal, self._pending_goal = self._pending_goal, None
            if goal is not None:
                self.outcome.goal = goal
                self.log.record("planner", "goal", goal=goal)
            tele = self.bridge.telemetry()
            out = planner.tick(
                tele.position, tele.velocity, None if goal is None else np.asarray(goal)
            )
            self.bridge.set_setpoint(make_setpoint(out.position, out.velocity, out.yaw))
            if ticks % 10 == 0 or out.planned:
                self.log.record("setpoint", "tick", position=out.position, velocity=out.velocity,
                                yaw=out.yaw, mode=out.mode, planned=out.planned,
                                status=out.status, vehicle=tele.position)  # fmt: skip
                self.log.points("world/vehicle", tele.position)
                self.log.points("world/setpoint", out.position)
            report = Report(out.report)
            if report != Report.NONE:
                self.log.record("planner", code_name(report))
                self._supervise(PlannerReport(time.monotonic(), report))
                if report == Report.DONE:
                    self.outcome.status = "done"
                    return
            ticks += 1
            next_tick += period
            if next_tick < time.monotonic():
                next_tick = time.monotonic()
            time.sleep(max(0.0, next_tick - time.monotonic()))

    def _finish(self) -> Outcome:
        """Lands (directly when done, through the failsafe otherwise) and records the outcome."""
        bridge = self.bridge
        if self.outcome.status == "done":
            time.sleep(1.0)  # settle over the goal before measuring
            position = bridge.telemetry().position
            self.outcome.final_position = tuple(float(x) for x in position)
            if self.outcome.goal is not None:
                self.outcome.goal_error_m = float(np.linalg.norm(position - self.outcome.goal))
            try:
                bridge.land()
            except Exception as err:  # noqa: BLE001 - any failure: let the failsafe land it
                bridge.abort(f"land command failed: {err}")
        deadline = time.monotonic() + self.config.land_timeout_s
        while time.monotonic() < deadline and bridge.telemetry().armed:
            time.sleep(0.1)
        self.log.record("runtime", "end", **dataclasses.asdict(self.outcome),
                        armed=bridge.telemetry().armed)  # fmt: skip
        return self.outcome
