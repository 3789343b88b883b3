"""PX4's MAVLink dialect in plain numbers: custom modes, setpoint type masks, command ids.

Values are PX4's (``src/modules/commander/px4_custom_mode.h``) and MAVLink common's; they are
spelled out here rather than looked up from pymavlink so that both ends of the link (the bridge and
``jaxfly sitl``) share one table, and so that decoding never depends on pymavlink's PX4 mode map
(which mis-decoded OFFBOARD on PX4 >= 1.12 for a while, pymavlink #793).
"""

from __future__ import annotations

from typing import NamedTuple

# PX4 main modes (px4_custom_mode.h). Beware tables online with OFFBOARD = 5: it is 6.
MAIN_MANUAL = 1
MAIN_ALTCTL = 2
MAIN_POSCTL = 3
MAIN_AUTO = 4
MAIN_ACRO = 5
MAIN_OFFBOARD = 6
MAIN_STABILIZED = 7

# PX4 AUTO sub modes.
SUB_AUTO_READY = 1
SUB_AUTO_TAKEOFF = 2
SUB_AUTO_LOITER = 3
SUB_AUTO_MISSION = 4
SUB_AUTO_RTL = 5
SUB_AUTO_LAND = 6
SUB_AUTO_PRECLAND = 9


class Px4Mode(NamedTuple):
    """A PX4 flight mode as its (main, sub) custom-mode pair."""

    main: int
    sub: int = 0


# One plain registry: mode name (as pymavlink / QGC spell them) -> custom mode pair.
MODES: dict[str, Px4Mode] = {
    "MANUAL": Px4Mode(MAIN_MANUAL),
    "ALTCTL": Px4Mode(MAIN_ALTCTL),
    "POSCTL": Px4Mode(MAIN_POSCTL),
    "ACRO": Px4Mode(MAIN_ACRO),
    "OFFBOARD": Px4Mode(MAIN_OFFBOARD),
    "STABILIZED": Px4Mode(MAIN_STABILIZED),
    "AUTO.READY": Px4Mode(MAIN_AUTO, SUB_AUTO_READY),
    "AUTO.TAKEOFF": Px4Mode(MAIN_AUTO, SUB_AUTO_TAKEOFF),
    "AUTO.LOITER": Px4Mode(MAIN_AUTO, SUB_AUTO_LOITER),
    "AUTO.MISSION": Px4Mode(MAIN_AUTO, SUB_AUTO_MISSION),
    "AUTO.RTL": Px4Mode(MAIN_AUTO, SUB_AUTO_RTL),
    "AUTO.LAND": Px4Mode(MAIN_AUTO, SUB_AUTO_LAND),
    "AUTO.PRECLAND": Px4Mode(MAIN_AUTO, SUB_AUTO_PRECLAND),
}
HOLD = "AUTO.LOITER"  # PX4's "Hold" mode
LAND = "AUTO.LAND"


def encode_custom_mode(mode: Px4Mode) -> int:
    """HEARTBEAT ``custom_mode`` of a PX4 mode.

    PX4's ``union px4_custom_mode {uint16 reserved; uint8 main_mode; uint8 sub_mode}`` is read as a
    little-endian uint32, so main sits in bits 16-23 and sub in bits 24-31 (OFFBOARD = 393216).
    """
    return ((mode.main & 0xFF) << 16) | ((mode.sub & 0xFF) << 24)


def decode_custom_mode(custom_mode: int) -> Px4Mode:
    """Inverse of :func:`encode_custom_mode`. Only AUTO has sub modes that name a mode."""
    main = (int(custom_mode) >> 16) & 0xFF
    sub = (int(custom_mode) >> 24) & 0xFF
    return Px4Mode(main, sub if main == MAIN_AUTO else 0)


def mode_name(mode: Px4Mode) -> str:
    """Name of a PX4 mode, or ``UNKNOWN(main,sub)``."""
    for name, value in MODES.items():
        if value == mode:
            return name
    return f"UNKNOWN({mode.main},{mode.sub})"


def mode_from_name(name: str) -> Px4Mode:
    """Custom mode pair of a mode name (case insensitive; ``HOLD`` is an alias of AUTO.LOITER).

    Raises:
        ValueError: For an unknown name, listing the known ones.
    """
    key = name.strip().upper()
    key = {"HOLD": HOLD, "LAND": LAND, "TAKEOFF": "AUTO.TAKEOFF", "RTL": "AUTO.RTL"}.get(key, key)
    if key not in MODES:
        raise ValueError(f"unknown PX4 mode {name!r}; known: {', '.join(MODES)} (and HOLD, LAND)")
    return MODES[key]


# SET_POSITION_TARGET_LOCAL_NED type_mask bits: a set bit means "ignore this field".
IGNORE_PX = 1
IGNORE_PY = 2
IGNORE_PZ = 4
IGNORE_VX = 8
IGNORE_VY = 16
IGNORE_VZ = 32
IGNORE_AX = 64
IGNORE_AY = 128
IGNORE_AZ = 256
FORCE_SET = 512
IGNORE_YAW = 1024
IGNORE_YAW_RATE = 2048
IGNORE_POSITION = IGNORE_PX | IGNORE_PY | IGNORE_PZ
IGNORE_VELOCITY = IGNORE_VX | IGNORE_VY | IGNORE_VZ
IGNORE_ACCEL = IGNORE_AX | IGNORE_AY | IGNORE_AZ
# Position + velocity feed-forward + yaw: what RAPTOR (PX4 mc_raptor) consumes. = 2496 (0x09C0).
TYPE_MASK_POS_VEL_YAW = IGNORE_ACCEL | IGNORE_YAW_RATE

# MAVLink common ids used on both ends (spelled out so tests can read them next to the spec).
MAV_FRAME_LOCAL_NED = 1
MAV_FRAME_LOCAL_FRD = 20
MAV_FRAME_BODY_FRD = 12
MAV_FRAME_BODY_NED = 8
MAV_MODE_FLAG_CUSTOM_MODE_ENABLED = 1
MAV_MODE_FLAG_SAFETY_ARMED = 128
MAV_CMD_NAV_RETURN_TO_LAUNCH = 20
MAV_CMD_NAV_LAND = 21
MAV_CMD_NAV_TAKEOFF = 22
MAV_CMD_DO_SET_MODE = 176
MAV_CMD_COMPONENT_ARM_DISARM = 400
MAV_CMD_SET_MESSAGE_INTERVAL = 511
MAV_CMD_REQUEST_MESSAGE = 512
MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES = 520
ARM_FORCE_MAGIC = 21196  # param2 of ARM_DISARM that bypasses checks; only for tests and crashes

MAV_RESULT_NAMES: dict[int, str] = {
    0: "ACCEPTED",
    1: "TEMPORARILY_REJECTED",
    2: "DENIED",
    3: "UNSUPPORTED",
    4: "FAILED",
    5: "IN_PROGRESS",
    6: "CANCELLED",
}
