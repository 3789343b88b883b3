"""The safety supervisor: the finite-state machine between grounding and the planner (III-B).

Modes: ``waiting`` (no goal; building consensus), ``active`` (one goal handed to the planner),
``aborted`` (terminal: nothing is ever published again).

A goal is published only when, in ``waiting``:

1. the last ``consensus_k`` (K = 3) predictions were all valid grounding results (a cell, a valid
   projected goal with valid depth), for the *same* cell, each with confidence >= the threshold,
   and each goal inside the operating box centred on the take-off position (eq. 2:
   |x - x0| <= b_x, |y - y0| <= b_y, |z - z0| <= b_z); anything else breaks the run;
2. it is not a *nearby proposal* (closer than ``min_goal_separation_m`` to the previous goal) and
   not a *rapid update* (sooner than ``min_publish_interval_s`` after the previous publication).

The goal then stays active until the planner reports ``done``, ``rejected`` or ``failed``;
predictions meanwhile are recorded and ignored. Every step returns a ``Transition`` record with a
reason code, so every published, withheld or dropped goal can be traced afterwards.

The state is a frozen dataclass and ``supervisor_step(config, state, event)`` is a pure function.
"""

from __future__ import annotations

import dataclasses
import math

from jaxfly.grounding.pipeline import GroundingResult

WAITING, ACTIVE, ABORTED = "waiting", "active", "aborted"
PLANNER_STATUSES = ("done", "rejected", "failed")

# Actions of a transition.
PUBLISH, HOLD, REJECT, SUPPRESS = "publish", "hold", "reject", "suppress"
CLEAR, IGNORE, ABORT = "clear", "ignore", "abort"


@dataclasses.dataclass(frozen=True)
class SupervisorConfig:
    """Settings of the supervisor.

    Attributes:
        bounds_m: half-extents (b_x, b_y, b_z) of the operating box around the take-off position.
        consensus_k: consecutive same-cell valid predictions needed to publish (paper: 3).
        confidence_threshold: minimum reported confidence of each of them.
        min_goal_separation_m: a goal closer than this to the previous goal is suppressed.
        min_publish_interval_s: no goal is published sooner than this after the previous one.
    """

    bounds_m: tuple[float, float, float] = (2.0, 2.0, 1.0)
    consensus_k: int = 3
    confidence_threshold: float = 0.5
    min_goal_separation_m: float = 0.3
    min_publish_interval_s: float = 2.0

    def __post_init__(self) -> None:
        if len(self.bounds_m) != 3 or not all(math.isfinite(b) and b > 0 for b in self.bounds_m):
            raise ValueError(f"bounds_m must be three positive numbers, got {self.bounds_m}")
        if int(self.consensus_k) != self.consensus_k or self.consensus_k < 1:
            raise ValueError(f"consensus_k must be an integer >= 1, got {self.consensus_k}")
        if not 0.0 <= self.confidence_threshold <= 1.0:
            raise ValueError(
                f"confidence_threshold must be in [0, 1], got {self.confidence_threshold}"
            )
        if not (self.min_goal_separation_m >= 0 and self.min_publish_interval_s >= 0):
            raise ValueError("min_goal_separation_m and min_publish_interval_s must be >= 0")


@dataclasses.dataclass(frozen=True)
class PlannerReport:
    """The planner's verdict on the active goal: ``done``, ``rejected`` or ``failed``."""

    t: float
    status: str
    detail: str = ""

    def __post_init__(self) -> None:
        if self.status not in PLANNER_STATUSES:
            raise ValueError(f"planner status {self.status!r}; choose one of {PLANNER_STATUSES}")


@dataclasses.dataclass(frozen=True)
class Abort:
    """Stop for good (operator, failsafe or link loss)."""

    t: float
    reason: str


Vec3 = tuple[float, float, float]


@dataclasses.dataclass(frozen=True)
class SupervisorState:
    """Everything the supervisor remembers.

    Attributes:
        mode: ``waiting``, ``active`` or ``aborted``.
        origin: take-off position (x0, y0, z0), the centre of the operating box.
        streak_cell: cell of the current run of qualifying predictions (-1: none).
        streak: length of that run (capped at K).
        active_goal: the goal the planner is working on (``active`` only).
        last_goal: the most recently published goal (for nearby-proposal suppression).
        last_publish_t: when it was published.
        last_t: time of the last event (time must not run backwards).
        goals_published: how many goals were published so far (the next goal's id).
    """

    mode: str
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
        t: event time [s].
        event: ``prediction``, ``planner`` or ``abort``.
        from_mode: mode before the step.
        to_mode: mode after the step.
        action: ``publish``, ``hold``, ``reject``, ``suppress``, ``clear``, ``ignore`` or ``abort``.
        reason: a stable reason code (e.g. ``out_of_bounds``, ``consensus_building``).
        detail: free text for humans.
        streak: run length after the step.
        cell: the prediction's cell (-1 when none).
        goal: the published goal (``publish``) or the candidate goal, if any.
        goal_id: index of the published goal (``publish``), else None.
    """

    t: float
    event: str
    from_mode: str
    to_mode: str
    action: str
    reason: str
    detail: str = ""
    streak: int = 0
    cell: int = -1
    goal: Vec3 | None = None
    goal_id: int | None = None

    def to_dict(self) -> dict:
        """A JSON-ready dict."""
        out = dataclasses.asdict(self)
        out["goal"] = None if self.goal is None else list(self.goal)
        return out


def init_supervisor(takeoff_position: tuple[float, float, float]) -> SupervisorState:
    """The supervisor at take-off: the take-off position centres the operating box."""
    origin = tuple(float(x) for x in takeoff_position)
    if len(origin) != 3 or not all(math.isfinite(x) for x in origin):
        raise ValueError(f"take-off position must be three finite numbers, got {takeoff_position}")
    return SupervisorState(mode=WAITING, origin=origin)


def in_bounds(config: SupervisorConfig, origin: Vec3, goal: Vec3) -> bool:
    """Eq. 2: the goal lies in the box of half-extents ``bounds_m`` around ``origin``."""
    return all(abs(g - o) <= b for g, o, b in zip(goal, origin, config.bounds_m, strict=True))


def _distance(a: Vec3, b: Vec3) -> float:
    return math.sqrt(sum((x - y) ** 2 for x, y in zip(a, b, strict=True)))


_STAGE_REASONS = {
    "backend": "backend_failed",
    "parse": "parse_invalid",
    "not_visible": "not_visible",
    "projection": "projection_invalid",
}


def _disqualification(config: SupervisorConfig, origin: Vec3, r: GroundingResult) -> str | None:
    """Why a prediction cannot count towards consensus, or None if it qualifies."""
    if r.stage != "ok" or not r.valid:
        return _STAGE_REASONS.get(r.stage, "projection_invalid")
    if not (math.isfinite(r.confidence) and r.confidence >= config.confidence_threshold):
        return "low_confidence"
    if r.depth_m is None or not (math.isfinite(r.depth_m) and r.depth_m > 0):
        return "depth_invalid"  # defence in depth: never trust a goal without a depth reading
    if r.goal is None or len(r.goal) != 3 or not all(math.isfinite(g) for g in r.goal):
        return "goal_not_finite"
    if not in_bounds(config, origin, r.goal):
        return "out_of_bounds"
    return None


def _record(
    old: SupervisorState,
    new: SupervisorState,
    event: str,
    action: str,
    reason: str,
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


def _suppression(
    config: SupervisorConfig, state: SupervisorState, t: float, goal: Vec3
) -> tuple[str, str] | None:
    """(reason, detail) when a consensus goal must be withheld, else None."""
    if state.last_publish_t is not None:
        elapsed = t - state.last_publish_t
        if elapsed < config.min_publish_interval_s:
            return "suppressed_rapid", f"{elapsed:.2f} s since the last goal"
    if state.last_goal is not None:
        distance = _distance(goal, state.last_goal)
        if distance < config.min_goal_separation_m:
            return "suppressed_nearby", f"{distance:.2f} m from the last goal"
    return None


def _on_prediction(
    config: SupervisorConfig, state: SupervisorState, r: GroundingResult
) -> tuple[SupervisorState, Transition]:
    """A grounding result: reject it, add it to the run, or publish the run's goal."""
    t, seen = r.t, {"cell": r.cell, "goal": r.goal}
    if state.mode != WAITING:
        reason = "aborted" if state.mode == ABORTED else "goal_active"
        new = dataclasses.replace(state, last_t=t)
        return _record(state, new, "prediction", IGNORE, reason, t, **seen)
    why_not = _disqualification(config, state.origin, r)
    if why_not is not None:
        new = dataclasses.replace(state, streak_cell=-1, streak=0, last_t=t)
        return _record(state, new, "prediction", REJECT, why_not, t, detail=r.reason, **seen)
    same = r.cell == state.streak_cell
    streak = min(state.streak + 1, config.consensus_k) if same else 1
    new = dataclasses.replace(state, streak_cell=r.cell, streak=streak, last_t=t)
    if streak < config.consensus_k:
        if same:
            reason = "consensus_building"
        else:
            reason = "cell_changed" if state.streak else "consensus_started"
        detail = f"{streak}/{config.consensus_k} for cell {r.region}"
        return _record(state, new, "prediction", HOLD, reason, t, detail=detail, **seen)
    suppressed = _suppression(config, state, t, r.goal)
    if suppressed is not None:
        reason, detail = suppressed
        return _record(state, new, "prediction", SUPPRESS, reason, t, detail=detail, **seen)
    goal = tuple(float(g) for g in r.goal)
    new = dataclasses.replace(
        new,
        mode=ACTIVE,
        streak_cell=-1,
        streak=0,
        active_goal=goal,
        last_goal=goal,
        last_publish_t=t,
        goals_published=state.goals_published + 1,
    )
    return _record(
        state,
        new,
        "prediction",
        PUBLISH,
        "published",
        t,
        detail=f"cell {r.region}",
        cell=r.cell,
        goal=goal,
        goal_id=state.goals_published,
    )


def _on_planner(
    state: SupervisorState, report: PlannerReport
) -> tuple[SupervisorState, Transition]:
    """The planner's verdict ends the active goal; without one it is recorded and ignored."""
    t = report.t
    if state.mode != ACTIVE:
        new = dataclasses.replace(state, last_t=t)
        return _record(state, new, "planner", IGNORE, "no_active_goal", t, detail=report.status)
    new = dataclasses.replace(
        state, mode=WAITING, active_goal=None, streak_cell=-1, streak=0, last_t=t
    )
    reason = f"planner_{report.status}"
    return _record(
        state, new, "planner", CLEAR, reason, t, detail=report.detail, goal=state.active_goal
    )


def _on_abort(state: SupervisorState, event: Abort) -> tuple[SupervisorState, Transition]:
    """Aborts are always honoured, whatever their time stamp."""
    new = dataclasses.replace(state, mode=ABORTED, active_goal=None, streak_cell=-1, streak=0)
    return _record(
        state, new, "abort", ABORT, "aborted", event.t, detail=event.reason, goal=state.active_goal
    )


def supervisor_step(
    config: SupervisorConfig,
    state: SupervisorState,
    event: GroundingResult | PlannerReport | Abort,
) -> tuple[SupervisorState, Transition]:
    """Advances the supervisor by one event and returns the new state and its record.

    Args:
        config: the supervisor settings.
        state: the current state.
        event: a grounding result (a prediction), a planner report, or an abort.

    Returns:
        (new state, transition record). A goal is published exactly when
        ``record.action == "publish"``; it is ``record.goal``.
    """
    if isinstance(event, Abort):
        return _on_abort(state, event)
    if not isinstance(event, GroundingResult | PlannerReport):
        raise TypeError(f"unknown supervisor event {type(event).__name__}")
    t = float(event.t)
    kind = "planner" if isinstance(event, PlannerReport) else "prediction"
    if not math.isfinite(t) or (state.last_t is not None and t < state.last_t):
        # Out-of-order or corrupt time stamps must not feed a run: reset it (fail closed).
        new = dataclasses.replace(state, streak_cell=-1, streak=0)
        detail = f"t={t} after last_t={state.last_t}"
        return _record(state, new, kind, REJECT, "time_not_monotonic", t, detail=detail)
    if kind == "planner":
        return _on_planner(state, event)
    return _on_prediction(config, state, event)


def run_supervisor(
    config: SupervisorConfig, state: SupervisorState, events: list
) -> tuple[SupervisorState, list[Transition]]:
    """Feeds a sequence of events through ``supervisor_step``; returns the final state and log."""
    records = []
    for event in events:
        state, record = supervisor_step(config, state, event)
        records.append(record)
    return state, records
