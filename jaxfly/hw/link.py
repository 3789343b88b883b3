"""Connection strings and byte transports for MAVLink: UDP (in/out) and serial.

Connection strings follow pymavlink's spelling so that the same URL works in jaxfly, pymavlink
scripts and MAVProxy:

- ``udpin:HOST:PORT``: bind HOST:PORT and answer the peer that talks first (a companion listening
  for PX4 SITL: ``udpin:0.0.0.0:14540``). PORT 0 binds an ephemeral port (tests).
- ``udpout:HOST:PORT``: send to HOST:PORT from an ephemeral local port, receive the replies.
- ``udp:HOST:PORT``: pymavlink's legacy alias of ``udpin``.
- ``serial:DEVICE[:BAUD]`` or a bare device path ``/dev/ttyTHS1[:BAUD]`` (default 921600, PX4's
  TELEM2 companion rate).

The UDP transport is our own rather than pymavlink's ``mavudp``: pymavlink's ``udpin`` sends every
packet to *every* address that ever sent it a datagram, so one stray datagram would make the
setpoint stream fan out; here the endpoint above decides whom to answer.
"""

from __future__ import annotations

import select
import socket
from typing import NamedTuple

Address = tuple[str, int]

DEFAULT_BAUD = 921600
UDP_MAX_DATAGRAM = 65535
SCHEMES = ("udpin", "udpout", "udp", "serial")


class LinkSpec(NamedTuple):
    """A parsed connection string.

    Attributes:
        scheme: ``udpin``, ``udpout`` or ``serial`` (``udp`` is normalised to ``udpin``).
        host: UDP host (bind address for udpin, destination for udpout); "" for serial.
        port: UDP port; 0 for serial.
        device: Serial device path; "" for UDP.
        baud: Serial baud rate; 0 for UDP.
    """

    scheme: str
    host: str = ""
    port: int = 0
    device: str = ""
    baud: int = 0

    def url(self) -> str:
        """The canonical connection string."""
        if self.scheme == "serial":
            return f"serial:{self.device}:{self.baud}"
        return f"{self.scheme}:{self.host}:{self.port}"


def _parse_port(text: str, url: str) -> int:
    try:
        port = int(text)
    except ValueError:
        raise ValueError(f"bad port {text!r} in {url!r}: expected an integer 0..65535") from None
    if not 0 <= port <= 65535:
        raise ValueError(f"port {port} in {url!r} out of range 0..65535")
    return port


def parse_url(url: str) -> LinkSpec:
    """Parses a MAVLink connection string (see the module docstring).

    Raises:
        ValueError: With the accepted forms, for anything else.
    """
    text = url.strip()
    forms = "udpin:HOST:PORT, udpout:HOST:PORT, serial:DEVICE[:BAUD] or /dev/DEVICE[:BAUD]"
    if text.startswith("/dev/") or text.startswith("serial:"):
        rest = text.removeprefix("serial:")
        device, _, baud_text = rest.partition(":")
        if not device:
            raise ValueError(f"missing serial device in {url!r}; expected {forms}")
        baud = DEFAULT_BAUD
        if baud_text:
            try:
                baud = int(baud_text)
            except ValueError:
                raise ValueError(f"bad baud rate {baud_text!r} in {url!r}") from None
            if baud <= 0:
                raise ValueError(f"baud rate must be > 0 in {url!r}")
        return LinkSpec("serial", device=device, baud=baud)
    scheme, _, rest = text.partition(":")
    if scheme not in SCHEMES or not rest:
        raise ValueError(f"unsupported MAVLink connection {url!r}; expected {forms}")
    host, sep, port_text = rest.rpartition(":")
    if not sep or not host:
        raise ValueError(f"missing HOST:PORT in {url!r}; expected {forms}")
    return LinkSpec("udpin" if scheme == "udp" else scheme, host, _parse_port(port_text, url))


def parse_host_port(text: str) -> Address:
    """Parses ``HOST:PORT`` (the ``--udp`` option of ``jaxfly sitl``)."""
    host, sep, port_text = text.strip().rpartition(":")
    if not sep or not host:
        raise ValueError(f"expected HOST:PORT, got {text!r}")
    return host, _parse_port(port_text, text)


class UdpTransport:
    """A UDP socket: datagrams in with their source address, datagrams out to given addresses."""

    def __init__(self, bind: Address, default_peer: Address | None = None) -> None:
        """Binds the socket.

        Args:
            bind: Local address; port 0 picks an ephemeral port.
            default_peer: Where to send before any peer has talked (``udpout``).
        """
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            self._sock.bind(bind)
        except OSError as err:
            self._sock.close()
            raise ValueError(f"cannot bind UDP {bind[0]}:{bind[1]}: {err}") from err
        self._sock.setblocking(False)
        self.default_peer = default_peer
        self.is_datagram = True

    @property
    def local_address(self) -> Address:
        """The bound (host, port); the port is the real one when 0 was asked for."""
        host, port = self._sock.getsockname()[:2]
        return host, port

    def recv(self, timeout: float) -> list[tuple[bytes, Address | None]]:
        """Waits up to ``timeout`` s, then drains every queued datagram."""
        out: list[tuple[bytes, Address | None]] = []
        try:
            ready, _, _ = select.select([self._sock], [], [], max(timeout, 0.0))
        except (OSError, ValueError):  # closed under us
            return out
        if not ready:
            return out
        for _ in range(1024):  # bounded drain
            try:
                data, addr = self._sock.recvfrom(UDP_MAX_DATAGRAM)
            except (BlockingIOError, InterruptedError):
                break
            except OSError:  # ICMP port unreachable (ECONNREFUSED) from an earlier send, or closed
                break
            out.append((data, (addr[0], addr[1])))
        return out

    def send(self, data: bytes, addr: Address | None) -> bool:
        """Sends one datagram; returns False if there is nowhere to send or the OS refused."""
        target = addr or self.default_peer
        if target is None:
            return False
        try:
            self._sock.sendto(data, target)
        except OSError:
            return False
        return True

    def close(self) -> None:
        """Closes the socket."""
        self._sock.close()


class SerialTransport:
    """A serial port through pyserial (imported here: only serial links need it)."""

    def __init__(self, device: str, baud: int) -> None:
        try:
            import serial  # pyserial: optional, only for a serial link
        except ImportError as err:
            raise ValueError("serial MAVLink links need pyserial: `pip install pyserial`") from err
        try:
            self._port = serial.Serial(device, baud, timeout=0, write_timeout=0.05)
        except (serial.SerialException, OSError) as err:
            raise ValueError(f"cannot open serial port {device} at {baud} baud: {err}") from err
        self.default_peer = None
        self.is_datagram = False
        self.local_address: Address = (device, baud)

    def recv(self, timeout: float) -> list[tuple[bytes, Address | None]]:
        """Waits up to ``timeout`` s for bytes, then returns what is buffered."""
        try:
            ready, _, _ = select.select([self._port.fileno()], [], [], max(timeout, 0.0))
            if not ready:
                return []
            data = self._port.read(self._port.in_waiting or 1)
        except (OSError, ValueError):
            return []
        return [(bytes(data), None)] if data else []

    def send(self, data: bytes, addr: Address | None) -> bool:
        """Writes the bytes; returns False on a write error or timeout."""
        del addr
        try:
            return self._port.write(data) == len(data)
        except Exception:  # noqa: BLE001 - pyserial raises several unrelated types
            return False

    def close(self) -> None:
        """Closes the port."""
        self._port.close()


def open_transport(spec: LinkSpec) -> UdpTransport | SerialTransport:
    """Opens the transport a :class:`LinkSpec` names."""
    if spec.scheme == "udpin":
        return UdpTransport((spec.host, spec.port))
    if spec.scheme == "udpout":
        return UdpTransport(("0.0.0.0", 0), default_peer=(spec.host, spec.port))
    return SerialTransport(spec.device, spec.baud)
