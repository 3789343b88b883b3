"""The fake PX4's commander and setpoint decoding (``jaxfly.hw.sitl``), function by function.

The onboard stack is tested against ``jaxfly sitl``, so what the fake refuses is what the stack is
shown to survive: each refusal here is one PX4 makes (commander's preflight checks, the offboard
failsafe, the setpoint type masks PX4's offboard mode accepts), and each must leave the vehicle
as it was.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink

from jaxfly.hw import px4
from jaxfly.hw.sitl import commander as cmdr
from jaxfly.hw.sitl.offboard import OffboardSetpoint, Tracked, decode_setpoint, track

PARAMS = cmdr.CommanderParams()
GROUND = cmdr.Kinematics(position=np.array([1.0, 2.0, 0.0]), yaw=0.3, landed=True)
AIRBORNE = cmdr.Kinematics(position=np.array([1.0, 2.0, 1.5]), yaw=0.3, landed=False)


def _setpoint(mask: int, frame: int = px4.MAV_FRAME_LOCAL_NED, **values: float):  # noqa: ANN202
    """A SET_POSITION_TARGET_LOCAL_NED as pymavlink builds it (unset fields 0)."""
    fields = dict.fromkeys(("x", "y", "z", "vx", "vy", "vz", "yaw", "yaw_rate"), 0.0) | values
    return mavlink.MAVLink_set_position_target_local_ned_message(
        0, 1, 1, frame, mask, fields["x"], fields["y"], fields["z"], fields["vx"], fields["vy"],
        fields["vz"], 0.0, 0.0, 0.0, fields["yaw"], fields["yaw_rate"],
    )  # fmt: skip


def _streaming(now: float) -> cmdr.Commander:
    """A disarmed commander that has had offboard setpoints up to ``now``."""
    return cmdr.on_setpoint(cmdr.on_setpoint(cmdr.Commander(), now - 0.1), now)


def test_local_ned_setpoint_decodes_to_enu() -> None:
    msg = _setpoint(px4.TYPE_MASK_POS_VEL_YAW, x=1.0, y=2.0, z=-3.0, vx=0.5, vy=-0.5, vz=0.2)
    got = decode_setpoint(msg, current_yaw_enu=0.0)
    np.testing.assert_allclose(got.position, [2.0, 1.0, 3.0])  # north 1, east 2, up 3
    np.testing.assert_allclose(got.velocity, [-0.5, 0.5, -0.2])
    assert got.yaw == pytest.approx(math.pi / 2)  # NED yaw 0 faces north: ENU yaw pi/2
    assert got.yaw_rate is None  # masked out
    rate = decode_setpoint(_setpoint(px4.IGNORE_POSITION | px4.IGNORE_YAW, yaw_rate=0.5), 0.0)
    assert rate.position is None and rate.yaw is None
    assert rate.yaw_rate == pytest.approx(-0.5)  # clockwise about down: clockwise about up
    # A NaN yaw means "keep the heading" (MAVSDK sends it), not a bad setpoint.
    keep = decode_setpoint(_setpoint(px4.TYPE_MASK_POS_VEL_YAW, yaw=math.nan), 0.0)
    assert keep is not None and keep.yaw is None


@pytest.mark.parametrize(
    "mask, frame, values",
    [
        (px4.TYPE_MASK_POS_VEL_YAW | px4.IGNORE_PX, px4.MAV_FRAME_LOCAL_NED, {}),  # 2 of 3 axes
        (px4.TYPE_MASK_POS_VEL_YAW | px4.IGNORE_VZ, px4.MAV_FRAME_LOCAL_NED, {}),
        (px4.IGNORE_POSITION | px4.IGNORE_VELOCITY | px4.IGNORE_ACCEL, px4.MAV_FRAME_LOCAL_NED, {}),
        (px4.TYPE_MASK_POS_VEL_YAW, px4.MAV_FRAME_LOCAL_FRD, {}),  # not a frame PX4 takes here
        (px4.TYPE_MASK_POS_VEL_YAW, px4.MAV_FRAME_BODY_FRD, {}),
        (px4.TYPE_MASK_POS_VEL_YAW, px4.MAV_FRAME_BODY_NED, {}),  # body-frame positions
        (px4.TYPE_MASK_POS_VEL_YAW, px4.MAV_FRAME_LOCAL_NED, {"x": math.nan}),
        (px4.IGNORE_POSITION | px4.IGNORE_ACCEL, px4.MAV_FRAME_LOCAL_NED, {"vy": math.inf}),
    ],
    ids=["partial-position", "partial-velocity", "nothing", "local-frd", "body-frd",
         "body-ned-position", "nan-position", "inf-velocity"],
)  # fmt: skip
def test_setpoints_px4_would_not_use_decode_to_none(mask: int, frame: int, values: dict) -> None:
    assert decode_setpoint(_setpoint(mask, frame, **values), current_yaw_enu=0.0) is None


@pytest.mark.parametrize(
    "yaw_enu, forward, right",
    [(0.0, [1.0, 0.0, 0.0], [0.0, -1.0, 0.0]), (math.pi / 2, [0.0, 1.0, 0.0], [1.0, 0.0, 0.0])],
    ids=["facing-east", "facing-north"],
)
def test_body_ned_velocity_turns_with_the_heading(yaw_enu: float, forward, right) -> None:  # noqa: ANN001
    mask = px4.IGNORE_POSITION | px4.IGNORE_ACCEL | px4.IGNORE_YAW | px4.IGNORE_YAW_RATE

    def velocity(**values: float) -> np.ndarray:
        return decode_setpoint(_setpoint(mask, px4.MAV_FRAME_BODY_NED, **values), yaw_enu).velocity

    np.testing.assert_allclose(velocity(vx=1.0), forward, atol=1e-12)
    np.testing.assert_allclose(velocity(vy=1.0), right, atol=1e-12)
    np.testing.assert_allclose(velocity(vz=1.0), [0.0, 0.0, -1.0], atol=1e-12)  # down


def test_velocity_and_yaw_rate_streams_integrate_the_reference() -> None:
    start = Tracked(np.array([0.0, 0.0, 1.0]), np.zeros(3), yaw=math.pi - 0.05)
    stream = OffboardSetpoint(position=None, velocity=np.array([1.0, -2.0, 0.0]), yaw=None,
                              yaw_rate=1.0)  # fmt: skip
    got = track(start, stream, dt=0.1)
    np.testing.assert_allclose(got.position, [0.1, -0.2, 1.0])
    assert got.yaw == pytest.approx(-math.pi + 0.05)  # wrapped past pi
    hold = track(got, OffboardSetpoint(None, None, None, None), dt=0.1)
    np.testing.assert_allclose(hold.position, got.position)  # no velocity: the point stays
    np.testing.assert_allclose(hold.velocity, 0.0)
    assert hold.yaw == got.yaw
    jump = track(got, OffboardSetpoint(np.array([5.0, 5.0, 2.0]), None, 0.2, 3.0), dt=0.1)
    np.testing.assert_allclose(jump.position, [5.0, 5.0, 2.0])
    assert jump.yaw == 0.2  # a yaw wins over a yaw rate


def test_arming_preflight_checks_refuse_and_change_nothing() -> None:
    now = 5.0
    checks = [
        (cmdr.enter_mode(cmdr.Commander(), cmdr.OFFBOARD, GROUND, 0.0), GROUND, "no offboard"),
        (cmdr.enter_mode(cmdr.Commander(), cmdr.LAND, GROUND, 0.0), GROUND, "armable mode"),
        (cmdr.Commander(), AIRBORNE, "not landed"),
    ]
    for state, kin, reason in checks:
        got, result, why = cmdr.request_arm(state, PARAMS, True, False, kin, now)
        assert result == cmdr.RESULT_TEMPORARILY_REJECTED and reason in why
        assert got is state
        # Forced (param2 = 21196) skips the checks, as on PX4.
        forced, result, _ = cmdr.request_arm(state, PARAMS, True, True, kin, now)
        assert result == cmdr.RESULT_ACCEPTED and forced.armed and forced.armed_at == now
    armed, result, _ = cmdr.request_arm(cmdr.Commander(), PARAMS, True, False, GROUND, now)
    assert result == cmdr.RESULT_ACCEPTED and armed.armed and not armed.has_flown
    again, result, _ = cmdr.request_arm(armed, PARAMS, True, False, GROUND, now + 1.0)
    assert result == cmdr.RESULT_ACCEPTED and again is armed  # arming twice: no new arming time


def test_disarming_in_the_air_is_denied_unless_forced() -> None:
    flying = cmdr.enter_mode(cmdr.Commander(armed=True), cmdr.OFFBOARD, AIRBORNE, 0.0)
    got, result, why = cmdr.request_arm(flying, PARAMS, False, False, AIRBORNE, 1.0)
    assert result == cmdr.RESULT_DENIED and "not landed" in why and got is flying
    killed, result, _ = cmdr.request_arm(flying, PARAMS, False, True, AIRBORNE, 1.0)
    assert result == cmdr.RESULT_ACCEPTED and not killed.armed and killed.mode == cmdr.HOLD
    idle, result, _ = cmdr.request_arm(cmdr.Commander(), PARAMS, False, False, GROUND, 1.0)
    assert result == cmdr.RESULT_ACCEPTED and not idle.armed


def test_mode_requests_follow_px4s_availability() -> None:
    idle = cmdr.Commander()
    assert cmdr.request_mode(idle, PARAMS, cmdr.HOLD, GROUND, 1.0) == (idle, 0, "")  # already
    got, result, why = cmdr.request_mode(idle, PARAMS, cmdr.OFFBOARD, GROUND, 1.0)
    assert result == cmdr.RESULT_TEMPORARILY_REJECTED and "not available" in why and got is idle
    for name, reason in [("POSCTL", "no RC"), ("MANUAL", "no RC"), ("AUTO.MISSION", "jaxfly sitl")]:
        got, result, why = cmdr.request_mode(idle, PARAMS, px4.MODES[name], GROUND, 1.0)
        assert result == cmdr.RESULT_TEMPORARILY_REJECTED and reason in why and got is idle
    streaming = _streaming(1.0)
    on, result, _ = cmdr.request_mode(streaming, PARAMS, cmdr.OFFBOARD, AIRBORNE, 1.2)
    assert result == cmdr.RESULT_ACCEPTED and on.mode == cmdr.OFFBOARD and on.mode_entered == 1.2
    np.testing.assert_array_equal(on.hold_position, AIRBORNE.position)
    # The stream must still be alive: a setpoint within the 0.5 s proof of life.
    _, result, _ = cmdr.request_mode(streaming, PARAMS, cmdr.OFFBOARD, AIRBORNE, 1.6)
    assert result == cmdr.RESULT_TEMPORARILY_REJECTED
    # A gap longer than the proof of life starts a new stream.
    restarted = cmdr.on_setpoint(streaming, 3.0)
    assert restarted.setpoints_in_stream == 1 and restarted.stream_start == 3.0


@pytest.mark.parametrize("action, mode", [(0, cmdr.HOLD), (4, cmdr.LAND)], ids=["hold", "land"])
def test_lost_setpoints_in_offboard_trip_the_failsafe(action: int, mode: px4.Px4Mode) -> None:
    params = PARAMS._replace(offboard_loss_action=action)
    flying = cmdr.enter_mode(_streaming(1.0)._replace(armed=True), cmdr.OFFBOARD, AIRBORNE, 1.0)
    still, notes = cmdr.tick(flying, params, AIRBORNE, 1.0 + params.offboard_loss_s - 0.01)
    assert still.mode == cmdr.OFFBOARD and notes == []
    got, notes = cmdr.tick(flying, params, AIRBORNE, 1.0 + params.offboard_loss_s + 0.01)
    assert got.mode == mode and got.failsafe == "offboard setpoints lost" and got.armed
    assert notes == [f"Failsafe activated: no offboard, switching to {px4.mode_name(mode)}"]
    np.testing.assert_array_equal(got.hold_position, AIRBORNE.position)  # holds where it was


def test_takeoff_completes_into_hold_and_landing_disarms() -> None:
    armed, _, _ = cmdr.request_arm(cmdr.Commander(), PARAMS, True, False, GROUND, 0.0)
    climbing = cmdr.enter_mode(armed, cmdr.TAKEOFF, GROUND, 0.0)
    top = GROUND.position + [0.0, 0.0, 0.96 * PARAMS.takeoff_altitude_m]
    low = cmdr.Kinematics(GROUND.position + [0.0, 0.0, 1.0], 0.3, landed=False)
    got, notes = cmdr.tick(climbing, PARAMS, low, 1.0)
    assert got.mode == cmdr.TAKEOFF and got.has_flown and notes == []
    got, notes = cmdr.tick(got, PARAMS, cmdr.Kinematics(top, 0.3, landed=False), 2.0)
    assert got.mode == cmdr.HOLD and notes == ["Takeoff complete, holding"]
    down = cmdr.Kinematics(GROUND.position, 0.3, landed=True)
    got, notes = cmdr.tick(got, PARAMS, down, 10.0)  # touch-down: COM_DISARM_LAND starts
    assert got.armed and got.landed_since == 10.0 and notes == []
    got, notes = cmdr.tick(got, PARAMS, down, 10.0 + PARAMS.disarm_land_s)
    assert not got.armed and notes == ["Disarmed by landing"]


def test_arming_without_takeoff_disarms_after_com_disarm_prflt() -> None:
    armed, _, _ = cmdr.request_arm(cmdr.Commander(), PARAMS, True, False, GROUND, 0.0)
    got, notes = cmdr.tick(armed, PARAMS, GROUND, PARAMS.disarm_preflight_s - 0.1)
    assert got.armed and notes == []
    got, notes = cmdr.tick(armed, PARAMS, GROUND, PARAMS.disarm_preflight_s)
    assert not got.armed and got.mode == cmdr.HOLD and notes == ["Disarmed: no takeoff"]
    never = PARAMS._replace(disarm_preflight_s=-1.0)  # < 0 disables it
    got, notes = cmdr.tick(armed, never, GROUND, 1e6)
    assert got.armed and notes == []
