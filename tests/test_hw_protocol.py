"""PX4 mode table, connection strings, the endpoint's garbage accounting, the failsafe FSM."""

import os
import select
import socket
import struct
import time

import numpy as np
import pytest
from pymavlink import mavutil
from pymavlink.dialects.v20 import common as mavlink

from jaxfly.hw import failsafe, px4
from jaxfly.hw.endpoint import MavEndpoint, new_parser
from jaxfly.hw.link import UdpTransport, parse_host_port, parse_url
from jaxfly.hw.mavlink import MavlinkBridge
from jaxfly.hw.sitl import params

# ---- PX4 modes: pymavlink's own table is the independent reference -----------------------------


@pytest.mark.parametrize(
    ("ours", "theirs"),
    [("OFFBOARD", "OFFBOARD"), ("AUTO.LOITER", "LOITER"), ("AUTO.LAND", "LAND"),
     ("AUTO.TAKEOFF", "TAKEOFF"), ("POSCTL", "POSCTL"), ("AUTO.RTL", "RTL")],
)  # fmt: skip
def test_custom_modes_match_pymavlink(ours: str, theirs: str) -> None:
    _, main, sub = mavutil.px4_map[theirs]
    assert px4.MODES[ours] == px4.Px4Mode(main, sub)
    custom = px4.encode_custom_mode(px4.MODES[ours])
    assert mavutil.interpret_px4_mode(0, custom) == theirs
    assert px4.decode_custom_mode(custom) == px4.MODES[ours]


def test_offboard_custom_mode_value_and_mask() -> None:
    assert px4.encode_custom_mode(px4.MODES["OFFBOARD"]) == 6 << 16 == 393216
    assert px4.TYPE_MASK_POS_VEL_YAW == 2496 == 0x09C0
    assert px4.mode_from_name("hold") == px4.MODES["AUTO.LOITER"]
    with pytest.raises(ValueError, match="unknown PX4 mode"):
        px4.mode_from_name("WARP")


# ---- connection strings ------------------------------------------------------------------------


def test_parse_url_forms() -> None:
    assert parse_url("udpin:0.0.0.0:14540") == ("udpin", "0.0.0.0", 14540, "", 0)
    assert parse_url("udp:127.0.0.1:14550").scheme == "udpin"
    assert parse_url("udpout:10.0.0.2:14580").url() == "udpout:10.0.0.2:14580"
    assert parse_url("/dev/ttyTHS1:921600") == ("serial", "", 0, "/dev/ttyTHS1", 921600)
    assert parse_url("serial:/dev/ttyACM0").baud == 921600
    assert parse_host_port("127.0.0.1:14540") == ("127.0.0.1", 14540)


@pytest.mark.parametrize(
    "bad", ["tcp:1.2.3.4:5", "udpin:14540", "udpin:host:notaport", "udpout:h:70000",
            "/dev/ttyS0:fast", "serial:", "nonsense"],
)  # fmt: skip
def test_parse_url_rejects_with_a_message(bad: str) -> None:
    with pytest.raises(ValueError, match=r"(udpin|port|baud|device)"):
        parse_url(bad)


# ---- endpoint: garbage, truncated frames, wrong system ids are counted and dropped -------------


def _frame(msg: mavlink.MAVLink_message, sysid: int) -> bytes:
    return bytes(msg.pack(new_parser(sysid, 1)))


def _heartbeat(sysid: int) -> bytes:
    return _frame(mavlink.MAVLink_heartbeat_message(2, 12, 0, 0, 3, 3), sysid)


def test_endpoint_counts_and_ignores_bad_input() -> None:
    endpoint = MavEndpoint(UdpTransport(("127.0.0.1", 0)), 1, 191, accept_systems=[1])
    sender = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    dest = endpoint.transport.local_address
    rng = np.random.default_rng(0)
    good = _heartbeat(1)
    ack_for_other = _frame(mavlink.MAVLink_command_ack_message(400, 0, 0, 0, 42, 1), 1)
    corrupted = bytearray(good)
    corrupted[-1] ^= 0xFF  # bad CRC
    datagrams = [
        bytes(rng.integers(1, 253, 64, dtype=np.uint8)),  # garbage without a start byte
        good[: len(good) // 2],  # truncated frame
        bytes(corrupted),
        _heartbeat(42),  # wrong system id
        ack_for_other,  # addressed to system 42
        b"\xfd\x09",  # truncated header
        good,
    ]
    for d in datagrams:
        sender.sendto(d, dest)
    accepted = []
    for _ in range(50):
        accepted += endpoint.poll(0.02)
        if endpoint.counters.datagrams == len(datagrams):
            break
    c = endpoint.counters
    assert c.datagrams == len(datagrams)
    assert [m.get_type() for m in accepted] == ["HEARTBEAT"]
    assert c.messages == 1
    assert c.bad_data >= 2  # the garbage and the bad CRC (each at least one BAD_DATA)
    assert c.truncated == 2
    assert c.wrong_system == 1
    assert c.foreign_target == 1
    assert endpoint.peers == [("127.0.0.1", sender.getsockname()[1])]
    sender.close()
    endpoint.close()


def test_endpoint_survives_random_datagrams() -> None:
    endpoint = MavEndpoint(UdpTransport(("127.0.0.1", 0)), 1, 191, accept_systems=[1])
    sender = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rng = np.random.default_rng(1)
    good = _heartbeat(1)
    n = 300
    accepted = []
    for i in range(n):
        blob = bytearray(rng.integers(0, 256, int(rng.integers(1, 120)), dtype=np.uint8))
        if i % 3 == 0:  # random bytes behind a valid start byte and a plausible header
            blob[:1] = b"\xfd"
        sender.sendto(bytes(blob), endpoint.transport.local_address)
        if i % 20 == 19:  # drain now and then: the kernel's socket buffer is finite
            accepted += endpoint.poll(0.01)
    sender.sendto(good, endpoint.transport.local_address)
    for _ in range(100):
        accepted += endpoint.poll(0.02)
        if endpoint.counters.datagrams == n + 1:
            break
    assert endpoint.counters.datagrams == n + 1
    assert endpoint.counters.messages == len(accepted)
    assert any(m.get_type() == "HEARTBEAT" and m.get_srcSystem() == 1 for m in accepted)
    sender.close()
    endpoint.close()


def test_endpoint_send_without_peer_is_counted() -> None:
    endpoint = MavEndpoint(UdpTransport(("127.0.0.1", 0)), 1, 191)
    assert not endpoint.send(endpoint.encode("heartbeat", 18, 8, 0, 0, 4))
    assert endpoint.counters.send_failures == 1
    endpoint.close()


def _poll_until(endpoint: MavEndpoint, datagrams: int) -> None:
    for _ in range(100):
        endpoint.poll(0.02)
        if endpoint.counters.datagrams >= datagrams:
            return
    raise AssertionError(f"{endpoint.counters.datagrams} of {datagrams} datagrams arrived")


def _sender() -> socket.socket:
    """A UDP socket on loopback (bound, so its address is the one the endpoint sees)."""
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 0))
    return sock


def _got(sock: socket.socket) -> bool:
    """Whether ``sock`` has a datagram waiting (within 0.2 s), draining it."""
    if not select.select([sock], [], [], 0.2)[0]:
        return False
    sock.recv(2048)
    return True


def test_pinned_endpoint_answers_only_its_first_peer_until_it_falls_silent() -> None:
    # The bridge pins the first vehicle that talks: a second sender on the same port (another
    # vehicle, a stray SITL) gets no setpoints while the first is alive.
    endpoint = MavEndpoint(UdpTransport(("127.0.0.1", 0)), 255, 190, pin_first_peer=True,
                           peer_timeout_s=0.3)  # fmt: skip
    first, second = _sender(), _sender()
    dest = endpoint.transport.local_address
    first.sendto(_heartbeat(1), dest)
    _poll_until(endpoint, 1)
    second.sendto(_heartbeat(1), dest)
    _poll_until(endpoint, 2)
    assert endpoint.counters.messages == 2  # the second's messages are read, not answered
    assert endpoint.peers == [first.getsockname()]
    assert endpoint.send(endpoint.encode("heartbeat", 18, 8, 0, 0, 4))
    assert _got(first) and not _got(second)
    time.sleep(0.35)  # the first falls silent past peer_timeout_s
    second.sendto(_heartbeat(1), dest)
    _poll_until(endpoint, 3)
    assert endpoint.peers == [second.getsockname()]
    for sock in (first, second):
        sock.close()
    endpoint.close()


def test_unpinned_endpoint_answers_its_newest_peers() -> None:
    endpoint = MavEndpoint(UdpTransport(("127.0.0.1", 0)), 1, 1, max_peers=2)
    senders = [_sender() for _ in range(3)]
    for i, sock in enumerate(senders):
        sock.sendto(_heartbeat(255), endpoint.transport.local_address)
        _poll_until(endpoint, i + 1)
    assert endpoint.peers == [s.getsockname() for s in senders[1:]]  # the oldest is dropped
    assert endpoint.send(endpoint.encode("heartbeat", 2, 12, 0, 0, 3))
    assert [_got(s) for s in senders] == [False, True, True]
    assert endpoint.counters.sent == 1
    for sock in senders:
        sock.close()
    endpoint.close()


def test_a_value_out_of_a_fields_range_is_a_clear_error_and_sends_nothing() -> None:
    endpoint = MavEndpoint(UdpTransport(("127.0.0.1", 0), ("127.0.0.1", 9)), 1, 1)
    with pytest.raises(ValueError, match="cannot pack HEARTBEAT"):
        endpoint.send(endpoint.encode("heartbeat", 300, 8, 0, 0, 4))  # type is a uint8
    assert endpoint.counters.sent == endpoint.counters.send_failures == 0
    endpoint.close()


def test_bytewise_param_roundtrip() -> None:

    spec = params.PARAMS["MAV_SYS_ID"]
    wire = params.encode_value(spec, 7)
    assert struct.pack("<f", wire) == struct.pack("<i", 7)
    assert params.decode_value(spec, wire, params.MAV_PARAM_TYPE_INT32) == 7
    assert params.decode_value(spec, 7.0, params.MAV_PARAM_TYPE_REAL32) == 7  # a casting client
    with pytest.raises(ValueError, match="outside"):
        params.decode_value(params.PARAMS["COM_OF_LOSS_T"], -3.0, params.MAV_PARAM_TYPE_REAL32)


# ---- failsafe FSM ------------------------------------------------------------------------------


def _inputs(now: float, link: float = 0.0, odom: float = 0.0, abort: str = "",
            engaged: bool = True, heartbeat: float = 0.5) -> failsafe.FailsafeInputs:  # fmt: skip
    return failsafe.FailsafeInputs(now, link, odom, heartbeat, abort, engaged,
                                   np.array([1.0, 2.0, 3.0]))  # fmt: skip


def test_failsafe_hold_then_land_and_never_back() -> None:
    cfg = failsafe.FailsafeConfig(link_timeout_s=0.3, odometry_timeout_s=0.25, hold_s=2.0)
    s = failsafe.FailsafeState()
    s = failsafe.failsafe_step(cfg, s, _inputs(0.0))
    assert s.phase == failsafe.Phase.NOMINAL
    s = failsafe.failsafe_step(cfg, s, _inputs(1.0, odom=0.3))
    assert s.phase == failsafe.Phase.HOLD and "odometry" in s.reason
    np.testing.assert_array_equal(s.hold_position, [1.0, 2.0, 3.0])
    s = failsafe.failsafe_step(cfg, s, _inputs(2.0))  # odometry back: still holding
    assert s.phase == failsafe.Phase.HOLD
    s = failsafe.failsafe_step(cfg, s, _inputs(3.0, link=1.1))
    assert s.phase == failsafe.Phase.LAND
    assert any("link" in e for e in s.events)
    s = failsafe.failsafe_step(cfg, s, _inputs(9.0))
    assert s.phase == failsafe.Phase.LAND


def test_failsafe_short_link_gaps_are_reported_not_acted_on() -> None:
    cfg = failsafe.FailsafeConfig(link_timeout_s=0.3, link_failsafe_s=1.0)
    s = failsafe.failsafe_step(cfg, failsafe.FailsafeState(), _inputs(0.0, link=0.9))
    assert s.phase == failsafe.Phase.NOMINAL  # the bridge reports it (link_lost), rides it out
    s = failsafe.failsafe_step(cfg, s, _inputs(0.1, link=1.05))
    assert s.phase == failsafe.Phase.HOLD and "link lost" in s.reason


def test_failsafe_missing_heartbeats_are_a_lost_link() -> None:
    cfg = failsafe.FailsafeConfig(heartbeat_timeout_s=3.0)
    s = failsafe.failsafe_step(cfg, failsafe.FailsafeState(), _inputs(0.0, heartbeat=2.9))
    assert s.phase == failsafe.Phase.NOMINAL
    s = failsafe.failsafe_step(cfg, s, _inputs(0.1, heartbeat=3.1))
    assert s.phase == failsafe.Phase.HOLD and "heartbeat" in s.reason


def test_failsafe_not_engaged_ignores_stale_inputs_but_not_abort() -> None:
    cfg = failsafe.FailsafeConfig()
    s = failsafe.failsafe_step(cfg, failsafe.FailsafeState(),
                               _inputs(0.0, 9.0, 9.0, "", False, heartbeat=9.0))  # fmt: skip
    assert s.phase == failsafe.Phase.NOMINAL
    s = failsafe.failsafe_step(cfg, s, _inputs(0.1, abort="operator", engaged=False))
    assert s.phase == failsafe.Phase.HOLD and s.reason == "abort: operator"


# ---- serial: a pseudo-terminal pair stands in for the flight controller's UART -----------------


def test_serial_link_over_a_pty() -> None:
    pytest.importorskip("serial", reason="serial links need pyserial")

    master, slave = os.openpty()
    bridge = MavlinkBridge(f"serial:{os.ttyname(slave)}:921600").start()
    try:
        vehicle = new_parser(1, 1)
        frames = [
            mavlink.MAVLink_heartbeat_message(2, 12, 129, 6 << 16, 4, 3).pack(vehicle),
            b"\x00\x13\x37garbage",  # noise on the line
            mavlink.MAVLink_local_position_ned_message(0, 1.0, 2.0, -3.0, 0, 0, 0).pack(vehicle),
        ]
        for frame in frames:
            os.write(master, bytes(frame))
        deadline = time.monotonic() + 5.0
        while time.monotonic() < deadline and bridge.telemetry().position_time == -np.inf:
            time.sleep(0.02)
        tele = bridge.telemetry()
        np.testing.assert_allclose(tele.position, [2.0, 1.0, 3.0])  # NED -> ENU
        assert tele.mode_name == "OFFBOARD" and tele.armed
        assert bridge.counters.bad_data >= 1
        # Our 1 Hz heartbeat went out on the line.
        parser, seen = new_parser(), []
        deadline = time.monotonic() + 3.0
        while time.monotonic() < deadline and "HEARTBEAT" not in seen:
            ready, _, _ = select.select([master], [], [], 0.1)  # bounded: never block forever
            if ready:
                seen += [m.get_type() for m in parser.parse_buffer(os.read(master, 4096)) or []]
        assert "HEARTBEAT" in seen
    finally:
        bridge.close()
        os.close(master)
        os.close(slave)
