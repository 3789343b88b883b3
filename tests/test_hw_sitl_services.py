"""The fake PX4's parameter and message-stream services over loopback UDP, to a pymavlink client.

PX4 answers every PARAM_SET with a PARAM_VALUE of the value it now holds, so a client that asks
for an impossible value (out of range, an unknown name) learns that nothing changed; the
commander reads the live table, so a refused set must leave the behaviour as it was. Streams
are set with SET_MESSAGE_INTERVAL (-1 off, 0 the default rate) and single messages asked for with
REQUEST_MESSAGE, as MAVSDK and QGC do.
"""

from __future__ import annotations

import struct
import time
from collections.abc import Iterator

import pytest
from pymavlink import mavutil

from jaxfly.dynamics import get_preset
from jaxfly.hw import px4
from jaxfly.hw.sitl import params
from jaxfly.hw.sitl.vehicle import SitlConfig, SitlVehicle
from tests.onboard_fixtures import geometric_controller

REAL32 = mavutil.mavlink.MAV_PARAM_TYPE_REAL32
INT32 = mavutil.mavlink.MAV_PARAM_TYPE_INT32


@pytest.fixture(scope="module")
def link() -> Iterator[tuple[mavutil.mavudp, SitlVehicle]]:
    conn = mavutil.mavlink_connection("udpin:127.0.0.1:0", source_system=255)
    port = conn.port.getsockname()[1]
    vehicle = SitlVehicle(
        SitlConfig(target=("127.0.0.1", port), bind=("127.0.0.1", 0)),
        geometric_controller(get_preset("x500")),
    )
    vehicle.start()
    if conn.wait_heartbeat(timeout=10) is None:
        vehicle.stop()
        pytest.fail("no heartbeat from jaxfly sitl within 10 s")
    yield conn, vehicle
    vehicle.stop()
    conn.close()


def _value(conn: mavutil.mavudp, name: str | None = None):  # noqa: ANN202 - a pymavlink message
    """The next PARAM_VALUE (for ``name`` if given), or fails after 2 s."""
    for _ in range(200):
        msg = conn.recv_match(type="PARAM_VALUE", blocking=True, timeout=2)
        if msg is None:
            break
        if name is None or msg.param_id == name:
            return msg
    pytest.fail(f"no PARAM_VALUE{' for ' + name if name else ''} within 2 s")


def _int(msg) -> int:  # noqa: ANN001
    """An INT32 parameter's value, carried bytewise in the float field (as PX4 does)."""
    return struct.unpack("<i", struct.pack("<f", msg.param_value))[0]


def test_the_list_and_reads_by_index_and_name(link) -> None:  # noqa: ANN001
    conn, _ = link
    conn.mav.param_request_list_send(1, 1)
    seen = {}
    for _ in range(len(params.PARAMS)):
        msg = _value(conn)
        seen[msg.param_id] = msg
        assert msg.param_count == len(params.PARAMS)
    assert set(seen) == set(params.PARAMS)
    assert [seen[n].param_index for n in params.PARAMS] == list(range(len(params.PARAMS)))
    assert _int(seen["IMU_GYRO_RATEMAX"]) == 400 and seen["IMU_GYRO_RATEMAX"].param_type == INT32
    conn.mav.param_request_read_send(1, 1, b"", 2)  # by index
    assert _value(conn).param_id == list(params.PARAMS)[2]
    conn.mav.param_request_read_send(1, 1, b"MIS_TAKEOFF_ALT", -1)  # by name
    msg = _value(conn, "MIS_TAKEOFF_ALT")
    assert msg.param_value == pytest.approx(2.5) and msg.param_type == REAL32


def test_refused_sets_leave_the_value_and_say_why(link) -> None:  # noqa: ANN001
    conn, vehicle = link
    conn.mav.param_set_send(1, 1, b"COM_OF_LOSS_T", 600.0, REAL32)  # range 0..60 s
    assert _value(conn, "COM_OF_LOSS_T").param_value == pytest.approx(1.0)
    assert vehicle.params["COM_OF_LOSS_T"] == 1.0
    conn.mav.param_set_send(1, 1, b"COM_OF_LOSS_T", float("nan"), REAL32)
    assert _value(conn, "COM_OF_LOSS_T").param_value == pytest.approx(1.0)
    conn.mav.param_set_send(1, 1, b"NOT_A_PARAM", 1.0, REAL32)
    text = conn.recv_match(type="STATUSTEXT", blocking=True, timeout=2)
    assert text is not None and "unknown parameter NOT_A_PARAM" in text.text
    assert "NOT_A_PARAM" not in vehicle.params
    # An accepted integer, sent bytewise, changes what the commander reads.
    wire = struct.unpack("<f", struct.pack("<i", 4))[0]
    conn.mav.param_set_send(1, 1, b"COM_OBL_RC_ACT", wire, INT32)
    assert _int(_value(conn, "COM_OBL_RC_ACT")) == 4
    assert params.commander_params(vehicle.params).offboard_loss_action == 4


def _command(conn: mavutil.mavudp, command: int, *args: float) -> int:
    """Sends a COMMAND_LONG and returns the MAV_RESULT of its COMMAND_ACK."""
    values = [*args, *([0.0] * (7 - len(args)))]
    conn.mav.command_long_send(1, 1, command, 0, *values)
    for _ in range(200):
        ack = conn.recv_match(type="COMMAND_ACK", blocking=True, timeout=2)
        if ack is None:
            break
        if ack.command == command:
            return int(ack.result)
    pytest.fail(f"no COMMAND_ACK for command {command} within 2 s")


def _arrivals(conn: mavutil.mavudp, kind: str, seconds: float) -> int:
    """How many ``kind`` messages arrive in the next ``seconds``."""
    count, end = 0, time.monotonic() + seconds
    while (left := end - time.monotonic()) > 0:
        if conn.recv_match(type=kind, blocking=True, timeout=left) is not None:
            count += 1
    return count


def test_message_intervals_and_requests(link) -> None:  # noqa: ANN001
    conn, vehicle = link
    interval = px4.MAV_CMD_SET_MESSAGE_INTERVAL
    accepted, denied = mavutil.mavlink.MAV_RESULT_ACCEPTED, mavutil.mavlink.MAV_RESULT_DENIED
    assert _command(conn, interval, 32, -1) == accepted  # LOCAL_POSITION_NED off
    _arrivals(conn, "LOCAL_POSITION_NED", 0.1)  # what was already on its way
    assert _arrivals(conn, "LOCAL_POSITION_NED", 0.3) == 0
    assert _command(conn, interval, 32, 100_000) == accepted  # 10 Hz
    assert vehicle.streams.intervals[32] == pytest.approx(0.1)
    assert 1 <= _arrivals(conn, "LOCAL_POSITION_NED", 0.5) <= 7
    assert _command(conn, interval, 32, 0) == accepted  # back to the default, 50 Hz
    assert vehicle.streams.intervals[32] == pytest.approx(1 / 50)
    assert _command(conn, interval, 32, -5) == denied
    assert _command(conn, interval, 148, 1e6) == denied  # AUTOPILOT_VERSION is not a stream
    unsupported = mavutil.mavlink.MAV_RESULT_UNSUPPORTED
    assert _command(conn, interval, 999, 1e6) == unsupported
    assert _command(conn, px4.MAV_CMD_REQUEST_MESSAGE, 999) == unsupported
    for command, args in [(px4.MAV_CMD_REQUEST_MESSAGE, (148,)),
                          (px4.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES, (1,))]:  # fmt: skip
        conn.messages.pop("AUTOPILOT_VERSION", None)
        assert _command(conn, command, *args) == accepted
        version = conn.messages.get("AUTOPILOT_VERSION")  # it came before the ack
        assert version is not None, command
        assert version.capabilities & mavutil.mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE


def test_a_stream_set_back_to_its_default_resumes_at_once(link) -> None:  # noqa: ANN001
    conn, vehicle = link
    interval = px4.MAV_CMD_SET_MESSAGE_INTERVAL
    accepted = mavutil.mavlink.MAV_RESULT_ACCEPTED
    try:
        # A minute between heartbeats, then back to the default 1 Hz: before, the next one came
        # only when the minute was up, and a ground station declared the link lost meanwhile.
        assert _command(conn, interval, 0, 60e6) == accepted
        _arrivals(conn, "HEARTBEAT", 0.1)  # what was already on its way
        assert _arrivals(conn, "HEARTBEAT", 1.2) == 0
        assert _command(conn, interval, 0, 0) == accepted
        assert conn.recv_match(type="HEARTBEAT", blocking=True, timeout=0.3) is not None
        assert 1 <= _arrivals(conn, "HEARTBEAT", 1.5) <= 3  # and on at 1 Hz
        # The same for a stream set from slow to fast.
        assert _command(conn, interval, 32, 30e6) == accepted
        _arrivals(conn, "LOCAL_POSITION_NED", 0.1)
        assert _command(conn, interval, 32, 20_000) == accepted  # 50 Hz
        assert conn.recv_match(type="LOCAL_POSITION_NED", blocking=True, timeout=0.2) is not None
    finally:
        vehicle.streams.intervals[0], vehicle.streams.intervals[32] = 1.0, 1 / 50
