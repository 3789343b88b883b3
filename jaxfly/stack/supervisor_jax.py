"""The safety supervisor in JAX: the rules of :mod:`jaxfly.stack.supervisor`, jit- and vmap-able.

``step(params, carry, event) -> (carry, decision)`` is branch-free over fixed-size arrays: the
carry is O(1) (mode, origin, the current run, active and last goal, two times, a counter), modes,
actions and reasons are the integer codes of :mod:`jaxfly.stack.supervisor_codes`, and the
settings are a frozen params pytree (changing them does not recompile). Written for one vehicle;
``jax.vmap`` runs thousands, ``run`` scans a sequence.

The typed boundary holds inside the traced code: an event whose fields have the wrong dtype or
shape (a boolean confidence, a float cell), an unknown kind, stage or planner verdict, a cell
outside the grid, a NaN confidence, goal or time never publish and never raise; they get the same
reasons as in the reference. On the host, :func:`encode_event` turns any Python object (a
``GroundingResult``, ``PlannerReport``, ``Abort``, a string, None, ...) into an event without
raising, using the reference's own typing rules (:func:`jaxfly.stack.supervisor_events.classify`).

Numbers are JAX's default float (float32 unless x64 is on): give times relative to the start of
the mission, not a wall clock, so that the publish interval is resolved to well under 1 ms.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from jaxfly.planner import Report
from jaxfly.stack.supervisor_codes import (
    PLANNER_REASONS,
    STAGE_REASONS,
    Action,
    ConsensusRule,
    EventKind,
    Mode,
    Reason,
    Stage,
)
from jaxfly.stack.supervisor_events import SupervisorConfig, classify

_INT32 = np.iinfo(np.int32)


@struct.dataclass
class SupervisorParams:
    """The supervisor's settings as arrays (:class:`SupervisorConfig` explains each)."""

    bounds_m: jax.Array  # (3,) half-extents of the operating box [m]
    consensus_k: jax.Array  # int32
    confidence_threshold: jax.Array
    min_goal_separation_m: jax.Array
    min_publish_interval_s: jax.Array
    n_cells: jax.Array  # int32
    consensus_rule: jax.Array  # int32 ConsensusRule
    refine: jax.Array  # bool
    refine_distance_m: jax.Array


@struct.dataclass
class SupervisorCarry:
    """Everything the supervisor remembers (:class:`jaxfly.stack.supervisor.SupervisorState`).

    "None" is encoded as NaN for goals and -inf for times, so comparisons with them are False.
    """

    mode: jax.Array  # int32 Mode
    origin: jax.Array  # (3,) take-off position, the centre of the operating box
    streak_cell: jax.Array  # int32, -1: no run
    streak: jax.Array  # int32, capped at K
    active_goal: jax.Array  # (3,), NaN unless ACTIVE
    last_goal: jax.Array  # (3,), NaN before the first publication
    last_publish_t: jax.Array  # -inf before the first publication
    last_t: jax.Array  # -inf before the first timed event
    goals_published: jax.Array  # int32, the next goal's id


@struct.dataclass
class SupervisorEvent:
    """One event as arrays; fields a kind does not use are ignored."""

    kind: jax.Array  # int32 EventKind
    t: jax.Array  # [s]
    cell: jax.Array  # int32 (prediction)
    confidence: jax.Array  # (prediction)
    goal: jax.Array  # (3,), NaN when none (prediction)
    depth_m: jax.Array  # NaN when none (prediction)
    stage: jax.Array  # int32 Stage (prediction)
    valid: jax.Array  # bool (prediction)
    status: jax.Array  # int32 Report (planner)


@struct.dataclass
class Decision:
    """What one step did (:class:`jaxfly.stack.supervisor.Transition` without the free text)."""

    action: jax.Array  # int32 Action
    reason: jax.Array  # int32 Reason
    mode: jax.Array  # int32 Mode after the step
    streak: jax.Array  # int32 run length after the step
    publish: jax.Array  # bool: a goal goes to the planner
    goal: jax.Array  # (3,) the published goal, NaN unless ``publish``
    goal_id: jax.Array  # int32 its id, -1 unless ``publish``


def make_params(config: SupervisorConfig | None = None) -> SupervisorParams:
    """The params pytree of a (validated) :class:`SupervisorConfig`.

    The leaves are numpy arrays: cheap to build and to stack, and jit takes them as arrays.
    """
    c = SupervisorConfig() if config is None else config
    f = np.dtype(jnp.result_type(float))
    return SupervisorParams(
        bounds_m=np.asarray(c.bounds_m, f),
        consensus_k=np.asarray(c.consensus_k, np.int32),
        confidence_threshold=np.asarray(c.confidence_threshold, f),
        min_goal_separation_m=np.asarray(c.min_goal_separation_m, f),
        min_publish_interval_s=np.asarray(c.min_publish_interval_s, f),
        n_cells=np.asarray(c.n_cells, np.int32),
        consensus_rule=np.asarray(int(c.consensus_rule), np.int32),
        refine=np.asarray(c.refine, bool),
        refine_distance_m=np.asarray(c.refine_distance_m, f),
    )


def init_carry(takeoff_position: jax.Array) -> SupervisorCarry:
    """The supervisor at take-off; a non-finite take-off position starts it ``ABORTED``."""
    f = jnp.result_type(float)
    origin = jnp.reshape(jnp.asarray(takeoff_position, f), (3,))
    finite = jnp.all(jnp.isfinite(origin))
    nan3, minus_inf = jnp.full(3, jnp.nan, f), jnp.asarray(-jnp.inf, f)
    return SupervisorCarry(
        mode=jnp.where(finite, Mode.WAITING, Mode.ABORTED).astype(jnp.int32),
        origin=origin,
        streak_cell=jnp.asarray(-1, jnp.int32),
        streak=jnp.asarray(0, jnp.int32),
        active_goal=nan3,
        last_goal=nan3,
        last_publish_t=minus_inf,
        last_t=minus_inf,
        goals_published=jnp.asarray(0, jnp.int32),
    )


def _fields(event: object) -> tuple:
    """kind, t, cell, confidence, goal, depth, stage, valid, status as scalars; never raises."""
    nan, nan3 = math.nan, (math.nan,) * 3
    kind, typed = classify(event)
    if kind == EventKind.PREDICTION:
        goal = nan3 if typed.goal is None else typed.goal
        depth = nan if typed.depth_m is None else typed.depth_m
        cell = min(max(typed.cell, _INT32.min), _INT32.max)  # out of the grid either way
        conf = typed.confidence
        return kind, typed.t, cell, conf, goal, depth, typed.stage, typed.valid, Report.NONE
    if kind == EventKind.PLANNER:
        return kind, typed.t, -1, nan, nan3, nan, Stage.OK, False, typed.status
    t = typed.t if kind == EventKind.ABORT else nan
    return kind, t, -1, nan, nan3, nan, Stage.OK, False, Report.NONE


def encode_events(events: Sequence[object]) -> SupervisorEvent:
    """Any Python objects as a batch of events (leading axis ``len(events)``); never raises.

    Objects that are not well-typed supervisor events become ``EventKind.MALFORMED``.
    """
    columns = list(zip(*(_fields(e) for e in events), strict=True)) or [()] * 9
    f = np.dtype(jnp.result_type(float))
    kind, t, cell, conf, goal, depth, stage, valid, status = columns
    return SupervisorEvent(
        kind=np.asarray(kind, np.int32),
        t=np.asarray(t, f),
        cell=np.asarray(cell, np.int32),
        confidence=np.asarray(conf, f),
        goal=np.asarray(goal, f).reshape(len(events), 3),
        depth_m=np.asarray(depth, f),
        stage=np.asarray(stage, np.int32),
        valid=np.asarray(valid, bool),
        status=np.asarray(status, np.int32),
    )


def encode_event(event: object) -> SupervisorEvent:
    """One Python object as an event (see :func:`encode_events`); never raises."""
    return jax.tree.map(lambda x: x[0], encode_events([event]))


def _is_number(x: jax.Array) -> bool:
    """An integer or floating dtype (not bool): checked on the static dtype at trace time."""
    return jnp.issubdtype(x.dtype, jnp.integer) or jnp.issubdtype(x.dtype, jnp.floating)


def _typed(event: SupervisorEvent) -> bool:
    """Static check of dtypes and shapes; an event that fails it is malformed as a whole."""
    try:  # a leaf that is not an array at all (a string, None): only possible outside jit
        e = jax.tree.map(jnp.asarray, event)
    except (TypeError, ValueError):
        return False
    scalars = (e.kind, e.t, e.cell, e.confidence, e.depth_m, e.stage, e.valid, e.status)
    return (
        all(x.shape == () for x in scalars)
        and e.goal.shape == (3,)
        and all(jnp.issubdtype(x.dtype, jnp.integer) for x in (e.kind, e.cell, e.stage, e.status))
        and all(_is_number(x) for x in (e.t, e.confidence, e.depth_m, e.goal))
        and e.valid.dtype == jnp.bool_
    )


def _where(cond: jax.Array, a: object, b: object) -> object:
    return jax.tree.map(lambda x, y: jnp.where(cond, x, y), a, b)


def _first(cases: list[tuple], default: tuple) -> tuple:
    """The value of the first case whose condition holds (a priority chain of ``where``)."""
    out = default
    for cond, *value in reversed(cases):
        out = _where(cond, tuple(value), out)
    return out


def _on_prediction(
    params: SupervisorParams, carry: SupervisorCarry, e: SupervisorEvent
) -> tuple[jax.Array, jax.Array, SupervisorCarry]:
    """(action, reason, carry) for a well-formed, well-timed prediction."""
    broken = carry.replace(streak=jnp.int32(0), streak_cell=jnp.int32(-1))
    stage_ok = (e.stage == Stage.OK) & e.valid
    depth_ok = jnp.isfinite(e.depth_m) & (e.depth_m > 0)
    goal_ok = jnp.all(jnp.isfinite(e.goal))
    stage_reason = jnp.asarray(STAGE_REASONS, jnp.int32)[jnp.clip(e.stage, 0, len(Stage) - 1)]
    ungrounded_reason = jnp.where(
        stage_ok, jnp.where(depth_ok, Reason.GOAL_NOT_FINITE, Reason.DEPTH_INVALID), stage_reason
    )
    paper = params.consensus_rule == ConsensusRule.PAPER
    cell_bad = (e.cell < 0) | (e.cell >= params.n_cells)
    low_conf = ~(jnp.isfinite(e.confidence) & (e.confidence >= params.confidence_threshold))
    out_of_bounds = ~jnp.all(jnp.abs(e.goal - carry.origin) <= params.bounds_m)

    k = params.consensus_k
    same = e.cell == carry.streak_cell
    streak = jnp.where(same, jnp.minimum(carry.streak + 1, k), 1)
    counted = carry.replace(streak=streak, streak_cell=e.cell)
    changed = jnp.where(carry.streak > 0, Reason.CELL_CHANGED, Reason.CONSENSUS_STARTED)
    hold_reason = jnp.where(same, Reason.CONSENSUS_BUILDING, changed)

    active = carry.mode == Mode.ACTIVE
    rapid = e.t - carry.last_publish_t < params.min_publish_interval_s
    small = jnp.linalg.norm(e.goal - carry.active_goal) <= params.refine_distance_m
    nearby = jnp.linalg.norm(e.goal - carry.last_goal) < params.min_goal_separation_m
    too_close = jnp.where(active, Reason.REFINEMENT_TOO_SMALL, Reason.SUPPRESSED_NEARBY)
    suppress_reason = jnp.where(rapid, Reason.SUPPRESSED_RAPID, too_close)
    published = broken.replace(
        mode=jnp.int32(Mode.ACTIVE),
        active_goal=e.goal,
        last_goal=e.goal,
        last_publish_t=e.t,
        goals_published=carry.goals_published + 1,
    )
    ungrounded_action = jnp.where(paper, Action.SKIP, Action.REJECT)
    cases = [
        (carry.mode == Mode.ABORTED, Action.IGNORE, Reason.ABORTED, carry),
        (active & ~params.refine, Action.IGNORE, Reason.GOAL_ACTIVE, carry),
        (
            ~(stage_ok & depth_ok & goal_ok),
            ungrounded_action,
            ungrounded_reason,
            _where(paper, carry, broken),
        ),  # fmt: skip
        (cell_bad, Action.REJECT, Reason.CELL_OUT_OF_GRID, broken),
        (low_conf, Action.REJECT, Reason.LOW_CONFIDENCE, broken),
        (out_of_bounds, Action.REJECT, Reason.OUT_OF_BOUNDS, broken),
        (streak < k, Action.HOLD, hold_reason, counted),
        (rapid | jnp.where(active, small, nearby), Action.SUPPRESS, suppress_reason, counted),
    ]
    publish_reason = jnp.where(active, Reason.REFINED, Reason.PUBLISHED)
    return _first(cases, (Action.PUBLISH, publish_reason, published))


def step(
    params: SupervisorParams, carry: SupervisorCarry, event: SupervisorEvent
) -> tuple[SupervisorCarry, Decision]:
    """Advances the supervisor by one event (the rules of ``jaxfly.stack.supervisor``).

    Args:
        params: the settings (:func:`make_params`).
        carry: the current state (:func:`init_carry`).
        event: one event (:func:`encode_event`, or built in traced code).

    Returns:
        (new carry, decision); a goal is published exactly when ``decision.publish``.
    """
    if not _typed(event):  # wrong dtype or shape: decided at trace time, rejected at run time
        event = encode_event(None)
    e = jax.tree.map(jnp.asarray, event)
    f = carry.origin.dtype
    e = e.replace(
        t=e.t.astype(f),
        confidence=e.confidence.astype(f),
        goal=e.goal.astype(f),
        depth_m=e.depth_m.astype(f),
    )
    nan3 = jnp.full(3, jnp.nan, f)
    broken = carry.replace(streak=jnp.int32(0), streak_cell=jnp.int32(-1))
    timed = carry.replace(last_t=e.t)
    stage_known = (e.stage >= 0) & (e.stage < len(Stage))
    verdict_known = (e.status >= Report.DONE) & (e.status <= Report.FAILED)
    is_prediction, is_planner = e.kind == EventKind.PREDICTION, e.kind == EventKind.PLANNER
    well_formed = (
        (is_prediction & stage_known) | (is_planner & verdict_known) | (e.kind == EventKind.ABORT)
    )
    active = carry.mode == Mode.ACTIVE
    planner_reason = jnp.asarray(PLANNER_REASONS, jnp.int32)[jnp.clip(e.status, 0, 3)]
    cleared = timed.replace(
        mode=jnp.int32(Mode.WAITING),
        active_goal=nan3,
        streak=jnp.int32(0),
        streak_cell=jnp.int32(-1),
    )
    cases = [
        (~well_formed, Action.REJECT, Reason.EVENT_MALFORMED, broken),
        (
            e.kind == EventKind.ABORT,
            Action.ABORT,
            Reason.ABORTED,
            broken.replace(mode=jnp.int32(Mode.ABORTED), active_goal=nan3),
        ),  # fmt: skip
        (
            ~jnp.isfinite(e.t) | (e.t < carry.last_t),
            Action.REJECT,
            Reason.TIME_NOT_MONOTONIC,
            broken,
        ),
        (is_planner & ~active, Action.IGNORE, Reason.NO_ACTIVE_GOAL, timed),
        (is_planner, Action.CLEAR, planner_reason, cleared),
    ]
    action, reason, new = _first(cases, _on_prediction(params, timed, e))
    # Fixed dtypes, so the carry of a scan keeps its type whatever the case.
    new = jax.tree.map(lambda x, old: jnp.asarray(x).astype(old.dtype), new, carry)
    publish = action == Action.PUBLISH
    decision = Decision(
        action=jnp.asarray(action, jnp.int32),
        reason=jnp.asarray(reason, jnp.int32),
        mode=new.mode,
        streak=new.streak,
        publish=publish,
        goal=jnp.where(publish, e.goal, nan3),
        goal_id=jnp.where(publish, carry.goals_published, -1).astype(jnp.int32),
    )
    return new, decision


def run(
    params: SupervisorParams, carry: SupervisorCarry, events: SupervisorEvent
) -> tuple[SupervisorCarry, Decision]:
    """Steps through a sequence (leading axis of ``events``) in one ``lax.scan``.

    Returns:
        (final carry, decisions stacked along the sequence).
    """
    return jax.lax.scan(lambda c, e: step(params, c, e), carry, events)
