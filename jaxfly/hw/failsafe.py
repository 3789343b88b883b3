"""The bridge's failsafe: lost odometry, lost link or a supervisor abort -> hold, then land.

A pure state machine, stepped by the bridge's transmit thread at the setpoint rate:
``NOMINAL -> HOLD -> LAND``. Once it has left NOMINAL it never returns on its own (fail closed: a
link that comes back, or odometry that recovers, does not resume the mission; only an explicit
:func:`reset` after the vehicle is on the ground and disarmed does). The first trigger's reason is
kept, later ones are recorded but do not restart the hold timer.

What each phase means on the link is decided by the bridge: in HOLD it streams the frozen hold
point with zero velocity feed-forward (the vehicle keeps its offboard controller, RAPTOR on PX4's
``mc_raptor``), in LAND it commands PX4's own AUTO.LAND mode, with retries until the heartbeat
shows it.
"""

from __future__ import annotations

import enum
from typing import NamedTuple

import numpy as np


class Phase(enum.IntEnum):
    """Failsafe phase, in escalating order."""

    NOMINAL = 0
    HOLD = 1
    LAND = 2


class FailsafeConfig(NamedTuple):
    """Thresholds of the bridge failsafe.

    Attributes:
        link_timeout_s: No message at all from the vehicle for this long is a lost link. Telemetry
            arrives at >= 20 Hz, so 0.3 s is several missed messages yet well inside 0.5 s.
        odometry_timeout_s: No position telemetry for this long is lost odometry: 25 missed
            messages at 50 Hz. Tighter values false-trigger under CPU contention: a loaded
            companion showed position gaps of 0.26 s while the link itself was alive.
        heartbeat_timeout_s: No vehicle HEARTBEAT for this long is a lost link as well, even if
            other messages arrive (three missed 1 Hz heartbeats: the vehicle's state is unknown).
        hold_s: How long to hold before commanding the landing.
    """

    link_timeout_s: float = 0.3
    odometry_timeout_s: float = 0.5
    heartbeat_timeout_s: float = 3.0
    hold_s: float = 2.0


class FailsafeInputs(NamedTuple):
    """What the failsafe looks at, sampled by the bridge.

    Attributes:
        now: Monotonic time [s].
        link_age_s: Time since the last valid message from the vehicle [s] (inf if never).
        odometry_age_s: Time since the last position telemetry [s] (inf if never).
        heartbeat_age_s: Time since the vehicle's last HEARTBEAT [s] (inf if never).
        abort_reason: Non-empty if the supervisor (or the operator) asked to abort.
        engaged: True while the bridge flies the vehicle (after the OFFBOARD switch succeeded);
            before that, stale inputs are not a failsafe, they just block the switch.
        position_enu: Latest known vehicle position (ENU), frozen as the hold point.
    """

    now: float
    link_age_s: float
    odometry_age_s: float
    heartbeat_age_s: float
    abort_reason: str
    engaged: bool
    position_enu: np.ndarray


class FailsafeState(NamedTuple):
    """Failsafe state: the phase, why and since when, and the hold point (ENU)."""

    phase: Phase = Phase.NOMINAL
    reason: str = ""
    since: float = 0.0
    hold_position: np.ndarray | None = None
    events: tuple[str, ...] = ()


def trigger_reason(config: FailsafeConfig, inputs: FailsafeInputs) -> str:
    """The reason to leave NOMINAL now, or ``""``."""
    if inputs.abort_reason:
        return f"abort: {inputs.abort_reason}"
    if not inputs.engaged:
        return ""
    if inputs.link_age_s > config.link_timeout_s:
        return f"link lost ({inputs.link_age_s:.2f} s without a message)"
    if inputs.heartbeat_age_s > config.heartbeat_timeout_s:
        return f"link lost ({inputs.heartbeat_age_s:.2f} s without a heartbeat)"
    if inputs.odometry_age_s > config.odometry_timeout_s:
        return f"odometry lost ({inputs.odometry_age_s:.2f} s without position)"
    return ""


def failsafe_step(
    config: FailsafeConfig, state: FailsafeState, inputs: FailsafeInputs
) -> FailsafeState:
    """Advances the failsafe by one sample.

    Args:
        config: Thresholds.
        state: The current state.
        inputs: This sample.

    Returns:
        The next state.
    """
    reason = trigger_reason(config, inputs)
    if state.phase == Phase.NOMINAL:
        if not reason:
            return state
        hold = np.array(inputs.position_enu, dtype=np.float64, copy=True)
        return FailsafeState(Phase.HOLD, reason, inputs.now, hold, (*state.events, reason))
    events = state.events
    if reason and reason.split(" (")[0] not in {e.split(" (")[0] for e in events}:
        events = (*events, reason)
    if state.phase == Phase.HOLD and inputs.now - state.since >= config.hold_s:
        return state._replace(phase=Phase.LAND, since=inputs.now, events=(*events, "land"))
    return state._replace(events=events)


def reset() -> FailsafeState:
    """A fresh NOMINAL state (call only once the vehicle is landed and disarmed)."""
    return FailsafeState()
