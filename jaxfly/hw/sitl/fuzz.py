"""Seeded MAVLink datagrams for fault campaigns against ``jaxfly sitl`` (tests, ``bench faults``).

Random bytes; valid frames of every message with random and extreme field values (NaN, infinities,
float32's largest, any bit pattern, integer range ends), weighted towards the messages the
vehicle handles and addressed to it; and frames of the wrong length: cut, padded, doubled, or
with another payload length and a CRC that matches it.
"""

from __future__ import annotations

import math
import random
import struct
from collections.abc import Iterator
from typing import Any

from pymavlink.dialects.v20 import common as mavlink
from pymavlink.generator.mavcrc import x25crc

from jaxfly.hw.sitl import params
from jaxfly.hw.sitl.telemetry_out import DEFAULT_RATES

REBOOT = 246  # MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN
FLOATS = [0.0, -0.0, 1.0, -1.0, 0.5, 12.0, -60.0, 400.0, 1e6, -1e6, 3.4e38, -3.4e38, 1e-45,
          math.nan, math.inf, -math.inf]  # fmt: skip
INT_RANGES = {"int8_t": (-128, 127), "uint8_t": (0, 255), "int16_t": (-(2**15), 2**15 - 1),
              "uint16_t": (0, 2**16 - 1), "int32_t": (-(2**31), 2**31 - 1),
              "uint32_t": (0, 2**32 - 1), "int64_t": (-(2**63), 2**63 - 1),
              "uint64_t": (0, 2**64 - 1)}  # fmt: skip
HANDLED = ["HEARTBEAT", "COMMAND_LONG", "COMMAND_INT", "SET_POSITION_TARGET_LOCAL_NED",
           "PARAM_REQUEST_LIST", "PARAM_REQUEST_READ", "PARAM_SET", "ODOMETRY",
           "VISION_POSITION_ESTIMATE", "SET_ATTITUDE_TARGET",
           "SET_POSITION_TARGET_GLOBAL_INT"]  # fmt: skip
COMMANDS = [176, 400, 22, 21, 511, 512, 520, REBOOT, 0, 65535]
CLASSES = {cls.msgname: cls for cls in mavlink.mavlink_map.values()}


def _value(rng: random.Random, kind: str, name: str) -> object:
    if kind in ("float", "double"):
        if rng.random() < 0.2:  # any bit pattern: NaN payloads, denormals
            return struct.unpack("<f", rng.randbytes(4))[0]
        return rng.choice(FLOATS) if rng.random() < 0.7 else rng.uniform(-1e3, 1e3)
    if kind == "char":
        return (
            rng.choice([*params.PARAMS, ""]).encode() if rng.random() < 0.6 else rng.randbytes(16)
        )
    low, high = INT_RANGES[kind]
    if name == "target_system":
        return rng.choice([1, 1, 1, 0, rng.randint(low, high)])
    if name == "command":
        return rng.choice(COMMANDS)
    if name in ("type_mask", "coordinate_frame") and rng.random() < 0.5:
        return rng.choice([2496, 3527, 3576, 4095, 0, 1, 8])
    return rng.choice([low, high, 0, 1, rng.randint(low, high)])


def _random_message(rng: random.Random, cls: type) -> object:
    lengths = dict(zip(cls.ordered_fieldnames, cls.array_lengths, strict=True))
    values = []
    for name, kind in zip(cls.fieldnames, cls.fieldtypes, strict=True):
        n = lengths.get(name, 0)
        if n and kind != "char":
            values.append([_value(rng, kind, name) for _ in range(n)])
        else:
            values.append(_value(rng, kind, name))
    msg = cls(*values)
    if cls.__name__ == "MAVLink_command_long_message" and msg.command == 511 and rng.random() < 0.5:
        msg.param1 = float(rng.choice(list(DEFAULT_RATES)))  # real streams, random intervals
    return msg


def _relength(frame: bytes, rng: random.Random) -> bytes:
    """A MAVLink 2 frame with another payload length and a CRC that matches it."""
    if frame[0] != 0xFD or len(frame) < 12:
        return frame
    msgid = int.from_bytes(frame[7:10], "little")
    payload = frame[10 : 10 + frame[1]]
    n = rng.choice(
        [0, 1, max(len(payload) - 1, 0), min(len(payload) + 1, 255), rng.randint(0, 255)]
    )
    payload = (payload + rng.randbytes(255))[:n]
    header = bytes([0xFD, n]) + frame[2:10]
    crc = x25crc(header[1:] + payload)
    crc.accumulate(bytes([mavlink.mavlink_map[msgid].crc_extra]))
    return header + payload + struct.pack("<H", crc.crc)


def datagrams(rng: random.Random, packer: Any, n: int) -> Iterator[bytes]:
    """``n`` seeded datagrams, packed by ``packer`` (fewer: some random messages do not pack)."""
    others = [c for name, c in CLASSES.items() if name not in HANDLED]
    for _ in range(n):
        roll = rng.random()
        if roll < 0.2:
            yield rng.randbytes(rng.randint(0, 300))
            continue
        cls = CLASSES[rng.choice(HANDLED)] if roll < 0.75 else rng.choice(others)
        try:
            frame = bytes(_random_message(rng, cls).pack(packer))
        except (struct.error, OverflowError, TypeError, ValueError):
            continue  # not representable on the wire (e.g. a float beyond float32)
        if roll > 0.88:
            frame = rng.choice([frame[: rng.randint(0, len(frame))], frame + rng.randbytes(9),
                                _relength(frame, rng), frame * 2])  # fmt: skip
        yield frame


def finite(msg: Any) -> bool:
    """Every float field of ``msg`` finite (covariances aside: NaN there means "unknown")."""
    values = [getattr(msg, n) for n in msg.get_fieldnames() if "covariance" not in n]
    flat = [x for v in values for x in (v if isinstance(v, list) else [v])]
    return all(math.isfinite(x) for x in flat if isinstance(x, float))


def telemetry_problems(msgs: list[Any], packer: Any) -> list[str]:
    """What is wrong with received telemetry: non-finite fields, or messages that do not re-pack.

    PARAM_VALUE is left out: an INT32 parameter travels bytewise, and its float can be anything.
    """
    problems = []
    for msg in msgs:
        if msg.get_type() == "PARAM_VALUE":
            continue
        if not finite(msg):
            problems.append(f"non-finite {msg}")
        try:
            msg.pack(packer)
        except Exception as err:  # noqa: BLE001 - any packing failure is the finding
            problems.append(f"unpackable {msg.get_type()}: {err}")
    return problems


def campaign(client: Any, n: int, seed: int, burst: int = 20) -> tuple[int, list[Any]]:
    """Sends ``n`` seeded datagrams to the vehicle ``client`` talks to, ``burst`` at a time.

    Between bursts it waits up to 4 ms for the vehicle's answers (the vehicle drains its socket
    every few ms; faster, the kernel drops datagrams instead of the vehicle judging them).

    Returns:
        ``(sent, received)``: datagrams sent and the messages received meanwhile.
    """
    rng, sent, received = random.Random(seed), 0, []
    for data in datagrams(rng, client.mav, n):
        client.send_raw(data)
        sent += 1
        if sent % burst == 0:
            received += client.poll(0.004)
    return sent, received + client.collect(0.3)
