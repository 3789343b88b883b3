"""The safety supervisor (paper III-B): scenarios, typed boundaries, properties, the JAX port."""

from __future__ import annotations

import math

import pytest
from hypothesis import event as note_event
from hypothesis import given, settings
from hypothesis import strategies as st

from jaxfly.grounding.pipeline import STAGES
from jaxfly.planner import Report
from jaxfly.stack.supervisor import (
    ABORTED,
    ACTIVE,
    WAITING,
    Abort,
    PlannerReport,
    SupervisorConfig,
    init_supervisor,
    run_supervisor,
    supervisor_step,
)
from jaxfly.stack.supervisor_codes import Action, ConsensusRule, Reason, Stage, code_name
from tests.supervisor_sequences import prediction

CONFIG = SupervisorConfig(
    bounds_m=(2.0, 2.0, 1.0),
    consensus_k=3,
    confidence_threshold=0.5,
    min_goal_separation_m=0.3,
    min_publish_interval_s=2.0,
)
RESET = SupervisorConfig(consensus_rule="reset")
NO_REFINE = SupervisorConfig(refine=False)
ORIGIN = (0.0, 0.0, 1.0)


def _actions(records):
    return [(code_name(r.action), code_name(r.reason)) for r in records]


def _run(events, config=CONFIG, origin=ORIGIN):
    return run_supervisor(config, init_supervisor(origin), events)


def test_three_consecutive_same_cell_predictions_publish_on_the_third():
    state, records = _run([prediction(t) for t in (0.0, 2.0, 4.0)])
    assert _actions(records) == [
        ("hold", "consensus_started"),
        ("hold", "consensus_building"),
        ("publish", "published"),
    ]
    assert records[-1].goal == (1.0, 0.0, 1.0) and records[-1].goal_id == 0
    assert state.mode == ACTIVE and state.active_goal == (1.0, 0.0, 1.0)


_BREAKERS = [  # a valid prediction that does not qualify: breaks the run under either rule
    (prediction(2.0, cell=0, region="top-left"), "cell_changed"),
    (prediction(2.0, confidence=0.4), "low_confidence"),
    (prediction(2.0, confidence=math.nan), "low_confidence"),
    (prediction(2.0, goal=(2.5, 0.0, 1.0)), "out_of_bounds"),
    (prediction(2.0, goal=(0.0, 0.0, 2.01)), "out_of_bounds"),
    (prediction(2.0, cell=9), "cell_out_of_grid"),
]
_UNGROUNDED = [  # no valid projected goal: skipped under the paper's rule, breaks under RESET
    (prediction(2.0, goal=None, valid=False, stage="projection"), "projection_invalid"),
    (prediction(2.0, goal=None, valid=False, stage="not_visible", cell=-1), "not_visible"),
    (prediction(2.0, goal=None, valid=False, stage="parse", cell=-1), "parse_invalid"),
    (prediction(2.0, goal=None, valid=False, stage="backend", cell=-1), "backend_failed"),
    (prediction(2.0, depth_m=None), "depth_invalid"),
    (prediction(2.0, depth_m=math.nan), "depth_invalid"),
    (prediction(2.0, goal=(math.inf, 0.0, 1.0)), "goal_not_finite"),
]


@pytest.mark.parametrize("config", [CONFIG, RESET], ids=["paper", "reset"])
@pytest.mark.parametrize("breaker, reason", _BREAKERS + _UNGROUNDED)
def test_what_breaks_a_run_depends_on_the_rule(config, breaker, reason):
    events = [prediction(0.0), breaker, prediction(4.0), prediction(6.0)]
    _, records = _run(events, config)
    assert code_name(records[1].reason) == reason
    if config.consensus_rule == ConsensusRule.PAPER and (breaker, reason) in _UNGROUNDED:
        # Neither counted nor breaking: the run of three completes on the third valid one.
        assert records[1].action == Action.SKIP and records[1].streak == 1
        assert [r.action for r in records[2:]] == [Action.HOLD, Action.PUBLISH]
        return
    assert all(r.action != Action.PUBLISH for r in records), _actions(records)
    _, more = _run([*events, prediction(8.0)], config)
    assert more[-1].reason == Reason.PUBLISHED


def test_paper_rule_against_reset_rule_on_a_noisy_stream():
    # A VLM that answers "not visible" every other frame still reaches consensus under the
    # paper's rule; the reset rule never does. A low-confidence answer breaks both.
    def blink(t):
        return prediction(t, goal=None, valid=False, stage="not_visible", cell=-1)

    events = [prediction(t) if t % 2 == 0 else blink(t) for t in range(6)]
    _, paper = _run(events)
    _, reset = _run(events, RESET)
    hold, skip = Action.HOLD, Action.SKIP
    assert [r.action for r in paper] == [hold, skip, hold, skip, Action.PUBLISH, skip]
    assert all(r.action != Action.PUBLISH for r in reset)
    events[3] = prediction(3.0, confidence=0.2)
    _, paper = _run(events)
    assert [code_name(r.reason) for r in paper[3:5]] == ["low_confidence", "consensus_started"]


def test_bounds_are_centred_on_the_takeoff_position():
    inside = (11.9, -6.9, 1.4)
    events = [prediction(t, goal=inside) for t in (0.0, 1.0, 2.0)]
    _, records = _run(events, origin=(10.0, -5.0, 0.5))
    assert records[-1].action == Action.PUBLISH
    _, records = _run(events, origin=(0.0, 0.0, 0.5))
    assert {r.reason for r in records} == {Reason.OUT_OF_BOUNDS}


def test_one_goal_stays_active_until_the_planner_reports():
    events = [prediction(t) for t in (0.0, 1.0, 2.0)]
    events += [prediction(t, goal=(-1.0, 1.0, 1.0)) for t in (5.0, 6.0, 7.0)]
    state, records = _run(events, NO_REFINE)
    assert [r.reason for r in records[3:]] == [Reason.GOAL_ACTIVE] * 3
    assert state.active_goal == (1.0, 0.0, 1.0)
    for status in (Report.DONE, Report.REJECTED, "failed"):
        after, record = supervisor_step(CONFIG, state, PlannerReport(8.0, status))
        assert record.action == Action.CLEAR
        assert code_name(record.reason) == f"planner_{code_name(PlannerReport(0, status).status)}"
        assert after.mode == WAITING and after.active_goal is None
        assert record.goal == (1.0, 0.0, 1.0)


def test_a_new_consensus_refines_the_active_goal_only_when_it_moved_far_enough():
    start = [prediction(t) for t in (0.0, 1.0, 2.0)]  # publishes (1, 0, 1) at t = 2
    close = [prediction(t, goal=(1.4, 0.0, 1.0)) for t in (5.0, 6.0, 7.0)]  # 0.4 m <= 0.5 m
    early = [prediction(t, goal=(1.0, 1.0, 1.0)) for t in (2.5, 3.0, 3.5)]  # < 2 s after t = 2
    far = [prediction(t, cell=2, goal=(1.0, 1.0, 1.0)) for t in (8.0, 9.0, 10.0)]
    _, records = _run(start + early)
    assert _actions(records)[-1] == ("suppress", "suppressed_rapid")
    state, records = _run(start + close + far)
    assert _actions(records)[5] == ("suppress", "refinement_too_small")
    assert _actions(records)[6] == ("hold", "cell_changed")
    assert _actions(records)[-1] == ("publish", "refined") and records[-1].goal_id == 1
    assert state.mode == ACTIVE and state.active_goal == (1.0, 1.0, 1.0)
    # The planner's report then ends the refined goal.
    state, record = supervisor_step(CONFIG, state, PlannerReport(11.0, Report.DONE))
    assert record.goal == (1.0, 1.0, 1.0) and state.mode == WAITING


def test_planner_report_without_goal_is_ignored_and_unknown_status_refused():
    state, record = supervisor_step(CONFIG, init_supervisor(ORIGIN), PlannerReport(0.0, "done"))
    assert (record.action, record.reason, state.mode) == (
        Action.IGNORE,
        Reason.NO_ACTIVE_GOAL,
        WAITING,
    )
    for status in ("maybe", Report.NONE, 7, True):
        with pytest.raises(ValueError, match="planner status|Report"):
            PlannerReport(0.0, status)


def _published_then_done(goal=(1.0, 0.0, 1.0)):
    events = [prediction(t, goal=goal) for t in (0.0, 1.0, 2.0)] + [PlannerReport(3.0, "done")]
    return _run(events)[0]


def test_nearby_proposals_are_suppressed():
    state = _published_then_done()
    near = [prediction(t, goal=(1.2, 0.1, 1.0)) for t in (10.0, 11.0, 12.0)]
    state, records = run_supervisor(CONFIG, state, near)
    assert records[-1].reason == Reason.SUPPRESSED_NEARBY and state.mode == WAITING
    far = [prediction(t, cell=0, goal=(-1.0, 1.0, 1.0)) for t in (13.0, 14.0, 15.0)]
    _, records = run_supervisor(CONFIG, state, far)
    assert records[-1].action == Action.PUBLISH


def test_rapid_updates_are_suppressed_until_the_interval_passes():
    state = _published_then_done()
    other = (-1.0, 1.0, 1.0)
    state, records = run_supervisor(
        CONFIG, state, [prediction(t, goal=other) for t in (3.1, 3.2, 3.3)]
    )
    assert records[-1].reason == Reason.SUPPRESSED_RAPID
    # The run is still three-long: the first prediction after the interval publishes.
    _, record = supervisor_step(CONFIG, state, prediction(4.5, goal=other))
    assert record.action == Action.PUBLISH and record.goal == other


def test_abort_is_terminal_and_honoured_whatever_its_time():
    state = _run([prediction(t) for t in (0, 1, 2)])[0]
    state, record = supervisor_step(CONFIG, state, Abort(-5.0, "operator"))
    assert (record.action, state.mode, state.active_goal) == (Action.ABORT, ABORTED, None)
    _, records = run_supervisor(CONFIG, state, [prediction(t) for t in (10.0, 11.0, 12.0)])
    assert {r.reason for r in records} == {Reason.ABORTED}


def test_time_running_backwards_resets_the_run():
    events = [prediction(5.0), prediction(6.0), prediction(4.0), prediction(7.0)]
    _, records = _run(events)
    assert records[2].reason == Reason.TIME_NOT_MONOTONIC
    assert records[3].reason == Reason.CONSENSUS_STARTED


def test_records_serialise_with_code_names():
    _, records = _run([prediction(t) for t in (0, 1, 2)])
    record = records[-1].to_dict()
    assert record["goal"] == [1.0, 0.0, 1.0] and record["from_mode"] == "waiting"
    assert record["to_mode"] == "active" and record["action"] == "publish"
    assert record["reason"] == "published" and record["event"] == "prediction"


def test_stage_codes_cover_the_pipelines_stages():
    assert {code_name(s) for s in Stage} == set(STAGES)


@pytest.mark.parametrize(
    "kwargs",
    [
        {"bounds_m": (1.0, 0.0, 1.0)},
        {"consensus_k": 0},
        {"consensus_k": 2.5},
        {"confidence_threshold": 1.5},
        {"min_goal_separation_m": -1.0},
        {"n_cells": 0},
        {"consensus_rule": "majority"},
        {"refine_distance_m": -0.1},
        {"refine_distance_m": math.nan},
        {"bounds_m": "2,2,1"},
        {"consensus_k": None},
        {"confidence_threshold": "high"},
        {"refine": 1},
    ],
)
def test_bad_configs_are_refused(kwargs):
    with pytest.raises(ValueError):
        SupervisorConfig(**kwargs)
    with pytest.raises(ValueError):
        init_supervisor((0.0, math.nan, 0.0))


# ---------------------------------------------------------------------------------------------
# Properties over random event sequences: mostly qualifying predictions (so runs of K form and
# get published or suppressed), some with exactly one fault, planner reports and late aborts.
_IN_BOUNDS = [
    (1.0, 0.0, 1.0),
    (1.1, 0.1, 1.0),
    (-1.5, 1.9, 1.9),
    (2.0, -2.0, 0.0),
    (-2.0, 2.0, 2.0),
    (0.0, 0.0, 1.0),
]
_FAULTS = [
    ("goal", (2.01, 0.0, 1.0)),
    ("goal", (0.0, -2.2, 1.0)),
    ("goal", (0.0, 0.0, 2.1)),
    ("goal", (0.0, 0.0, -0.01)),
    ("goal", (math.nan, 0.0, 1.0)),
    ("goal", (0.5, math.inf, 1.0)),
    ("goal", None),
    ("confidence", 0.49),
    ("confidence", math.nan),
    ("confidence", -1.0),
    ("stage", "projection"),
    ("stage", "parse"),
    ("stage", "not_visible"),
    ("stage", "backend"),
    ("valid", False),
    ("depth_m", 0.0),
    ("depth_m", math.nan),
    ("depth_m", None),
    ("depth_m", -1.0),
    ("depth_m", math.inf),
    ("cell", -1),
    ("cell", 9),
]
_GOOD = st.fixed_dictionaries(
    {
        "cell": st.sampled_from([4, 4, 4, 0]),
        "goal": st.sampled_from(_IN_BOUNDS),
        "confidence": st.sampled_from([0.5, 0.9, 1.0]),
    }
)
_DT = st.sampled_from([0.5, 1.0, 2.5])
_PREDICTIONS = st.builds(lambda dt, p: ("p", dt, p), _DT, _GOOD)
_FAULTY = st.builds(
    lambda dt, p, fault: ("p", dt, {**p, fault[0]: fault[1]}), _DT, _GOOD, st.sampled_from(_FAULTS)
)
_BACKWARDS = st.builds(lambda p: ("p", -0.3, p), _GOOD)
_REPORTS = st.builds(
    lambda dt, status: ("r", dt, status), _DT, st.sampled_from(["done", "rejected", "failed"])
)
# A segment: a prediction repeated 0..4 times (runs of K must form), then one other event.
_SEGMENTS = st.lists(
    st.tuples(
        st.integers(0, 4),
        _PREDICTIONS,
        st.one_of(_FAULTY, _FAULTY, _REPORTS, _BACKWARDS, _PREDICTIONS, st.just(("a", 0.1, None))),
    ),
    min_size=1,
    max_size=12,
)


def _materialise(segments):
    t, events = 0.0, []
    raw = [item for n, repeated, other in segments for item in [repeated] * n + [other]]
    for kind, dt, payload in raw:
        t += dt
        if kind == "p":
            events.append(prediction(t, **payload))
        elif kind == "r":
            events.append(PlannerReport(t, payload))
        elif len(events) > 30:  # aborts only late, so most sequences exercise the live FSM
            events.append(Abort(t, "test"))
    return events


def _grounded(r) -> bool:
    """Independent statement of "a valid projected goal" (paper, III-B)."""
    if r.stage != "ok" or not r.valid or r.goal is None:
        return False
    depth_ok = r.depth_m is not None and math.isfinite(r.depth_m) and r.depth_m > 0
    return depth_ok and all(math.isfinite(g) for g in r.goal)


def _qualifies(r, config: SupervisorConfig) -> bool:
    """Independent statement of what may count towards consensus (paper, III-B)."""
    if not (_grounded(r) and 0 <= r.cell < config.n_cells):
        return False
    if not (math.isfinite(r.confidence) and r.confidence >= config.confidence_threshold):
        return False
    return all(abs(g - o) <= b for g, o, b in zip(r.goal, ORIGIN, config.bounds_m, strict=True))


_PROPERTY_CONFIGS = {
    "paper": CONFIG,
    "reset": RESET,
    "paper-no-refine": NO_REFINE,
    "reset-no-refine": SupervisorConfig(consensus_rule="reset", refine=False),
}


@pytest.mark.parametrize("config", _PROPERTY_CONFIGS.values(), ids=_PROPERTY_CONFIGS.keys())
@settings(max_examples=75, deadline=None)
@given(_SEGMENTS)
def test_never_publishes_out_of_bounds_without_depth_or_without_k_in_a_row(config, raw):
    events = _materialise(raw)
    state = init_supervisor(ORIGIN)
    k, paper = config.consensus_k, config.consensus_rule == ConsensusRule.PAPER
    window, active, aborted, last_t, published, active_goal = [], False, False, None, 0, None
    for event in events:
        was_active = active
        state, record = supervisor_step(config, state, event)
        backwards = last_t is not None and event.t < last_t and not isinstance(event, Abort)
        if record.action == Action.PUBLISH:
            assert not aborted
            if was_active:  # only a refinement replaces an active goal, and only a far one
                assert config.refine and record.reason == Reason.REFINED
                assert math.dist(record.goal, active_goal) > config.refine_distance_m
            assert event.goal == record.goal and _grounded(event)
            tail = [*window, event][-k:]
            assert len(tail) == k, "published without K predictions since the last goal"
            assert all(_qualifies(p, config) for p in tail)
            assert len({p.cell for p in tail}) == 1
            window, active, active_goal, published = [], True, record.goal, published + 1
        elif isinstance(event, Abort):
            aborted, active = True, False
        elif backwards:
            window = []  # a corrupt time stamp breaks any run
        elif isinstance(event, PlannerReport):
            window, active = ([], False) if active else (window, active)
        elif not aborted and (config.refine or not active) and not (paper and not _grounded(event)):
            window.append(event)  # counted, or breaking the run (checked by the tail above)
        if not backwards:
            last_t = event.t if last_t is None else max(last_t, event.t)
        assert (state.mode == ACTIVE) == active and (state.mode == ABORTED) == aborted
    note_event(f"goals published: {min(published, 3)}")  # shown by --hypothesis-show-statistics


@settings(max_examples=50, deadline=None)
@given(st.lists(st.sampled_from([0, 4]), min_size=3, max_size=30))
def test_liveness_k_same_cell_valid_predictions_always_publish(cells):
    # Whenever K valid predictions of one cell follow each other (since the last goal ended), a
    # goal is published, or withheld as a repeat of the previous goal: never merely held.
    state, run, previous = init_supervisor(ORIGIN), 0, None
    goals = {0: (1.0, 1.0, 1.0), 4: (-1.0, -1.0, 1.0)}
    for i, cell in enumerate(cells):
        run = run + 1 if cell == previous else 1
        previous = cell
        state, record = supervisor_step(
            CONFIG, state, prediction(10.0 * i, cell=cell, goal=goals[cell])
        )
        if run >= CONFIG.consensus_k:
            assert record.action in (Action.PUBLISH, Action.SUPPRESS), record
        else:
            assert record.action == Action.HOLD, record
        if record.action == Action.PUBLISH:
            state, _ = supervisor_step(CONFIG, state, PlannerReport(10.0 * i + 1, "failed"))
            run, previous = 0, None
