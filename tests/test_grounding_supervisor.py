"""The safety supervisor (paper III-B): deterministic scenarios and hypothesis properties."""

from __future__ import annotations

import math

import pytest
from hypothesis import event as note_event
from hypothesis import given, settings
from hypothesis import strategies as st

from jaxfly.grounding.supervisor import (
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
from tests.grounding_fixtures import prediction, qualifies

CONFIG = SupervisorConfig(
    bounds_m=(2.0, 2.0, 1.0),
    consensus_k=3,
    confidence_threshold=0.5,
    min_goal_separation_m=0.3,
    min_publish_interval_s=2.0,
)
ORIGIN = (0.0, 0.0, 1.0)


def _actions(records):
    return [(r.action, r.reason) for r in records]


def test_three_consecutive_same_cell_predictions_publish_on_the_third():
    state, records = run_supervisor(
        CONFIG, init_supervisor(ORIGIN), [prediction(t) for t in (0.0, 2.0, 4.0)]
    )
    assert _actions(records) == [
        ("hold", "consensus_started"),
        ("hold", "consensus_building"),
        ("publish", "published"),
    ]
    assert records[-1].goal == (1.0, 0.0, 1.0) and records[-1].goal_id == 0
    assert state.mode == ACTIVE and state.active_goal == (1.0, 0.0, 1.0)


@pytest.mark.parametrize(
    "breaker, reason",
    [
        (prediction(2.0, cell=0, region="top-left"), "cell_changed"),
        (prediction(2.0, confidence=0.4), "low_confidence"),
        (prediction(2.0, confidence=math.nan), "low_confidence"),
        (prediction(2.0, goal=(2.5, 0.0, 1.0)), "out_of_bounds"),
        (prediction(2.0, goal=(0.0, 0.0, 2.01)), "out_of_bounds"),
        (prediction(2.0, goal=None, valid=False, stage="projection"), "projection_invalid"),
        (prediction(2.0, goal=None, valid=False, stage="not_visible"), "not_visible"),
        (prediction(2.0, goal=None, valid=False, stage="parse"), "parse_invalid"),
        (prediction(2.0, goal=None, valid=False, stage="backend"), "backend_failed"),
        (prediction(2.0, depth_m=None), "depth_invalid"),
        (prediction(2.0, depth_m=math.nan), "depth_invalid"),
        (prediction(2.0, goal=(math.inf, 0.0, 1.0)), "goal_not_finite"),
    ],
)
def test_a_broken_run_needs_three_fresh_predictions(breaker, reason):
    events = [prediction(0.0), breaker, prediction(4.0), prediction(6.0)]
    _, records = run_supervisor(CONFIG, init_supervisor(ORIGIN), events)
    assert records[1].reason == reason
    assert all(r.action != "publish" for r in records), _actions(records)
    _, more = run_supervisor(CONFIG, init_supervisor(ORIGIN), [*events, prediction(8.0)])
    assert more[-1].reason == "published"


def test_bounds_are_centred_on_the_takeoff_position():
    origin = (10.0, -5.0, 0.5)
    inside = (11.9, -6.9, 1.4)
    events = [prediction(t, goal=inside) for t in (0.0, 1.0, 2.0)]
    _, records = run_supervisor(CONFIG, init_supervisor(origin), events)
    assert records[-1].action == "publish"
    _, records = run_supervisor(CONFIG, init_supervisor((0.0, 0.0, 0.5)), events)
    assert {r.reason for r in records} == {"out_of_bounds"}


def test_one_goal_stays_active_until_the_planner_reports():
    events = [prediction(t) for t in (0.0, 1.0, 2.0)]
    events += [prediction(t, goal=(-1.0, 1.0, 1.0)) for t in (5.0, 6.0, 7.0)]
    state, records = run_supervisor(CONFIG, init_supervisor(ORIGIN), events)
    assert [r.reason for r in records[3:]] == ["goal_active"] * 3
    assert state.active_goal == (1.0, 0.0, 1.0)
    for status in ("done", "rejected", "failed"):
        after, record = supervisor_step(CONFIG, state, PlannerReport(8.0, status))
        assert (record.action, record.reason) == ("clear", f"planner_{status}")
        assert after.mode == WAITING and after.active_goal is None
        assert record.goal == (1.0, 0.0, 1.0)


def test_planner_report_without_goal_is_ignored_and_unknown_status_refused():
    state, record = supervisor_step(CONFIG, init_supervisor(ORIGIN), PlannerReport(0.0, "done"))
    assert (record.action, record.reason, state.mode) == ("ignore", "no_active_goal", WAITING)
    with pytest.raises(ValueError, match="planner status"):
        PlannerReport(0.0, "maybe")


def _published_then_done(goal=(1.0, 0.0, 1.0)):
    events = [prediction(t, goal=goal) for t in (0.0, 1.0, 2.0)] + [PlannerReport(3.0, "done")]
    return run_supervisor(CONFIG, init_supervisor(ORIGIN), events)[0]


def test_nearby_proposals_are_suppressed():
    state = _published_then_done()
    near = [prediction(t, goal=(1.2, 0.1, 1.0)) for t in (10.0, 11.0, 12.0)]
    state, records = run_supervisor(CONFIG, state, near)
    assert records[-1].reason == "suppressed_nearby" and state.mode == WAITING
    far = [prediction(t, cell=0, goal=(-1.0, 1.0, 1.0)) for t in (13.0, 14.0, 15.0)]
    _, records = run_supervisor(CONFIG, state, far)
    assert records[-1].action == "publish"


def test_rapid_updates_are_suppressed_until_the_interval_passes():
    state = _published_then_done()
    other = (-1.0, 1.0, 1.0)
    state, records = run_supervisor(
        CONFIG, state, [prediction(t, goal=other) for t in (3.1, 3.2, 3.3)]
    )
    assert records[-1].reason == "suppressed_rapid"
    # The run is still three-long: the first prediction after the interval publishes.
    _, record = supervisor_step(CONFIG, state, prediction(4.5, goal=other))
    assert record.action == "publish" and record.goal == other


def test_abort_is_terminal_and_honoured_whatever_its_time():
    state = run_supervisor(CONFIG, init_supervisor(ORIGIN), [prediction(t) for t in (0, 1, 2)])[0]
    state, record = supervisor_step(CONFIG, state, Abort(-5.0, "operator"))
    assert (record.action, state.mode, state.active_goal) == ("abort", ABORTED, None)
    _, records = run_supervisor(CONFIG, state, [prediction(t) for t in (10.0, 11.0, 12.0)])
    assert {r.reason for r in records} == {"aborted"}


def test_time_running_backwards_resets_the_run():
    events = [prediction(5.0), prediction(6.0), prediction(4.0), prediction(7.0)]
    _, records = run_supervisor(CONFIG, init_supervisor(ORIGIN), events)
    assert records[2].reason == "time_not_monotonic"
    assert records[3].reason == "consensus_started"


def test_records_serialise():
    _, records = run_supervisor(CONFIG, init_supervisor(ORIGIN), [prediction(t) for t in (0, 1, 2)])
    record = records[-1].to_dict()
    assert record["goal"] == [1.0, 0.0, 1.0] and record["from_mode"] == WAITING
    assert record["to_mode"] == ACTIVE and record["action"] == "publish"


@pytest.mark.parametrize(
    "kwargs",
    [
        {"bounds_m": (1.0, 0.0, 1.0)},
        {"consensus_k": 0},
        {"consensus_k": 2.5},
        {"confidence_threshold": 1.5},
        {"min_goal_separation_m": -1.0},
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


@settings(max_examples=300, deadline=None)
@given(_SEGMENTS)
def test_never_publishes_out_of_bounds_without_depth_or_without_k_in_a_row(raw):
    events = _materialise(raw)
    state = init_supervisor(ORIGIN)
    k, bounds, thr = CONFIG.consensus_k, CONFIG.bounds_m, CONFIG.confidence_threshold
    window, active, aborted, last_t, published = [], False, False, None, 0
    for event in events:
        was_active = active
        state, record = supervisor_step(CONFIG, state, event)
        assert record.reason and record.from_mode in (WAITING, ACTIVE, ABORTED)
        backwards = last_t is not None and event.t < last_t and not isinstance(event, Abort)
        if record.action == "publish":
            assert not was_active and not aborted
            assert event.goal == record.goal
            assert all(abs(g - o) <= b for g, o, b in zip(record.goal, ORIGIN, bounds, strict=True))
            assert event.depth_m is not None and math.isfinite(event.depth_m)
            assert event.depth_m > 0
            tail = [*window, event][-k:]
            assert len(tail) == k, "published without K predictions since the last goal"
            assert all(qualifies(p, ORIGIN, bounds, thr) for p in tail)
            assert len({p.cell for p in tail}) == 1
            window, active, published = [], True, published + 1
        elif isinstance(event, Abort):
            aborted, active = True, False
        elif backwards:
            window = []  # a corrupt time stamp breaks any run
        elif isinstance(event, PlannerReport) and active:
            window, active = [], False
        elif not active and not aborted and not isinstance(event, PlannerReport):
            window.append(event)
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
            assert record.action in ("publish", "suppress"), record
        else:
            assert record.action == "hold", record
        if record.action == "publish":
            state, _ = supervisor_step(CONFIG, state, PlannerReport(10.0 * i + 1, "failed"))
            run, previous = 0, None
