"""The parameter protocol basics of ``jaxfly sitl``: a small PX4 parameter table.

PARAM_REQUEST_LIST, PARAM_REQUEST_READ (by name or index) and PARAM_SET, answered with PARAM_VALUE.
Integers travel *bytewise* in the float field as PX4 does (the vehicle advertises
``MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE`` in AUTOPILOT_VERSION), so MAVSDK and QGC read them
right. The commander's behaviour reads the live values (see :func:`commander_params`).
"""

from __future__ import annotations

import math
import struct
from typing import Any, NamedTuple

from jaxfly.hw.sitl.commander import CommanderParams
from jaxfly.hw.sitl.limits import SetpointLimits

MAV_PARAM_TYPE_INT32 = 6
MAV_PARAM_TYPE_REAL32 = 9


class ParamSpec(NamedTuple):
    """One parameter: type, default, and the allowed range."""

    type: int
    default: float
    minimum: float
    maximum: float


# PX4 names and defaults (the RAPTOR notes' recommended values are documented in docs/onboard.md).
# The MPC_* and MC_YAWRATE_MAX defaults and ranges are PX4's (mc_pos_control's
# multicopter_*_params.c, mc_att_control_params.c): the limits of every offboard setpoint.
PARAMS: dict[str, ParamSpec] = {
    "COM_OF_LOSS_T": ParamSpec(MAV_PARAM_TYPE_REAL32, 1.0, 0.0, 60.0),
    "COM_OBL_RC_ACT": ParamSpec(MAV_PARAM_TYPE_INT32, 0, 0, 7),
    "COM_DISARM_LAND": ParamSpec(MAV_PARAM_TYPE_REAL32, 2.0, -1.0, 20.0),
    "COM_DISARM_PRFLT": ParamSpec(MAV_PARAM_TYPE_REAL32, 10.0, -1.0, 20.0),
    "COM_RC_IN_MODE": ParamSpec(MAV_PARAM_TYPE_INT32, 4, 0, 4),
    "COM_RCL_EXCEPT": ParamSpec(MAV_PARAM_TYPE_INT32, 4, 0, 31),
    "MIS_TAKEOFF_ALT": ParamSpec(MAV_PARAM_TYPE_REAL32, 2.5, 0.0, 100.0),
    "MPC_LAND_SPEED": ParamSpec(MAV_PARAM_TYPE_REAL32, 0.7, 0.3, 3.0),
    "MAV_SYS_ID": ParamSpec(MAV_PARAM_TYPE_INT32, 1, 1, 250),
    "MAV_FWDEXTSP": ParamSpec(MAV_PARAM_TYPE_INT32, 1, 0, 1),
    "EKF2_EV_CTRL": ParamSpec(MAV_PARAM_TYPE_INT32, 0, 0, 15),
    "EKF2_HGT_REF": ParamSpec(MAV_PARAM_TYPE_INT32, 1, 0, 3),
    "IMU_GYRO_RATEMAX": ParamSpec(MAV_PARAM_TYPE_INT32, 400, 100, 2000),
    "MPC_XY_VEL_MAX": ParamSpec(MAV_PARAM_TYPE_REAL32, 12.0, 0.0, 20.0),
    "MPC_Z_VEL_MAX_UP": ParamSpec(MAV_PARAM_TYPE_REAL32, 3.0, 0.5, 8.0),
    "MPC_Z_VEL_MAX_DN": ParamSpec(MAV_PARAM_TYPE_REAL32, 1.5, 0.5, 4.0),
    "MPC_ACC_HOR_MAX": ParamSpec(MAV_PARAM_TYPE_REAL32, 5.0, 2.0, 15.0),
    "MPC_ACC_UP_MAX": ParamSpec(MAV_PARAM_TYPE_REAL32, 4.0, 2.0, 15.0),
    "MPC_ACC_DOWN_MAX": ParamSpec(MAV_PARAM_TYPE_REAL32, 3.0, 2.0, 15.0),
    "MC_YAWRATE_MAX": ParamSpec(MAV_PARAM_TYPE_REAL32, 200.0, 0.0, 1800.0),
}


def encode_value(spec: ParamSpec, value: float) -> float:
    """The float that carries ``value`` in PARAM_VALUE (bytewise for INT32)."""
    if spec.type == MAV_PARAM_TYPE_INT32:
        return struct.unpack("<f", struct.pack("<i", int(value)))[0]
    return float(value)


def decode_value(spec: ParamSpec, wire: float, wire_type: int) -> float:
    """The value a PARAM_SET carries (bytewise INT32, or a plain float for clients that cast).

    Raises:
        ValueError: If it is not finite or outside the parameter's range.
    """
    if spec.type == MAV_PARAM_TYPE_INT32 and wire_type == MAV_PARAM_TYPE_INT32:
        value: float = struct.unpack("<i", struct.pack("<f", wire))[0]
    elif spec.type == MAV_PARAM_TYPE_INT32:
        value = float(round(wire)) if math.isfinite(wire) else float(wire)
    else:
        value = float(wire)
    if not math.isfinite(value) or not spec.minimum <= value <= spec.maximum:
        raise ValueError(f"value {value} outside [{spec.minimum}, {spec.maximum}]")
    return value


def param_name(raw: bytes | str) -> str:
    """A PARAM_* message's 16-char id as a str (NUL padding stripped)."""
    text = raw.decode("ascii", "replace") if isinstance(raw, bytes) else raw
    return text.split("\x00", 1)[0]


def defaults() -> dict[str, float]:
    """A fresh table of default values."""
    return {name: spec.default for name, spec in PARAMS.items()}


def commander_params(values: dict[str, float]) -> CommanderParams:
    """The commander's view of the live parameter values."""
    return CommanderParams(
        offboard_loss_s=values["COM_OF_LOSS_T"],
        offboard_loss_action=int(values["COM_OBL_RC_ACT"]),
        disarm_land_s=values["COM_DISARM_LAND"],
        disarm_preflight_s=values["COM_DISARM_PRFLT"],
        takeoff_altitude_m=values["MIS_TAKEOFF_ALT"],
        land_speed_m_s=values["MPC_LAND_SPEED"],
    )


def setpoint_limits(values: dict[str, float]) -> SetpointLimits:
    """The offboard reference's limits from the live parameter values (SI units)."""
    return SetpointLimits(
        xy_vel=values["MPC_XY_VEL_MAX"],
        z_vel_up=values["MPC_Z_VEL_MAX_UP"],
        z_vel_down=values["MPC_Z_VEL_MAX_DN"],
        xy_acc=values["MPC_ACC_HOR_MAX"],
        z_acc_up=values["MPC_ACC_UP_MAX"],
        z_acc_down=values["MPC_ACC_DOWN_MAX"],
        yaw_rate=math.radians(values["MC_YAWRATE_MAX"]),
    )


def param_value_fields(values: dict[str, float], name: str) -> tuple[Any, ...]:
    """The fields of the PARAM_VALUE that reports ``name`` (id, wire value, type, count, index)."""
    spec = PARAMS[name]
    wire = encode_value(spec, values[name])
    return name.encode("ascii"), wire, spec.type, len(PARAMS), list(PARAMS).index(name)


def answer(values: dict[str, float], msg: Any) -> tuple[list[str], str]:
    """Handles PARAM_REQUEST_LIST, PARAM_REQUEST_READ or PARAM_SET (which updates ``values``).

    Returns:
        ``(names, note)``: the parameters to answer with PARAM_VALUE, in order, and a STATUSTEXT
        line ("" for none): an unknown name, or why a PARAM_SET was refused (the reply then
        carries the value kept, as on PX4).
    """
    names = list(PARAMS)
    if msg.get_type() == "PARAM_REQUEST_LIST":
        return names, ""
    name = param_name(msg.param_id)
    if msg.get_type() == "PARAM_REQUEST_READ":
        if msg.param_index >= 0:
            return names[msg.param_index : msg.param_index + 1], ""
        return ([name] if name in PARAMS else []), ""
    if name not in PARAMS:
        return [], f"unknown parameter {name}"
    try:
        values[name] = decode_value(PARAMS[name], msg.param_value, msg.param_type)
    except ValueError as err:
        return [name], f"{name}: {err}"
    return [name], ""
