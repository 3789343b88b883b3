"""The safety supervisor: the finite-state machine between grounding and the planner (III-B).

Modes (:class:`Mode`): ``WAITING`` (no goal; building consensus), ``ACTIVE`` (one goal handed to
the planner), ``ABORTED`` (terminal: nothing is ever published again).

A goal is published only when:

1. the last ``consensus_k`` (K = 3) predictions that entered consensus were valid grounding
   results (a cell of the grid, a valid projected goal with valid depth), for the *same* cell,
   each with confidence >= the threshold, and each goal inside the operating box centred on the
   take-off position (eq. 2: |x - x0| <= b_x, |y - y0| <= b_y, |z - z0| <= b_z). A valid
   prediction of another cell, below the threshold, out of bounds or of a cell outside the grid
   breaks the run. A prediction without a valid projected goal (not visible, no valid depth,
   failed parse or backend) is skipped under ``ConsensusRule.PAPER`` (the paper: "only
   predictions with a valid projected goal enter the consensus process") and breaks the run
   under ``ConsensusRule.RESET``;
2. it is not a *rapid update* (sooner than ``min_publish_interval_s`` after the previous
   publication) and not a *nearby proposal* (closer than ``min_goal_separation_m`` to the
   previous goal).

The goal then stays active until the planner reports ``done``, ``rejected`` or ``failed``.
Grounding keeps running meanwhile: with ``refine``, a new consensus whose goal lies more than
``refine_distance_m`` from the active goal replaces it (reason ``REFINED``); without, predictions
are recorded and ignored. Every step returns a :class:`Transition` with integer codes
(:mod:`jaxfly.stack.supervisor_codes`, shared with the JAX port) and a reason, so every published,
withheld or dropped goal can be traced afterwards. Events of the wrong type are rejected with
``EVENT_MALFORMED``, never raised on.

This is the plain-Python reference; :mod:`jaxfly.stack.supervisor_jax` is the same machine in JAX
(tested equal on random event sequences). The state is a frozen dataclass and
``supervisor_step(config, state, event)`` is a pure function.
"""

from __future__ import annotations

import dataclasses
import math
import reprlib
from typing import NamedTuple

from jaxfly.stack.supervisor_codes import (
    PLANNER_REASONS,
    STAGE_REASONS,
    Action,
    ConsensusRule,
    EventKind,
    Mode,
    Reason,
    Stage,
    code_name,
)
from jaxfly.stack.supervisor_events import (
    Abort,
    PlannerReport,
    Prediction,
    SupervisorConfig,
    Vec3,
    as_real,
    as_vec3,
    classify,
)

WAITING, ACTIVE, ABORTED = Mode.WAITING, Mode.ACTIVE, Mode.ABORTED
PUBLISH, HOLD, SKIP, REJECT = Action.PUBLISH, Action.HOLD, Action.SKIP, Action.REJECT
SUPPRESS, CLEAR, IGNORE, ABORT = Action.SUPPRESS, Action.CLEAR, Action.IGNORE, Action.ABORT

__all__ = [
    "ABORT",
    "ABORTED",
    "ACTIVE",
    "CLEAR",
    "HOLD",
    "IGNORE",
    "PUBLISH",
    "REJECT",
    "SKIP",
    "SUPPRESS",
    "WAITING",
    "Abort",
    "PlannerReport",
    "SupervisorConfig",
    "SupervisorState",
    "Transition",
    "in_bounds",
    "init_supervisor",
    "run_supervisor",
    "supervisor_step",
]


class SupervisorState(NamedTuple):
    """Everything the supervisor remembers (immutable; ``_replace`` makes the next one).

    Attributes:
        mode: ``WAITING``, ``ACTIVE`` or ``ABORTED``.
        origin: take-off position (x0, y0, z0), the centre of the operating box.
        streak_cell: cell of the current run of qualifying predictions (-1: none).
        streak: length of that run (capped at K).
        active_goal: the goal the planner is working on (``ACTIVE`` only).
        last_goal: the most recently published goal (for nearby-proposal suppression).
        last_publish_t: when it was published.
        last_t: time of the last event (time must not run backwards).
        goals_published: how many goals were published so far (the next goal's id).
    """

    mode: Mode
    origin: Vec3
    streak_cell: int = -1
    streak: int = 0
    active_goal: Vec3 | None = None
    last_goal: Vec3 | None = None
    last_publish_t: float | None = None
    last_t: float | None = None
    goals_published: int = 0


@dataclasses.dataclass(frozen=True)
class Transition:
    """The structured record of one supervisor step.

    Attributes:
        t: event time [s] (NaN when the event had none).
        event: the event's kind.
        from_mode: mode before the step.
        to_mode: mode after the step.
        action: what the step did.
        reason: a stable reason code.
        detail: free text for humans.
        streak: run length after the step.
        cell: the prediction's cell (-1 when none).
        goal: the published goal (``PUBLISH``), the candidate or the cleared goal, if any.
        goal_id: index of the published goal (``PUBLISH``), else None.
    """

    t: float
    event: EventKind
    from_mode: Mode
    to_mode: Mode
    action: Action
    reason: Reason
    detail: str = ""
    streak: int = 0
    cell: int = -1
    goal: Vec3 | None = None
    goal_id: int | None = None

    def to_dict(self) -> dict:
        """A JSON-ready dict; codes are written as their lower-case names."""
        out = dataclasses.asdict(self)
        for key in ("event", "from_mode", "to_mode", "action", "reason"):
            out[key] = code_name(getattr(self, key))
        out["goal"] = None if self.goal is None else list(self.goal)
        return out


def init_supervisor(takeoff_position: tuple[float, float, float]) -> SupervisorState:
    """The supervisor at take-off: the take-off position centres the operating box."""
    origin = as_vec3(tuple(takeoff_position))
    if origin is None or not all(math.isfinite(x) for x in origin):
        raise ValueError(f"take-off position must be three finite numbers, got {takeoff_position}")
    return SupervisorState(mode=WAITING, origin=origin)


def in_bounds(config: SupervisorConfig, origin: Vec3, goal: Vec3) -> bool:
    """Eq. 2: the goal lies in the box of half-extents ``bounds_m`` around ``origin``."""
    return all(abs(g - o) <= b for g, o, b in zip(goal, origin, config.bounds_m, strict=True))


def _distance(a: Vec3, b: Vec3) -> float:
    return math.sqrt(sum((x - y) ** 2 for x, y in zip(a, b, strict=True)))


def _ungrounded(p: Prediction) -> Reason | None:
    """Why a prediction has no valid projected goal, or None if it has one."""
    if p.stage != Stage.OK or not p.valid:
        return STAGE_REASONS[p.stage]
    if p.depth_m is None or not (math.isfinite(p.depth_m) and p.depth_m > 0):
        return Reason.DEPTH_INVALID  # defence in depth: never trust a goal without a depth reading
    if p.goal is None or not all(math.isfinite(g) for g in p.goal):
        return Reason.GOAL_NOT_FINITE
    return None


def _disqualification(config: SupervisorConfig, origin: Vec3, p: Prediction) -> Reason | None:
    """Why a prediction with a valid projected goal cannot count towards consensus, or None."""
    if not 0 <= p.cell < config.n_cells:
        return Reason.CELL_OUT_OF_GRID
    if not (math.isfinite(p.confidence) and p.confidence >= config.confidence_threshold):
        return Reason.LOW_CONFIDENCE
    if not in_bounds(config, origin, p.goal):
        return Reason.OUT_OF_BOUNDS
    return None


def _record(
    old: SupervisorState,
    new: SupervisorState,
    event: EventKind,
    action: Action,
    reason: Reason,
    t: float,
    **extra: object,
) -> tuple[SupervisorState, Transition]:
    """Pairs the new state with the record of the step from ``old`` to ``new``."""
    record = Transition(
        t=t,
        event=event,
        from_mode=old.mode,
        to_mode=new.mode,
        action=action,
        reason=reason,
        streak=new.streak,
        **extra,
    )
    return new, record


def _broken(state: SupervisorState, **changes: object) -> SupervisorState:
    """The state with its consensus run broken."""
    return state._replace(streak_cell=-1, streak=0, **changes)


def _suppression(
    config: SupervisorConfig, state: SupervisorState, t: float, goal: Vec3
) -> tuple[Reason, str] | None:
    """(reason, detail) when a consensus goal must be withheld, else None."""
    if state.last_publish_t is not None:
        elapsed = t - state.last_publish_t
        if elapsed < config.min_publish_interval_s:
            return Reason.SUPPRESSED_RAPID, f"{elapsed:.2f} s since the last goal"
    if state.mode == ACTIVE:
        distance = _distance(goal, state.active_goal)
        if distance <= config.refine_distance_m:
            return Reason.REFINEMENT_TOO_SMALL, f"{distance:.2f} m from the active goal"
    elif state.last_goal is not None:
        distance = _distance(goal, state.last_goal)
        if distance < config.min_goal_separation_m:
            return Reason.SUPPRESSED_NEARBY, f"{distance:.2f} m from the last goal"
    return None


def _on_prediction(
    config: SupervisorConfig, state: SupervisorState, p: Prediction
) -> tuple[SupervisorState, Transition]:
    """A grounding result: skip or reject it, add it to the run, or publish the run's goal."""
    t, kind, goal = p.t, EventKind.PREDICTION, p.goal
    seen = {"cell": p.cell, "goal": goal}
    new = state._replace(last_t=t)
    if state.mode == ABORTED or (state.mode == ACTIVE and not config.refine):
        reason = Reason.ABORTED if state.mode == ABORTED else Reason.GOAL_ACTIVE
        return _record(state, new, kind, IGNORE, reason, t, **seen)
    why_not = _ungrounded(p)
    if why_not is not None and config.consensus_rule == ConsensusRule.PAPER:
        return _record(state, new, kind, SKIP, why_not, t, detail=p.reason, **seen)
    why_not = why_not or _disqualification(config, state.origin, p)
    if why_not is not None:
        return _record(state, _broken(new), kind, REJECT, why_not, t, detail=p.reason, **seen)
    same = p.cell == state.streak_cell
    streak = min(state.streak + 1, config.consensus_k) if same else 1
    new = new._replace(streak_cell=p.cell, streak=streak)
    if streak < config.consensus_k:
        if same:
            reason = Reason.CONSENSUS_BUILDING
        else:
            reason = Reason.CELL_CHANGED if state.streak else Reason.CONSENSUS_STARTED
        detail = f"{streak}/{config.consensus_k} for cell {p.region}"
        return _record(state, new, kind, HOLD, reason, t, detail=detail, **seen)
    suppressed = _suppression(config, state, t, goal)
    if suppressed is not None:
        reason, detail = suppressed
        return _record(state, new, kind, SUPPRESS, reason, t, detail=detail, **seen)
    reason = Reason.REFINED if state.mode == ACTIVE else Reason.PUBLISHED
    new = _broken(
        new,
        mode=ACTIVE,
        active_goal=goal,
        last_goal=goal,
        last_publish_t=t,
        goals_published=state.goals_published + 1,
    )
    extra = {**seen, "detail": f"cell {p.region}", "goal_id": state.goals_published}
    return _record(state, new, kind, PUBLISH, reason, t, **extra)


def _on_planner(
    state: SupervisorState, report: PlannerReport
) -> tuple[SupervisorState, Transition]:
    """The planner's verdict ends the active goal; without one it is recorded and ignored."""
    t, kind, detail = report.t, EventKind.PLANNER, report.detail
    if state.mode != ACTIVE:
        new = state._replace(last_t=t)
        detail = code_name(report.status)
        return _record(state, new, kind, IGNORE, Reason.NO_ACTIVE_GOAL, t, detail=detail)
    new = _broken(state, mode=WAITING, active_goal=None, last_t=t)
    reason = PLANNER_REASONS[report.status]
    return _record(state, new, kind, CLEAR, reason, t, detail=detail, goal=state.active_goal)


def supervisor_step(
    config: SupervisorConfig, state: SupervisorState, event: object
) -> tuple[SupervisorState, Transition]:
    """Advances the supervisor by one event and returns the new state and its record.

    Args:
        config: the supervisor settings.
        state: the current state.
        event: a grounding result (a prediction), a planner report or an abort; anything else,
            or one whose fields have the wrong types, is rejected with ``EVENT_MALFORMED``.

    Returns:
        (new state, transition record). A goal is published exactly when
        ``record.action == PUBLISH``; it is ``record.goal``.
    """
    kind, typed = classify(event)
    if kind == EventKind.ABORT:  # always honoured, whatever its time stamp
        new = _broken(state, mode=ABORTED, active_goal=None)
        extra = {"detail": typed.reason, "goal": state.active_goal}
        return _record(state, new, kind, ABORT, Reason.ABORTED, typed.t, **extra)
    if kind == EventKind.MALFORMED:
        t = as_real(getattr(event, "t", None))
        extra = {"detail": f"not a well-typed supervisor event: {reprlib.repr(event)}"}
        t = math.nan if t is None else t
        return _record(state, _broken(state), kind, REJECT, Reason.EVENT_MALFORMED, t, **extra)
    t = typed.t
    if not math.isfinite(t) or (state.last_t is not None and t < state.last_t):
        # Out-of-order or corrupt time stamps must not feed a run: reset it (fail closed).
        extra = {"detail": f"t={t} after last_t={state.last_t}"}
        return _record(state, _broken(state), kind, REJECT, Reason.TIME_NOT_MONOTONIC, t, **extra)
    if kind == EventKind.PLANNER:
        return _on_planner(state, typed)
    return _on_prediction(config, state, typed)


def run_supervisor(
    config: SupervisorConfig, state: SupervisorState, events: list
) -> tuple[SupervisorState, list[Transition]]:
    """Feeds a sequence of events through ``supervisor_step``; returns the final state and log."""
    records = []
    for event in events:
        state, record = supervisor_step(config, state, event)
        records.append(record)
    return state, records
