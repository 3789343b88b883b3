"""The fake PX4's commander and setpoint decoding (``jaxfly.hw.sitl``), function by function.

The onboard stack is tested against ``jaxfly sitl``, so what the fake refuses is what the stack is
shown to survive: each refusal here is one PX4 makes (commander's preflight checks, the offboard
failsafe, the setpoint type masks PX4's offboard mode accepts), and each must leave the vehicle
as it was.
"""

from __future__ import annotations

import math
import re

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink

from jaxfly.hw import px4
from jaxfly.hw.sitl import commander as cmdr
from jaxfly.hw.sitl.limits import SetpointLimits, SetpointRejected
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
    ],
    ids=["partial-position", "partial-velocity", "nothing", "local-frd", "body-frd",
         "body-ned-position"],
)  # fmt: skip
def test_setpoints_px4_would_not_use_decode_to_none(mask: int, frame: int, values: dict) -> None:
    assert decode_setpoint(_setpoint(mask, frame, **values), current_yaw_enu=0.0) is None


VELOCITY_ONLY = px4.IGNORE_POSITION | px4.IGNORE_ACCEL | px4.IGNORE_YAW | px4.IGNORE_YAW_RATE


@pytest.mark.parametrize(
    "mask, frame, values, reason",
    [
        (px4.TYPE_MASK_POS_VEL_YAW, px4.MAV_FRAME_LOCAL_NED, {"x": math.nan}, "x is nan"),
        (VELOCITY_ONLY, px4.MAV_FRAME_LOCAL_NED, {"vy": math.inf}, "vy is inf"),
        # Finite as a float32 but far beyond any speed: the reported 3.4e38 m/s.
        (VELOCITY_ONLY, px4.MAV_FRAME_LOCAL_NED, {"vx": 3.4e38}, "vx 3.4e+38 outside"),
        (VELOCITY_ONLY, px4.MAV_FRAME_BODY_NED, {"vx": 3.4e38, "vy": 3.4e38}, "vx 3.4e+38"),
        (VELOCITY_ONLY, px4.MAV_FRAME_LOCAL_NED, {"vz": -400.0}, "vz -400 outside"),
        # A float64 that does not fit the wire's float32 is infinite there.
        (VELOCITY_ONLY, px4.MAV_FRAME_LOCAL_NED, {"vx": 1e39}, "vx is inf"),
        (px4.TYPE_MASK_POS_VEL_YAW, px4.MAV_FRAME_LOCAL_NED, {"y": 5e3}, "y 5e+03 outside"),
        (px4.TYPE_MASK_POS_VEL_YAW, px4.MAV_FRAME_LOCAL_NED, {"z": -2e3}, "z -2e+03 outside"),
        (px4.TYPE_MASK_POS_VEL_YAW, px4.MAV_FRAME_LOCAL_NED, {"yaw": math.inf}, "yaw is inf"),
        (px4.IGNORE_POSITION | px4.IGNORE_ACCEL | px4.IGNORE_YAW, px4.MAV_FRAME_LOCAL_NED,
         {"yaw_rate": 1e6}, "yaw_rate 1e+06 outside"),
    ],
    ids=["nan-position", "inf-velocity", "huge-velocity", "huge-body-velocity", "400-m-s",
         "float64-overflow", "beyond-the-world", "above-the-ceiling", "inf-yaw", "huge-yaw-rate"],
)  # fmt: skip
def test_setpoints_with_unusable_fields_are_rejected_with_the_reason(
    mask: int, frame: int, values: dict, reason: str
) -> None:
    msg = _setpoint(mask, frame, **values)
    with pytest.raises(SetpointRejected, match=re.escape(reason)):
        decode_setpoint(msg, current_yaw_enu=0.3)
    # Fields the type mask ignores are not looked at (NaN there is the convention).
    ignored = _setpoint(px4.TYPE_MASK_POS_VEL_YAW | px4.IGNORE_VELOCITY, vx=math.nan, yaw=0.0)
    assert decode_setpoint(ignored, 0.0).velocity is None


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


UNLIMITED = SetpointLimits(1e9, 1e9, 1e9, 1e9, 1e9, 1e9, 1e9)


def test_velocity_and_yaw_rate_streams_integrate_the_reference() -> None:
    start = Tracked(np.array([0.0, 0.0, 1.0]), np.array([1.0, -2.0, 0.0]), yaw=math.pi - 0.05)
    stream = OffboardSetpoint(position=None, velocity=np.array([1.0, -2.0, 0.0]), yaw=None,
                              yaw_rate=1.0)  # fmt: skip
    got = track(start, stream, UNLIMITED, dt=0.1)
    np.testing.assert_allclose(got.position, [0.1, -0.2, 1.0])
    assert got.yaw == pytest.approx(-math.pi + 0.05)  # wrapped past pi
    hold = track(got, OffboardSetpoint(None, None, None, None), UNLIMITED, dt=0.1)
    np.testing.assert_allclose(hold.velocity, 0.0)  # no velocity: the point stays
    np.testing.assert_allclose(hold.position, got.position)
    assert hold.yaw == got.yaw
    jump = track(got, OffboardSetpoint(np.array([5.0, 5.0, 2.0]), None, 0.2, 3.0), UNLIMITED, 0.1)
    np.testing.assert_allclose(jump.position, [5.0, 5.0, 2.0])  # unlimited: there in one step
    assert jump.yaw == 0.2  # a yaw wins over a yaw rate


def _fly_reference(setpoint: OffboardSetpoint, limits: SetpointLimits, seconds: float,
                   dt: float = 0.01) -> np.ndarray:  # fmt: skip
    """The reference's (position, velocity) rows while tracking ``setpoint`` from rest."""
    ref, rows = Tracked(np.zeros(3), np.zeros(3), 0.0), []
    for _ in range(int(round(seconds / dt))):
        ref = track(ref, setpoint, limits, dt)
        rows.append(np.concatenate([ref.position, ref.velocity]))
    return np.array(rows)


def _check_within(rows: np.ndarray, limits: SetpointLimits, dt: float = 0.01) -> None:
    v = rows[:, 3:]
    assert np.hypot(v[:, 0], v[:, 1]).max() <= limits.xy_vel + 1e-9
    assert v[:, 2].max() <= limits.z_vel_up + 1e-9 and v[:, 2].min() >= -limits.z_vel_down - 1e-9
    a = np.diff(np.vstack([np.zeros(3), v]), axis=0) / dt
    assert np.hypot(a[:, 0], a[:, 1]).max() <= limits.xy_acc + 1e-6
    assert a[:, 2].max() <= limits.z_acc_up + 1e-6 and a[:, 2].min() >= -limits.z_acc_down - 1e-6


def test_fast_velocity_setpoints_are_cut_to_px4s_velocity_and_acceleration_limits() -> None:
    limits = SetpointLimits()  # PX4's defaults: 12 m/s, 3 up, 1.5 down, 5 / 4 / 3 m/s^2
    rows = _fly_reference(OffboardSetpoint(None, np.array([60.0, 80.0, 90.0]), None, 5.0),
                          limits, 5.0)  # fmt: skip
    _check_within(rows, limits)
    v = rows[-1, 3:]
    # Cut to the limits keeping the horizontal direction: 12 m/s along (0.6, 0.8), 3 m/s up.
    np.testing.assert_allclose(v, [7.2, 9.6, 3.0], atol=1e-9)
    # Reached at the acceleration limits: 12 m/s after 2.4 s at 5 m/s^2, not before.
    speed = np.hypot(rows[:, 3], rows[:, 4])
    assert speed[238] < 12.0 and speed[240] == pytest.approx(12.0)
    down = _fly_reference(OffboardSetpoint(None, np.array([0.0, 0.0, -50.0]), None, None),
                          limits, 2.0)  # fmt: skip
    _check_within(down, limits)
    assert down[-1, 5] == pytest.approx(-1.5)


def test_far_position_setpoints_are_approached_within_the_limits_without_overshoot() -> None:
    limits = SetpointLimits()
    target = np.array([100.0, -50.0, 20.0])
    rows = _fly_reference(OffboardSetpoint(target, None, 0.0, None), limits, 25.0)
    _check_within(rows, limits)
    np.testing.assert_allclose(rows[-1, :3], target, atol=1e-6)  # there, and stopped
    np.testing.assert_allclose(rows[-1, 3:], 0.0, atol=1e-6)
    # Never past the target along the way (it brakes in time; 1 mm is rounding).
    assert np.max((rows[:, :3] - target) * np.sign(target)) < 1e-3


def test_a_moving_setpoint_with_feed_forward_is_followed_without_lag() -> None:
    limits, dt = SetpointLimits(), 0.01
    ref = Tracked(np.zeros(3), np.array([1.0, 0.0, 0.0]), 0.0)
    for k in range(1, 300):  # 1 m/s along x, as the planner streams it
        sp = OffboardSetpoint(np.array([k * dt, 0.0, 0.0]), np.array([1.0, 0.0, 0.0]), 0.0, None)
        ref = track(ref, sp, limits, dt)
        np.testing.assert_allclose(ref.position, sp.position, atol=1e-9)


def test_yaw_rates_are_cut_to_mc_yawrate_max() -> None:
    limits = SetpointLimits()
    got = track(Tracked(np.zeros(3), np.zeros(3), 0.0), OffboardSetpoint(None, None, None, 30.0),
                limits, 0.01)  # fmt: skip
    assert got.yaw == pytest.approx(math.radians(200.0) * 0.01)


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
