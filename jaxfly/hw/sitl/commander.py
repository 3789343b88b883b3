"""The PX4 commander subset of ``jaxfly sitl``: modes, arming checks, the offboard failsafe.

Pure functions over a frozen :class:`Commander` state; the vehicle loop calls them with the time and
the simulated vehicle's kinematics and turns the results into MAVLink. Behaviour follows PX4's
commander where an offboard client can observe it:

- Boots in Hold (AUTO.LOITER), disarmed, on the ground.
- OFFBOARD is *available* while setpoints arrive faster than 2 Hz and within ``COM_OF_LOSS_T``;
  switching to it or arming in it is refused (TEMPORARILY_REJECTED) otherwise.
- In OFFBOARD, setpoints older than ``COM_OF_LOSS_T`` trigger the offboard-loss failsafe:
  ``COM_OBL_RC_ACT`` 4 lands, anything else holds (PX4's default "Position" falls back to Hold
  without RC, which this vehicle never has).
- Manual modes need RC and are refused.
- Disarm needs the vehicle landed unless forced (param2 = 21196); after a landing the vehicle
  disarms itself after ``COM_DISARM_LAND``, and after arming without take-off after
  ``COM_DISARM_PRFLT``.
- A crash (the vehicle's physics says which) disarms it in Hold; arming is then refused, forced
  or not, until a reboot.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from jaxfly.hw import px4

RESULT_ACCEPTED = 0
RESULT_TEMPORARILY_REJECTED = 1
RESULT_DENIED = 2
RESULT_UNSUPPORTED = 3
PROOF_OF_LIFE_S = 0.5  # PX4: offboard needs setpoints at > 2 Hz

HOLD = px4.MODES["AUTO.LOITER"]
LAND = px4.MODES["AUTO.LAND"]
TAKEOFF = px4.MODES["AUTO.TAKEOFF"]
OFFBOARD = px4.MODES["OFFBOARD"]
FLYABLE_MODES = (HOLD, LAND, TAKEOFF, OFFBOARD)


class CommanderParams(NamedTuple):
    """The PX4 parameters the commander reads (names in the docstrings of the fields' users)."""

    offboard_loss_s: float = 1.0  # COM_OF_LOSS_T
    offboard_loss_action: int = 0  # COM_OBL_RC_ACT (4 = land; else hold)
    disarm_land_s: float = 2.0  # COM_DISARM_LAND (< 0 disables)
    disarm_preflight_s: float = 10.0  # COM_DISARM_PRFLT (< 0 disables)
    takeoff_altitude_m: float = 2.5  # MIS_TAKEOFF_ALT
    land_speed_m_s: float = 0.7  # MPC_LAND_SPEED


class Kinematics(NamedTuple):
    """What the commander needs to know about the simulated vehicle (ENU)."""

    position: np.ndarray
    yaw: float
    landed: bool


class Commander(NamedTuple):
    """Commander state.

    Attributes:
        mode: Current PX4 mode.
        armed: Armed flag.
        armed_at: When it was armed [s].
        has_flown: Left the ground since arming.
        landed_since: When it last touched down (or ``inf`` while flying).
        stream_start: Start of the current run of offboard setpoints (``inf``: none).
        last_setpoint: Time of the newest offboard setpoint (``-inf``: none).
        setpoints_in_stream: Setpoints in the current run.
        hold_position: Position held in Hold / Land / Takeoff (ENU).
        hold_yaw: Heading held [rad] ENU.
        mode_entered: When the current mode was entered.
        failsafe: Reason of the last failsafe ("" if none fired).
        crashed: Why the vehicle crashed ("" if it has not).
    """

    mode: px4.Px4Mode = HOLD
    armed: bool = False
    armed_at: float = -math.inf
    has_flown: bool = False
    landed_since: float = -math.inf
    stream_start: float = math.inf
    last_setpoint: float = -math.inf
    setpoints_in_stream: int = 0
    hold_position: np.ndarray = np.zeros(3)
    hold_yaw: float = 0.0
    mode_entered: float = 0.0
    failsafe: str = ""
    crashed: str = ""


def offboard_available(cmd: Commander, params: CommanderParams, now: float) -> bool:
    """True while the offboard stream is alive: a setpoint within 0.5 s (2 Hz) and COM_OF_LOSS_T.

    One fresh setpoint suffices, as on PX4 (MAVSDK sends one, then switches at once).
    """
    age = now - cmd.last_setpoint
    return age <= min(PROOF_OF_LIFE_S, params.offboard_loss_s) and cmd.setpoints_in_stream >= 1


def on_setpoint(cmd: Commander, now: float) -> Commander:
    """Records an offboard setpoint (a gap longer than the proof of life starts a new run)."""
    if now - cmd.last_setpoint > PROOF_OF_LIFE_S:
        return cmd._replace(stream_start=now, last_setpoint=now, setpoints_in_stream=1)
    return cmd._replace(last_setpoint=now, setpoints_in_stream=cmd.setpoints_in_stream + 1)


def enter_mode(cmd: Commander, mode: px4.Px4Mode, kin: Kinematics, now: float) -> Commander:
    """Switches mode, capturing the hold point (the current pose) for the autonomous modes."""
    return cmd._replace(
        mode=mode,
        mode_entered=now,
        hold_position=np.array(kin.position, dtype=np.float64),
        hold_yaw=float(kin.yaw),
    )


def request_mode(
    cmd: Commander, params: CommanderParams, mode: px4.Px4Mode, kin: Kinematics, now: float
) -> tuple[Commander, int, str]:
    """Handles ``MAV_CMD_DO_SET_MODE``.

    Returns:
        ``(state, MAV_RESULT, reason)``; the reason is "" when accepted.
    """
    if mode == cmd.mode:
        return cmd, RESULT_ACCEPTED, ""
    if mode == OFFBOARD and not offboard_available(cmd, params, now):
        return cmd, RESULT_TEMPORARILY_REJECTED, "Switching to Offboard is currently not available"
    if mode not in FLYABLE_MODES:
        why = "no RC" if mode.main != px4.MAIN_AUTO else "not supported by jaxfly sitl"
        return cmd, RESULT_TEMPORARILY_REJECTED, f"{px4.mode_name(mode)} rejected: {why}"
    return enter_mode(cmd, mode, kin, now), RESULT_ACCEPTED, ""


def request_arm(
    cmd: Commander, params: CommanderParams, arm: bool, force: bool, kin: Kinematics, now: float
) -> tuple[Commander, int, str]:
    """Handles ``MAV_CMD_COMPONENT_ARM_DISARM`` with PX4's preflight checks.

    Returns:
        ``(state, MAV_RESULT, reason)``.
    """
    if arm:
        if cmd.armed:
            return cmd, RESULT_ACCEPTED, ""
        if cmd.crashed:
            return cmd, RESULT_DENIED, "Arming denied: crashed, reboot first"
        if not force:
            if cmd.mode == OFFBOARD and not offboard_available(cmd, params, now):
                return cmd, RESULT_TEMPORARILY_REJECTED, "Arming denied: no offboard signal"
            if cmd.mode == LAND:
                return cmd, RESULT_TEMPORARILY_REJECTED, "Arming denied: not in an armable mode"
            if not kin.landed:
                return cmd, RESULT_TEMPORARILY_REJECTED, "Arming denied: vehicle not landed"
        armed = cmd._replace(armed=True, armed_at=now, has_flown=False, landed_since=now)
        return armed, RESULT_ACCEPTED, ""
    if not cmd.armed:
        return cmd, RESULT_ACCEPTED, ""
    if not (kin.landed or force):
        return cmd, RESULT_DENIED, "Disarming denied: not landed"
    return disarm(cmd, kin, now), RESULT_ACCEPTED, ""


def disarm(cmd: Commander, kin: Kinematics, now: float) -> Commander:
    """Disarms; the vehicle falls back to Hold on the ground (as PX4 does after landing)."""
    return enter_mode(cmd._replace(armed=False, has_flown=False), HOLD, kin, now)


def crash(cmd: Commander, reason: str, kin: Kinematics, now: float) -> Commander:
    """The vehicle crashed: disarmed in Hold where it lies, the reason kept until a reboot."""
    return disarm(cmd, kin, now)._replace(crashed=reason, failsafe=f"crash: {reason}")


def tick(
    cmd: Commander, params: CommanderParams, kin: Kinematics, now: float
) -> tuple[Commander, list[str]]:
    """Advances timers: offboard loss, take-off completion, landing and auto-disarm.

    Returns:
        ``(state, messages)``: STATUSTEXT lines for what happened.
    """
    notes: list[str] = []
    if cmd.mode == OFFBOARD and now - cmd.last_setpoint > params.offboard_loss_s:
        target = LAND if params.offboard_loss_action == 4 else HOLD
        cmd = enter_mode(cmd, target, kin, now)._replace(failsafe="offboard setpoints lost")
        notes.append(f"Failsafe activated: no offboard, switching to {px4.mode_name(target)}")
    if not cmd.armed:
        return cmd, notes
    if not kin.landed:
        cmd = cmd._replace(has_flown=True, landed_since=math.inf)
    elif cmd.landed_since == math.inf:
        cmd = cmd._replace(landed_since=now)
    if cmd.mode == TAKEOFF and kin.position[2] >= cmd.hold_position[2] + 0.95 * (
        params.takeoff_altitude_m
    ):
        cmd = enter_mode(cmd, HOLD, kin, now)
        notes.append("Takeoff complete, holding")
    landed_for = now - cmd.landed_since
    if cmd.has_flown and kin.landed and 0 <= params.disarm_land_s <= landed_for:
        cmd = disarm(cmd, kin, now)
        notes.append("Disarmed by landing")
    elif not cmd.has_flown and 0 <= params.disarm_preflight_s <= now - cmd.armed_at:
        cmd = disarm(cmd, kin, now)
        notes.append("Disarmed: no takeoff")
    return cmd, notes
