"""One MAVLink endpoint over a transport: parse, filter, count, answer; shared by bridge and sitl.

Receiving never raises on bad input. Every datagram is parsed on its own (a fresh pymavlink parser
per datagram), so a truncated frame cannot swallow the next datagram; bytes left in the parser at
the end of a datagram are a truncated frame. On a serial stream one parser persists across reads.
Everything that is not a well-formed message from an accepted system is counted in
:class:`LinkCounters` and dropped.

Sending is thread-safe (one lock around the pymavlink packer, whose sequence number is shared).
"""

from __future__ import annotations

import dataclasses
import threading
import time
from collections.abc import Iterable
from typing import Any

from pymavlink.dialects.v20 import common as mavlink

from jaxfly.hw.link import Address, SerialTransport, UdpTransport


@dataclasses.dataclass
class LinkCounters:
    """Counts of what came in and went out (written by the receiving thread only).

    Attributes:
        datagrams: Datagrams (or serial reads) received.
        messages: Well-formed messages accepted.
        bad_data: Garbage: bad prefix, bad CRC, unknown message id, undecodable payload.
        truncated: Datagrams that ended inside a frame.
        wrong_system: Well-formed messages from a system id we do not accept.
        foreign_target: Messages addressed (``target_system``) to another system.
        sent: Messages sent.
        send_failures: Messages that could not be sent (no peer yet, or the OS refused).
    """

    datagrams: int = 0
    messages: int = 0
    bad_data: int = 0
    truncated: int = 0
    wrong_system: int = 0
    foreign_target: int = 0
    sent: int = 0
    send_failures: int = 0

    def as_dict(self) -> dict[str, int]:
        """The counters as a plain dict (for logs and JSON)."""
        return dataclasses.asdict(self)


def new_parser(source_system: int = 0, source_component: int = 0) -> mavlink.MAVLink:
    """A robust pymavlink parser/packer (bad bytes become BAD_DATA messages, not exceptions)."""
    mav = mavlink.MAVLink(None, srcSystem=source_system, srcComponent=source_component)
    mav.robust_parsing = True
    return mav


class MavEndpoint:
    """Parses, filters and counts incoming MAVLink; packs and sends outgoing MAVLink.

    Peers: a datagram transport answers the peers that sent accepted messages in the last
    ``peer_timeout_s`` (at most ``max_peers``, newest first), or its default peer (``udpout``,
    ``jaxfly sitl --udp``) while none has. With ``pin_first_peer`` (the bridge), only the first
    accepted peer is answered until it has been silent for ``peer_timeout_s``.
    """

    def __init__(
        self,
        transport: UdpTransport | SerialTransport,
        source_system: int,
        source_component: int,
        accept_systems: Iterable[int] | None = None,
        pin_first_peer: bool = False,
        peer_timeout_s: float = 5.0,
        max_peers: int = 4,
    ) -> None:
        """Wraps a transport.

        Args:
            transport: An open transport.
            source_system: Our system id.
            source_component: Our component id.
            accept_systems: System ids whose messages are accepted (None: any).
            pin_first_peer: Answer only the first accepted peer (see the class docstring).
            peer_timeout_s: A peer silent this long is forgotten.
            max_peers: Most peers answered at once.
        """
        self.transport = transport
        self.source_system = source_system
        self.source_component = source_component
        self.accept_systems = None if accept_systems is None else frozenset(accept_systems)
        self.counters = LinkCounters()
        self._packer = new_parser(source_system, source_component)
        self._stream_parser = None if transport.is_datagram else new_parser()
        self._send_lock = threading.Lock()
        self._peers_lock = threading.Lock()  # the receive thread adds peers, senders read them
        self._peers: dict[Address, float] = {}
        self._pin = pin_first_peer
        self._peer_timeout_s = peer_timeout_s
        self._max_peers = max_peers

    # ---- receiving -------------------------------------------------------------------------

    def poll(self, timeout: float) -> list[mavlink.MAVLink_message]:
        """Waits up to ``timeout`` s and returns the accepted messages received."""
        accepted: list[mavlink.MAVLink_message] = []
        for data, addr in self.transport.recv(timeout):
            self.counters.datagrams += 1
            parser = self._stream_parser or new_parser()
            for msg in self._parse(parser, data):
                if self._accept(msg):
                    self._note_peer(addr)
                    accepted.append(msg)
            if self._stream_parser is None and parser.buf_len() > 0:
                self.counters.truncated += 1
        return accepted

    def _parse(self, parser: mavlink.MAVLink, data: bytes) -> list[mavlink.MAVLink_message]:
        try:
            return parser.parse_buffer(data) or []
        except Exception:  # noqa: BLE001 - any decoding failure of foreign bytes is just garbage
            self.counters.bad_data += 1
            if self._stream_parser is not None:  # resynchronise the stream on the next byte
                self._stream_parser = new_parser()
            return []

    def _accept(self, msg: mavlink.MAVLink_message) -> bool:
        if msg.get_type() == "BAD_DATA":
            self.counters.bad_data += 1
            return False
        if self.accept_systems is not None and msg.get_srcSystem() not in self.accept_systems:
            self.counters.wrong_system += 1
            return False
        target = getattr(msg, "target_system", 0)
        if target not in (0, self.source_system):
            self.counters.foreign_target += 1
            return False
        self.counters.messages += 1
        return True

    def _note_peer(self, addr: Address | None) -> None:
        if addr is None:
            return
        now = time.monotonic()
        with self._peers_lock:
            for old in [a for a, t in self._peers.items() if now - t > self._peer_timeout_s]:
                del self._peers[old]
            if self._pin and self._peers and addr not in self._peers:
                return
            self._peers[addr] = now
            if len(self._peers) > self._max_peers:
                del self._peers[min(self._peers, key=self._peers.__getitem__)]

    @property
    def peers(self) -> list[Address]:
        """Addresses answered now (empty for serial)."""
        with self._peers_lock:
            return list(self._peers)

    def set_accept_systems(self, systems: Iterable[int] | None) -> None:
        """Changes which system ids are accepted (the bridge pins the vehicle it found)."""
        self.accept_systems = None if systems is None else frozenset(systems)

    # ---- sending ---------------------------------------------------------------------------

    def send(self, msg: mavlink.MAVLink_message) -> bool:
        """Packs and sends one message to the current peers; returns True if it went out."""
        with self._send_lock:
            try:
                buf = msg.pack(self._packer)
            except Exception as err:  # noqa: BLE001 - a value out of a field's range
                raise ValueError(f"cannot pack {msg.get_type()}: {err}") from err
            self._packer.seq = (self._packer.seq + 1) % 256
            targets: list[Address | None] = self.peers if self.transport.is_datagram else []
            if not targets:
                targets = [None]  # default peer (udpout, sitl target) or the serial line
            ok = any([self.transport.send(bytes(buf), addr) for addr in targets])
        if ok:
            self.counters.sent += 1
        else:
            self.counters.send_failures += 1
        return ok

    @property
    def mav(self) -> mavlink.MAVLink:
        """The pymavlink packer, for its ``*_encode`` message constructors (not for sending)."""
        return self._packer

    def encode(self, name: str, *args: Any) -> mavlink.MAVLink_message:
        """Builds message ``name`` (e.g. ``"heartbeat"``) with pymavlink's encoder."""
        return getattr(self._packer, f"{name}_encode")(*args)

    def close(self) -> None:
        """Closes the transport."""
        self.transport.close()
