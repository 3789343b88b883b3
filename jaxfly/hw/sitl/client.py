"""A bare MAVLink client of ``jaxfly sitl``: one UDP socket, pymavlink's packer and parser.

Unlike the bridge (:mod:`jaxfly.hw.mavlink`) it sends whatever it is given (extreme values, raw
bytes, frames of the wrong length), so the tests and ``jaxfly bench faults`` can feed the vehicle
what a faulty or hostile link carries.
"""

from __future__ import annotations

import collections
import math
import select
import socket
import time
from collections.abc import Callable
from typing import Any

from pymavlink.dialects.v20 import common as mavlink

from jaxfly.hw import px4
from jaxfly.hw.endpoint import new_parser

HOVER_MASK = px4.TYPE_MASK_POS_VEL_YAW | px4.IGNORE_VELOCITY  # position + yaw
VELOCITY_MASK = px4.IGNORE_POSITION | px4.IGNORE_ACCEL | px4.IGNORE_YAW | px4.IGNORE_YAW_RATE


class SitlClient:
    """Talks to a vehicle that sends to :attr:`address` (``SitlConfig.target`` / ``--udp``)."""

    def __init__(self) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 21)
        self.mav = new_parser(255, 190)
        self.vehicle: tuple[str, int] | None = None
        self.latest: dict[str, Any] = {}
        self.statustext: collections.deque[Any] = collections.deque(maxlen=1000)  # newest

    @property
    def address(self) -> tuple[str, int]:
        """Where the vehicle must send."""
        return self.sock.getsockname()

    def close(self) -> None:
        """Closes the socket."""
        self.sock.close()

    def send_raw(self, data: bytes) -> None:
        """Sends one datagram to the vehicle (once it has been heard)."""
        if self.vehicle is not None:
            self.sock.sendto(data, self.vehicle)

    def send(self, msg: Any) -> None:
        """Packs and sends one message."""
        self.send_raw(bytes(msg.pack(self.mav)))

    def poll(self, timeout: float = 0.0) -> list[Any]:
        """What is queued, waiting up to ``timeout`` s for the first datagram if nothing is."""
        out: list[Any] = []
        ready, _, _ = select.select([self.sock], [], [], max(timeout, 0.0))
        while ready:
            try:
                data, addr = self.sock.recvfrom(65535)
            except BlockingIOError:
                break
            self.vehicle = addr
            for msg in new_parser().parse_buffer(data) or []:
                if msg.get_type() != "BAD_DATA":
                    self.latest[msg.get_type()] = msg
                    if msg.get_type() == "STATUSTEXT":
                        self.statustext.append(msg)
                    out.append(msg)
            ready, _, _ = select.select([self.sock], [], [], 0.0)
        return out

    def collect(self, seconds: float) -> list[Any]:
        """Everything received in the next ``seconds``."""
        out: list[Any] = []
        end = time.monotonic() + seconds
        while (left := end - time.monotonic()) > 0:
            out += self.poll(left)
        return out

    def wait(self, predicate: Callable[[Any], bool], timeout: float) -> Any:
        """The first message received for which ``predicate`` holds, or None after ``timeout``."""
        deadline = time.monotonic() + timeout
        while (left := deadline - time.monotonic()) > 0:
            for msg in self.poll(min(left, 0.05)):
                if predicate(msg):
                    return msg
        return None

    def command(self, command: int, *params: float, timeout: float = 2.0) -> int | None:
        """Sends a COMMAND_LONG; returns its COMMAND_ACK's result (None: no ack)."""
        values = [*params, *([0.0] * (7 - len(params)))]
        self.send(self.mav.command_long_encode(1, 1, command, 0, *values))
        ack = self.wait(lambda m: m.get_type() == "COMMAND_ACK" and m.command == command, timeout)
        return None if ack is None else int(ack.result)

    def setpoint(self, mask: int = HOVER_MASK, frame: int = px4.MAV_FRAME_LOCAL_NED,
                 **fields: float) -> Any:  # fmt: skip
        """A SET_POSITION_TARGET_LOCAL_NED (NED; unset fields 0)."""
        names = ("x", "y", "z", "vx", "vy", "vz", "afx", "afy", "afz", "yaw", "yaw_rate")
        values = {name: 0.0 for name in names} | fields
        return mavlink.MAVLink_set_position_target_local_ned_message(
            0, 1, 1, frame, mask, *(values[name] for name in names)
        )

    def stream(self, seconds: float, msg: Any | Callable[[], Any], hz: float = 50.0) -> list[Any]:
        """Sends ``msg`` (or what it returns) at ``hz`` for ``seconds``; returns what came back."""
        received: list[Any] = []
        next_send = time.monotonic()
        end = next_send + seconds
        while (now := time.monotonic()) < end:
            if now >= next_send:
                self.send(msg() if callable(msg) else msg)
                next_send += 1.0 / hz
            received += self.poll(max(min(next_send, end) - time.monotonic(), 0.0))
        return received

    def take_off(
        self, altitude: float = 1.5, north: float = 0.0, east: float = 0.0, wait_s: float = 30.0
    ) -> None:
        """Streams a hover setpoint, switches to OFFBOARD, arms and climbs (fails if it cannot).

        ``wait_s`` bounds the wait for the vehicle's first heartbeat (a ``jaxfly sitl`` process
        imports JAX and compiles its step first).
        """
        if self.wait(lambda m: m.get_type() == "HEARTBEAT", wait_s) is None:
            raise AssertionError("no heartbeat from the vehicle")
        hover = self.setpoint(x=north, y=east, z=-altitude)
        self.stream(1.0, hover)
        offboard = float(px4.MAIN_OFFBOARD)
        if self.command(px4.MAV_CMD_DO_SET_MODE, 1.0, offboard) != 0:
            raise AssertionError("OFFBOARD refused")
        if self.command(px4.MAV_CMD_COMPONENT_ARM_DISARM, 1.0) != 0:
            raise AssertionError("arming refused")
        deadline = time.monotonic() + 10.0
        while time.monotonic() < deadline:
            self.stream(0.1, hover)
            pos = self.latest.get("LOCAL_POSITION_NED")
            if (
                pos is not None
                and abs(pos.z + altitude) < 0.1
                and math.dist((pos.vx, pos.vy, pos.vz), (0, 0, 0)) < 0.2
            ):
                return
        raise AssertionError(f"did not reach {altitude} m: {self.latest.get('LOCAL_POSITION_NED')}")
