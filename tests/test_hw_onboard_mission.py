"""The whole onboard runtime flies an instruction against the simulated vehicle over MAVLink.

Simulated camera -> oracle grounding (the paper's noise model) -> supervisor -> EGO-Planner on the
depth-fused map -> tracking bridge -> MavlinkBridge -> ``jaxfly sitl``'s vehicle, all on loopback.
The vehicle is flown by the geometric test controller (the policy is not under test here).
"""

import numpy as np
import pytest

pytest.importorskip("jaxfly.planner.replan", reason="needs the planner package")
pytest.importorskip("jaxfly.planner.bridge", reason="needs the planner package")

from jaxfly.dynamics import get_preset  # noqa: E402
from jaxfly.grounding.backends import make_backend  # noqa: E402
from jaxfly.grounding.camera import camera_extrinsic  # noqa: E402
from jaxfly.grounding.supervisor import SupervisorConfig  # noqa: E402
from jaxfly.hw.mavlink import MavlinkBridge  # noqa: E402
from jaxfly.hw.onboard.camera import SimCamera, default_scene  # noqa: E402
from jaxfly.hw.onboard.runlog import RunLog, read_log  # noqa: E402
from jaxfly.hw.onboard.runtime import OnboardRuntime, RuntimeConfig  # noqa: E402
from jaxfly.hw.onboard.stages import GroundingConfig, GroundingStage  # noqa: E402
from jaxfly.hw.sitl.vehicle import SitlConfig, SitlVehicle  # noqa: E402
from tests.onboard_fixtures import geometric_controller  # noqa: E402

SUCCESS_RADIUS_M = 0.2  # the paper's goal-reaching criterion (Table I: within 0.2 m)


@pytest.mark.slow
def test_mission_reaches_the_referent_and_lands(tmp_path) -> None:  # noqa: ANN001
    bridge = MavlinkBridge("udpin:127.0.0.1:0")
    target = ("127.0.0.1", bridge.endpoint.transport.local_address[1])
    vehicle = SitlVehicle(SitlConfig(target=target, bind=("127.0.0.1", 0)),
                          geometric_controller(get_preset("x500")))  # fmt: skip
    vehicle.start()
    bridge.start()
    log = RunLog(tmp_path / "run.jsonl")

    def pose() -> tuple[np.ndarray, np.ndarray]:
        tele = bridge.telemetry()
        return tele.position, tele.quaternion

    camera = SimCamera(pose, seed=0)
    grounding = GroundingStage(make_backend("oracle"), GroundingConfig(standoff_m=0.6, seed=0))
    runtime = OnboardRuntime(
        RuntimeConfig(grounding_hz=5.0, mission_timeout_s=90.0),
        bridge, camera, grounding, SupervisorConfig(bounds_m=(3.5, 3.5, 1.0)), log,
        camera_extrinsic(),
    )  # fmt: skip
    try:
        outcome = runtime.run()
    finally:
        bridge.close()
        vehicle.stop()
        log.close()
    records = read_log(tmp_path / "run.jsonl")
    assert outcome.status == "done", (outcome, [r for r in records if r["stage"] == "runtime"])
    assert outcome.goal_error_m < SUCCESS_RADIUS_M
    # The goal the supervisor published is the stand-off point in front of the bin.
    bin_ = default_scene().objects[0]
    assert np.hypot(outcome.goal[0] - bin_.x, outcome.goal[1] - bin_.y) > bin_.radius + 0.3
    # Never closer to the bin's axis than its radius plus a margin, anywhere on the flight.
    flown = np.array([r["vehicle"] for r in records if r["stage"] == "setpoint"])
    clearance = np.hypot(flown[:, 0] - bin_.x, flown[:, 1] - bin_.y) - bin_.radius
    assert clearance.min() > 0.2
    assert not vehicle.commander.armed  # landed and disarmed
    stages = {r["stage"] for r in records}
    assert {"camera", "grounding", "supervisor", "planner", "setpoint", "runtime"} <= stages
