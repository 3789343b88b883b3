"""The offboard handshake and the failsafes, over loopback UDP, against the simulated vehicle.

Every test gets its own bridge and vehicle on ephemeral ports (tests can run in parallel); every
wait is bounded in time. The vehicle is flown by the analytic geometric controller of
``onboard_fixtures`` so that these tests judge the protocol, not a policy.
"""

import math
import socket
import time
from collections.abc import Iterator

import numpy as np
import pytest
from pymavlink import mavutil
from pymavlink.dialects.v20 import common as mavlink

from jaxfly.dynamics import get_preset
from jaxfly.hw import failsafe, frames, px4
from jaxfly.hw.endpoint import new_parser
from jaxfly.hw.mavlink import CommandError, MavlinkBridge, MavlinkConfig
from jaxfly.hw.sitl.controllers import controller_from_policy, controller_names, get_controller
from jaxfly.hw.sitl.physics import Controller
from jaxfly.hw.sitl.vehicle import SitlConfig, SitlVehicle
from jaxfly.hw.telemetry import make_setpoint
from jaxfly.policy.registry import get_policy
from tests.onboard_fixtures import geometric_controller, make_pair, wait_until

TRACK_TOL_M = 0.1  # the acceptance radius


@pytest.fixture(scope="module")
def controller() -> Controller:
    return geometric_controller(get_preset("x500"))


@pytest.fixture
def pair(controller: Controller) -> Iterator[tuple[MavlinkBridge, SitlVehicle]]:
    bridge, vehicle, _ = make_pair(
        controller, MavlinkConfig(failsafe=failsafe.FailsafeConfig(hold_s=1.0))
    )
    yield bridge, vehicle
    bridge.close()
    vehicle.stop()


def fly_to(
    bridge: MavlinkBridge, target: list[float], yaw: float = 0.0, timeout: float = 30.0
) -> bool:
    # A wall-clock bound, generous: on a starved CPU (a loaded test run) the vehicle lets
    # simulated time slip, so a 5 s flight can take several times that in wall time.
    bridge.set_setpoint(make_setpoint(target, yaw=yaw))
    return wait_until(
        lambda: np.linalg.norm(bridge.telemetry().position - target) < TRACK_TOL_M, timeout
    )


def take_off(bridge: MavlinkBridge, altitude: float = 1.0) -> None:
    bridge.wait_vehicle(timeout=5.0)
    bridge.start_offboard()
    bridge.arm()
    assert fly_to(bridge, [0.0, 0.0, altitude])


def test_offboard_handshake_fly_and_land(pair: tuple[MavlinkBridge, SitlVehicle]) -> None:
    bridge, vehicle = pair
    tele = bridge.wait_vehicle(timeout=5.0)
    assert tele.mode_name == "AUTO.LOITER" and not tele.armed
    t_stream = time.monotonic()
    bridge.start_offboard()
    # The stream ran for the warm-up before the switch, and the switch is confirmed.
    assert vehicle.commander.mode_entered - vehicle.commander.stream_start >= 1.0
    assert bridge.telemetry().mode_name == "OFFBOARD"
    bridge.arm()
    assert bridge.telemetry().armed
    target = [1.0, -0.5, 1.2]
    assert fly_to(bridge, target, yaw=0.5)
    elapsed = time.monotonic() - t_stream
    assert bridge.setpoints_sent / elapsed >= 20.0  # >= 20 Hz stream
    assert 0.8 * elapsed - 1 <= vehicle.peer_heartbeats <= 1.2 * elapsed + 2  # ~1 Hz
    # Telemetry (NED on the wire) matches the simulator's own ENU state: frames end to end.
    assert wait_until(lambda: np.linalg.norm(bridge.telemetry().velocity) < 0.05, 5.0)
    truth = vehicle.snapshot
    np.testing.assert_allclose(bridge.telemetry().position, truth.position, atol=0.02)
    assert abs(frames.wrap_angle(bridge.telemetry().yaw - 0.5)) < 0.05
    bridge.land()
    assert wait_until(lambda: not bridge.telemetry().armed, 10.0)
    assert bridge.telemetry().position[2] < 0.05
    c = bridge.counters
    assert c.bad_data == c.truncated == c.wrong_system == 0


def test_offboard_refused_without_stream_and_arming_checks(
    pair: tuple[MavlinkBridge, SitlVehicle],
) -> None:
    bridge, vehicle = pair
    bridge.wait_vehicle(timeout=5.0)
    result = bridge.command(px4.MAV_CMD_DO_SET_MODE, 1.0, float(px4.MAIN_OFFBOARD), 0.0)
    assert px4.MAV_RESULT_NAMES[result] == "TEMPORARILY_REJECTED"
    with pytest.raises(CommandError, match="refused"):
        bridge.set_mode("POSCTL")  # needs RC
    with pytest.raises(CommandError, match="odometry"):
        vehicle.streams.intervals[32] = vehicle.streams.intervals[331] = 0.0  # no position out
        time.sleep(0.7)  # past the 0.5 s odometry timeout
        bridge.start_offboard()
    assert any("Offboard is currently not available" in t for t in vehicle.statustext)
    # Unused command parameters are NaN by convention (MAVSDK): read as 0, never a crash.
    nan = math.nan
    result = bridge.command(px4.MAV_CMD_COMPONENT_ARM_DISARM, 1.0, nan, nan, nan, nan, nan, nan)
    assert result == 0 and wait_until(lambda: vehicle.commander.armed, 1.0)
    assert vehicle.rejected == 0


def test_link_loss_vehicle_failsafe_and_bridge_report(controller: Controller) -> None:
    cfg = MavlinkConfig(failsafe=failsafe.FailsafeConfig(hold_s=1.0))
    bridge, vehicle, relay = make_pair(controller, cfg, relay=True)
    try:
        vehicle.params["COM_OF_LOSS_T"] = 0.5
        take_off(bridge, 1.0)
        t_cut = time.monotonic()
        relay.cut.set()
        assert wait_until(lambda: any(e.kind == "link_lost" for e in bridge.events), 2.0)
        lost = next(e for e in bridge.events if e.kind == "link_lost" and e.time >= t_cut)
        assert lost.time - t_cut <= 0.5
        # The failsafe follows at link_failsafe_s (1 s, PX4's COM_OF_LOSS_T), not at the report.
        assert wait_until(lambda: bridge.failsafe_state.phase == failsafe.Phase.HOLD, 1.5)
        # The vehicle's own offboard-loss failsafe: Hold, in the air, where it was.
        assert wait_until(lambda: vehicle.commander.failsafe != "", 2.0)
        assert vehicle.commander.mode == px4.MODES["AUTO.LOITER"]
        time.sleep(0.5)
        assert np.linalg.norm(vehicle.snapshot.position - [0, 0, 1.0]) < 0.2
        relay.cut.clear()
        # Link back: the bridge does not resume, it escalates to landing.
        assert wait_until(lambda: vehicle.commander.mode == px4.MODES["AUTO.LAND"], 5.0)
        assert bridge.failsafe_state.phase == failsafe.Phase.LAND
        assert any(e.kind == "link_restored" and e.time > t_cut for e in bridge.events)
    finally:
        bridge.close()
        vehicle.stop()
        relay.close()


def _command_ids(data: bytes) -> list[int]:
    msgs = new_parser().parse_buffer(data) or []
    return [m.command for m in msgs if m.get_type() == "COMMAND_LONG"]


def test_commands_are_retried_and_give_up_with_a_clear_error(controller: Controller) -> None:
    arm_attempts: list[int] = []

    def lossy(data: bytes) -> bool:
        commands = _command_ids(data)
        if px4.MAV_CMD_COMPONENT_ARM_DISARM in commands:
            arm_attempts.append(1)
            return len(arm_attempts) <= 2  # the first two arm commands are lost
        return px4.MAV_CMD_NAV_TAKEOFF in commands  # every takeoff command is lost

    cfg = MavlinkConfig(command_timeout_s=0.2, command_retries=3)
    bridge, vehicle, relay = make_pair(controller, cfg, relay=True, drop=lossy)
    try:
        bridge.wait_vehicle(timeout=5.0)
        bridge.arm()  # third attempt gets through
        assert len(arm_attempts) == 3 and vehicle.commander.armed
        t0 = time.monotonic()
        with pytest.raises(CommandError, match="no COMMAND_ACK after 4 attempts"):
            bridge.command(px4.MAV_CMD_NAV_TAKEOFF)
        assert 0.8 - 0.05 <= time.monotonic() - t0 < 2.0  # 4 attempts x 0.2 s, bounded
        assert relay.dropped == 2 + 4
    finally:
        bridge.close()
        vehicle.stop()
        relay.close()


def _garbage(rng: np.random.Generator) -> list[bytes]:
    stranger = mavlink.MAVLink_heartbeat_message(2, 12, 129, 6 << 16, 4, 3)
    frame = bytes(stranger.pack(new_parser(42, 1)))
    setpoint_wrong_target = mavlink.MAVLink_set_position_target_local_ned_message(
        0, 42, 1, 1, 2496, 5.0, 5.0, -5.0, 0, 0, 0, 0, 0, 0, 0, 0
    )  # addressed to system 42: the vehicle must ignore it
    sp = bytes(setpoint_wrong_target.pack(new_parser(1, 191)))
    return [bytes(rng.integers(0, 256, 80, dtype=np.uint8)), frame, frame[:9], sp, sp[:-3],
            b"\xfd" + bytes(30), b""]  # fmt: skip


def test_garbage_wrong_ids_and_truncated_frames_are_ignored(
    pair: tuple[MavlinkBridge, SitlVehicle],
) -> None:
    bridge, vehicle = pair
    take_off(bridge, 1.0)
    rng = np.random.default_rng(0)
    blaster = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    bridge_port = bridge.endpoint.transport.local_address
    for _ in range(40):
        for blob in _garbage(rng):
            blaster.sendto(blob, bridge_port)
            blaster.sendto(blob, vehicle.local_address)
        time.sleep(0.01)
    blaster.close()
    time.sleep(0.3)
    for counters in (bridge.counters, vehicle.endpoint.counters):
        assert counters.bad_data >= 40
        assert counters.truncated >= 40
        assert counters.foreign_target >= 40  # the setpoints addressed to system 42
    assert bridge.counters.wrong_system >= 40  # the stranger's heartbeats
    # Still flying, still where it was told, still the same peer; no failsafe ever fired.
    assert wait_until(bridge.link_alive, 2.0)
    assert bridge.failsafe_state.phase == failsafe.Phase.NOMINAL
    assert wait_until(
        lambda: np.linalg.norm(bridge.telemetry().position - [0, 0, 1.0]) < TRACK_TOL_M, 3.0
    )
    assert bridge.endpoint.peers == [vehicle.local_address]


def test_abort_holds_then_lands(controller: Controller) -> None:
    # A longer hold than the fixture's, so that the vehicle is back at the hold point before the
    # landing starts however late (on a loaded machine) the abort catches it mid-acceleration.
    config = MavlinkConfig(failsafe=failsafe.FailsafeConfig(hold_s=3.0))
    bridge, vehicle, _ = make_pair(controller, config)
    try:
        take_off(bridge, 1.0)
        bridge.set_setpoint(make_setpoint([2.0, 0.0, 1.0], velocity=[0.5, 0.0, 0.0]))
        time.sleep(0.3)
        bridge.abort("supervisor: goal rejected")
        assert wait_until(lambda: bridge.failsafe_state.phase == failsafe.Phase.HOLD, 0.5)
        hold = bridge.failsafe_state.hold_position
        sp = bridge.current_setpoint()
        np.testing.assert_allclose(sp.position, hold)
        np.testing.assert_array_equal(sp.velocity, 0.0)

        def off_hold() -> float:
            return float(np.linalg.norm(vehicle.snapshot.position[:2] - hold[:2]))

        # It brakes (overshooting by the braking distance) and comes back while holding ...
        assert wait_until(lambda: off_hold() < 0.15, 3.0)
        # ... then lands straight down there and disarms.
        assert wait_until(lambda: vehicle.commander.mode == px4.MODES["AUTO.LAND"], 4.0)
        assert wait_until(lambda: not vehicle.commander.armed, 10.0)
        assert off_hold() < 0.2
    finally:
        bridge.close()
        vehicle.stop()


def test_lost_odometry_holds(pair: tuple[MavlinkBridge, SitlVehicle]) -> None:
    bridge, vehicle = pair
    take_off(bridge, 1.0)
    for msg_id in (32, 331):  # the vehicle stops LOCAL_POSITION_NED and ODOMETRY, on request
        result = bridge.command(px4.MAV_CMD_SET_MESSAGE_INTERVAL, float(msg_id), -1.0)
        assert result == 0
    assert wait_until(lambda: bridge.failsafe_state.phase == failsafe.Phase.HOLD, 1.5)
    assert "odometry" in bridge.failsafe_state.reason
    assert bridge.link_alive()  # heartbeats and attitude still arrive


def test_external_pose_reaches_the_vehicle_in_ned(pair: tuple[MavlinkBridge, SitlVehicle]) -> None:
    bridge, vehicle = pair
    bridge.wait_vehicle(timeout=5.0)
    q_enu = frames.euler_to_quaternion([0.1, -0.2, 0.7])
    bridge.send_external_pose([1.0, 2.0, 3.0], q_enu, velocity=[0.5, 0.0, 0.0])
    assert wait_until(lambda: vehicle.external_poses >= 1, 2.0)
    msg = vehicle.external_pose[1]
    assert msg.get_type() == "ODOMETRY" and msg.frame_id == px4.MAV_FRAME_LOCAL_FRD
    np.testing.assert_allclose([msg.x, msg.y, msg.z], [2.0, 1.0, -3.0], atol=1e-6)
    np.testing.assert_allclose(msg.q, frames.quaternion_enu_flu_to_ned_frd(q_enu), atol=1e-6)
    assert all(math.isnan(v) for v in (msg.rollspeed, msg.pitchspeed, msg.yawspeed))
    bridge.send_external_pose([1.0, 2.0, 3.0], q_enu, message="vision")
    assert wait_until(
        lambda: vehicle.external_pose[1].get_type() == "VISION_POSITION_ESTIMATE", 2.0
    )
    np.testing.assert_allclose(vehicle.external_pose[1].yaw, frames.yaw_enu_to_ned(0.7), atol=1e-6)


def test_plain_pymavlink_client_flies_offboard(controller: Controller) -> None:
    """A pymavlink script as users write them: udpin, set_mode('OFFBOARD'), arducopter_arm."""
    conn = mavutil.mavlink_connection("udpin:127.0.0.1:0", source_system=255)
    port = conn.port.getsockname()[1]
    vehicle = SitlVehicle(SitlConfig(target=("127.0.0.1", port), bind=("127.0.0.1", 0)), controller)
    vehicle.start()
    try:
        assert conn.wait_heartbeat(timeout=5) is not None
        assert conn.flightmode == "LOITER"
        conn.mav.param_set_send(1, 1, b"MPC_LAND_SPEED", 1.5, mavutil.mavlink.MAV_PARAM_TYPE_REAL32)
        echo = conn.recv_match(type="PARAM_VALUE", blocking=True, timeout=2)
        assert echo.param_id == "MPC_LAND_SPEED" and abs(echo.param_value - 1.5) < 1e-6
        deadline = time.monotonic() + 20.0
        stream_start = time.monotonic()
        armed = False
        for _ in range(1000):  # bounded in count (~20 Hz) and time
            if time.monotonic() > deadline:
                break
            conn.mav.set_position_target_local_ned_send(
                0, 1, 1, mavutil.mavlink.MAV_FRAME_LOCAL_NED, 2496, 0, 0, -1.0, 0, 0, 0, 0, 0, 0,
                0, 0,
            )  # fmt: skip
            if time.monotonic() - stream_start > 1.0 and conn.flightmode != "OFFBOARD":
                conn.set_mode("OFFBOARD")
            elif conn.flightmode == "OFFBOARD" and not armed:
                conn.arducopter_arm()
                armed = True
            pos = conn.recv_match(type="LOCAL_POSITION_NED", blocking=True, timeout=0.05)
            if pos is not None and conn.motors_armed() and abs(pos.z + 1.0) < TRACK_TOL_M:
                break
        assert conn.flightmode == "OFFBOARD" and conn.motors_armed()
        assert abs(conn.messages["LOCAL_POSITION_NED"].z + 1.0) < TRACK_TOL_M
    finally:
        vehicle.stop()
        conn.close()


def test_registry_cascade_flies_the_vehicle_offboard() -> None:
    # `jaxfly sitl --controller cascade`: the registry's PX4-style cascade, adapted to the
    # vehicle by hw.sitl.controllers, through the same handshake as any controller.

    assert {"raptor", "cascade"} <= set(controller_names())
    cascade = get_controller("cascade", get_preset("x500"))
    assert cascade.name == "cascade"
    bridge, vehicle, _ = make_pair(cascade)
    try:
        take_off(bridge, altitude=1.0)
        assert fly_to(bridge, [0.8, 0.4, 1.3])
        bridge.land()
        assert wait_until(lambda: not bridge.telemetry().armed, 10.0)
    finally:
        bridge.close()
        vehicle.stop()
    policy, shared = get_policy("cascade", control_rate_hz=400)
    with pytest.raises(ValueError, match="sitl vehicle steps at 100 Hz"):
        controller_from_policy(policy, shared, get_preset("x500"))


def test_a_raising_event_callback_never_stops_the_stream(controller: Controller) -> None:
    # The onboard CLI logs every bridge event to disk: a full disk must not kill the threads that
    # send the heartbeat and the setpoints (PX4 would see the offboard stream stop mid-air).
    def full_disk(event: object) -> None:
        raise OSError(28, "No space left on device")

    bridge, vehicle, _ = make_pair(controller, on_event=full_disk)
    try:
        take_off(bridge, 1.0)  # events: link up, vehicle state changes, the mode switch
        assert bridge.callback_errors >= 3 and "No space left" in bridge.last_callback_error
        assert bridge.failsafe_state.phase == failsafe.Phase.NOMINAL
        assert {"link_restored", "vehicle_state", "mode"} <= {e.kind for e in bridge.events}
        bridge.land()
        assert wait_until(lambda: not vehicle.commander.armed, 10.0)
    finally:
        bridge.close()
        vehicle.stop()
