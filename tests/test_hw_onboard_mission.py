"""The whole onboard stack as users run it: ``jaxfly onboard`` against ``sitl``, two processes.

Simulated camera -> oracle grounding (the paper's noise model) -> supervisor -> EGO-Planner on the
depth-fused map -> tracking bridge -> MavlinkBridge ==UDP==> the sitl vehicle flown by RAPTOR.
Two processes, as onboard: the flight controller does not share the companion's interpreter.
"""

import json
import socket
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from jaxfly.hw.onboard.camera import default_scene
from jaxfly.hw.onboard.runlog import read_log

SUCCESS_RADIUS_M = 0.2  # the paper's goal-reaching criterion


def _free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


@pytest.mark.slow
def test_onboard_cli_flies_the_instruction_against_sitl(tmp_path: Path) -> None:
    """Take-off, consensus, plan, track, done within 0.2 m, clear of the bin, landed."""
    port = _free_udp_port()
    sitl = subprocess.Popen(
        [sys.executable, "-m", "jaxfly", "sitl", "--udp", f"127.0.0.1:{port}",
         "--bind", "127.0.0.1:0", "--duration", "540"],
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
    )  # fmt: skip
    try:
        onboard = subprocess.run(
            [sys.executable, "-m", "jaxfly", "onboard", "--mavlink", f"udpin:127.0.0.1:{port}",
             "--camera", "sim", "--grounder", "oracle", "--grounding-hz", "5",
             "--timeout", "60", "--log-dir", str(tmp_path), "--seed", "0"],
            capture_output=True, text=True, timeout=480,  # the planner compiles for minutes
        )  # fmt: skip
    finally:
        sitl.terminate()
        sitl.wait(timeout=20)
    summary = json.loads(onboard.stdout.strip().splitlines()[-1])
    records = read_log(summary["log"])
    runtime = [r for r in records if r["stage"] in ("runtime", "planner")]
    assert summary["status"] == "done", (summary, runtime, onboard.stderr[-2000:])
    assert onboard.returncode == 0
    assert summary["goal_error_m"] < SUCCESS_RADIUS_M
    bin_x, bin_y, bin_r = np.asarray(default_scene().cylinders[0, :3], np.float64)
    # The published goal is the stand-off point in front of the bin, and the flight kept clear.
    assert np.hypot(summary["goal"][0] - bin_x, summary["goal"][1] - bin_y) > bin_r + 0.3
    flown = np.array([r["vehicle"] for r in records if r["stage"] == "setpoint"])
    assert (np.hypot(flown[:, 0] - bin_x, flown[:, 1] - bin_y) - bin_r).min() > 0.2
    end = records[-1]
    assert end["kind"] == "end" and end["armed"] is False  # landed and disarmed
    stages = {r["stage"] for r in records}
    assert {"camera", "grounding", "supervisor", "planner", "setpoint", "bridge"} <= stages
