"""``jaxfly sitl`` as users run it: a subprocess flown by RAPTOR, the default controller.

The bridge does the whole offboard handshake against the CLI vehicle and flies RAPTOR to a setpoint
within the required 0.1 m. The tolerance is RAPTOR's own hover accuracy on the x500: about 2 cm
here, without integrators, as on PX4's ``mc_raptor``.
"""

import subprocess
import sys
import time

import numpy as np

from jaxfly.hw.mavlink import MavlinkBridge
from jaxfly.hw.telemetry import make_setpoint
from tests.onboard_fixtures import wait_until

TRACK_TOL_M = 0.1


def test_cli_sitl_with_raptor_flies_the_offboard_handshake() -> None:
    bridge = MavlinkBridge("udpin:127.0.0.1:0").start()
    port = bridge.endpoint.transport.local_address[1]
    cmd = [sys.executable, "-m", "jaxfly", "sitl", "--udp", f"127.0.0.1:{port}",
           "--bind", "127.0.0.1:0", "--duration", "90"]  # fmt: skip
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        bridge.wait_vehicle(timeout=60.0)  # jax import, checkpoint, compile
        assert bridge.telemetry().mode_name == "AUTO.LOITER"
        bridge.start_offboard()
        bridge.arm()
        target = np.array([0.5, -0.3, 1.2])
        bridge.set_setpoint(make_setpoint(target, yaw=0.4))
        assert wait_until(
            lambda: np.linalg.norm(bridge.telemetry().position - target) < TRACK_TOL_M, 15.0
        ), f"RAPTOR ended at {bridge.telemetry().position}, target {target}"
        # Hovering, not passing through: still within the radius a second later.
        time.sleep(1.0)
        assert np.linalg.norm(bridge.telemetry().position - target) < TRACK_TOL_M
        bridge.land()
        assert wait_until(lambda: not bridge.telemetry().armed, 15.0)
        assert bridge.failsafe_state.events == ()
    finally:
        bridge.close()
        proc.terminate()
        out, _ = proc.communicate(timeout=20)
    assert "flown by raptor" in out
