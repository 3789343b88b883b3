"""The onboard runtime lands on a fault in any stage, over loopback UDP, against ``jaxfly sitl``.

A stage that raises in flight (a camera driver error, a planner that returns a NaN setpoint) must
end like any other abort, in hold then land through the bridge's failsafe, and be reported; it
must never drop the link with the vehicle in the air. The planner and camera here are stand-ins
that raise on cue (the real stages compile for a minute on a CPU; what is tested is the runtime
around them); the bridge, the vehicle, the supervisor and the run log are the real ones.
"""

from __future__ import annotations

import json
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from jaxfly.dynamics import get_preset
from jaxfly.hw import failsafe
from jaxfly.hw.mavlink import MavlinkBridge, MavlinkConfig
from jaxfly.hw.onboard.planner_stage import TickOutput
from jaxfly.hw.onboard.runlog import RunLog
from jaxfly.hw.onboard.runtime import OnboardRuntime, RuntimeConfig
from jaxfly.hw.sitl.vehicle import SitlVehicle
from jaxfly.stack.supervisor import SupervisorConfig
from jaxfly.world.camera import camera_extrinsic
from tests.onboard_fixtures import geometric_controller, make_pair

DRIFT_TOL_M = 0.3  # how far the vehicle may wander from the hover point while it holds and lands


class HoverPlanner:
    """Holds the hover point; from tick ``nan_after`` on returns a NaN setpoint (a planner bug)."""

    rate_hz = 100.0

    def __init__(self, nan_after: int | None = None) -> None:
        self.nan_after = nan_after
        self.ticks = 0
        self.position = np.zeros(3)

    def reset(self, position: np.ndarray, yaw: float) -> None:
        """Hovers at ``position`` (the runtime calls it at the take-off point)."""
        self.position, self.ticks = np.array(position, np.float64), 0

    def fuse(self, *args: object) -> None:
        """No map: this camera delivers no frames."""

    def tick(self, position: np.ndarray, velocity: np.ndarray, goal: object) -> TickOutput:
        """One 100 Hz tick: the hover point, or NaN once ``nan_after`` ticks have passed."""
        self.ticks += 1
        bad = self.nan_after is not None and self.ticks > self.nan_after
        target = np.full(3, np.nan) if bad else self.position
        return TickOutput(target, np.zeros(3), 0.0, report=0, mode=0, planned=False, status=0)


class FailingCamera:
    """No frames; from read ``fail_after`` on, raises as a RealSense does when frames stop."""

    def __init__(self, fail_after: int | None = None) -> None:
        self.fail_after, self.reads = fail_after, 0

    def read(self) -> None:
        """No frame (None), or the driver's error once ``fail_after`` reads have passed."""
        self.reads += 1
        if self.fail_after is not None and self.reads > self.fail_after:
            raise RuntimeError("Frame didn't arrive within 5000")

    def close(self) -> None:
        """Nothing to release."""


@pytest.fixture
def pair() -> Iterator[tuple[MavlinkBridge, SitlVehicle]]:
    config = MavlinkConfig(failsafe=failsafe.FailsafeConfig(hold_s=0.5))
    bridge, vehicle, _ = make_pair(geometric_controller(get_preset("x500")), config)
    yield bridge, vehicle
    bridge.close()
    vehicle.stop()


def _fly(pair, tmp_path: Path, planner: HoverPlanner, camera: FailingCamera):  # noqa: ANN001, ANN202
    """Runs a mission with the stand-ins; returns the outcome, the hover point and the log."""
    bridge, _ = pair
    config = RuntimeConfig(takeoff_altitude_m=1.0, camera_timeout_s=30.0, mission_timeout_s=30.0,
                           land_timeout_s=15.0)  # fmt: skip
    log = RunLog(tmp_path / "run.jsonl")
    runtime = OnboardRuntime(config, bridge, camera, None, SupervisorConfig(), log,
                             camera_extrinsic())  # fmt: skip

    def prepare() -> None:  # what the real one does, less compiling the stages
        bridge.wait_vehicle(timeout=10.0)
        runtime.planner = planner

    runtime._prepare = prepare
    outcome = runtime.run()
    log.close()
    records = [json.loads(line) for line in (tmp_path / "run.jsonl").read_text().splitlines()]
    return outcome, planner.position, records


def _landed_where_it_held(pair, hover: np.ndarray) -> None:  # noqa: ANN001
    bridge, vehicle = pair
    assert not vehicle.commander.armed and vehicle.snapshot.position[2] < 0.05
    assert bridge.failsafe_state.phase == failsafe.Phase.LAND
    drift = np.linalg.norm(np.asarray(vehicle.snapshot.position)[:2] - hover[:2])
    assert drift < DRIFT_TOL_M, drift
    assert vehicle.rejected == 0 and vehicle.unsupported == 0  # no bad setpoint reached it


def test_a_nan_setpoint_from_the_planner_lands_and_is_reported(pair, tmp_path: Path) -> None:  # noqa: ANN001
    outcome, hover, records = _fly(pair, tmp_path, HoverPlanner(nan_after=50), FailingCamera())
    assert outcome.status == "error"
    assert outcome.reason.startswith("control: ValueError: setpoint must be finite")
    _landed_where_it_held(pair, hover)
    error = next(r for r in records if r["kind"] == "error")
    assert error["stage_"] == "control" and "make_setpoint" in error["traceback"]
    assert [r["kind"] for r in records if r["stage"] == "runtime"][-2:] == ["abort", "end"]


def test_a_camera_that_raises_in_flight_lands_at_once(pair, tmp_path: Path) -> None:  # noqa: ANN001
    # The camera timeout is 30 s here: the abort comes from the fault, not from the silence.
    camera = FailingCamera(fail_after=3)
    outcome, hover, records = _fly(pair, tmp_path, HoverPlanner(), camera)
    assert outcome.status == "error"
    assert outcome.reason == "perception: RuntimeError: Frame didn't arrive within 5000"
    _landed_where_it_held(pair, hover)
    error = next(r for r in records if r["kind"] == "error")
    takeoff = next(r for r in records if r["kind"] == "takeoff")
    assert error["t"] - takeoff["t"] < 10.0  # take-off, then three reads at 5 Hz
