"""The safety supervisor's typed boundaries (both versions); the JAX port against the reference."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxfly.stack import supervisor_jax as sj
from jaxfly.stack.supervisor import (
    ABORTED,
    WAITING,
    SupervisorConfig,
    init_supervisor,
    run_supervisor,
)
from jaxfly.stack.supervisor_codes import Action, Reason, code_name
from tests import supervisor_sequences as seqs
from tests.supervisor_sequences import prediction

CONFIG = SupervisorConfig()
RESET = SupervisorConfig(consensus_rule="reset")
ORIGIN = (0.0, 0.0, 1.0)


_step = jax.jit(sj.step)


# ---------------------------------------------------------------------------------------------
# The typed boundary: wrong values and wrong types never publish and never raise.
_BAD_PREDICTIONS = [
    ({"cell": -1}, "cell_out_of_grid"),
    ({"cell": 9}, "cell_out_of_grid"),
    ({"cell": True}, "event_malformed"),
    ({"cell": 4.0}, "event_malformed"),
    ({"cell": None}, "event_malformed"),
    ({"confidence": True}, "event_malformed"),
    ({"confidence": np.bool_(True)}, "event_malformed"),
    ({"confidence": "high"}, "event_malformed"),
    ({"confidence": None}, "event_malformed"),
    ({"confidence": math.inf}, "low_confidence"),
    ({"goal": (math.nan, 0.0, 1.0)}, "goal_not_finite"),
    ({"goal": ("a", 0.0, 1.0)}, "event_malformed"),
    ({"goal": (1.0, 0.0)}, "event_malformed"),
    ({"depth_m": "2"}, "event_malformed"),
    ({"stage": "weird"}, "event_malformed"),
    ({"valid": None}, "event_malformed"),
]
_NOT_EVENTS = ["go to the bin", None, 3, {"cell": 4}, (1.0, 0.0, 1.0)]


def _boundary_cases():
    cases = [([prediction(t, **fields) for t in (0.0, 1.0, 2.0)], reason)
             for fields, reason in _BAD_PREDICTIONS]  # fmt: skip
    cases += [([prediction(0.0), prediction(1.0), junk], "event_malformed") for junk in _NOT_EVENTS]
    cases.append(([prediction(0.0), prediction(1.0), prediction("x")], "event_malformed"))
    return cases


@pytest.mark.parametrize("events, reason", _boundary_cases())
def test_wrong_fields_and_non_events_never_publish_and_never_raise(events, reason):
    # The third event would complete a run of three; it is rejected with its reason instead.
    for config in (CONFIG, RESET):
        state, records = run_supervisor(config, init_supervisor(ORIGIN), events)
        assert code_name(records[-1].reason) == reason and records[-1].action != Action.PUBLISH
        assert state.mode == WAITING and state.active_goal is None
        # The JAX port: the same objects through its encoder, one jitted step each.
        params, carry = sj.make_params(config), sj.init_carry(jnp.asarray(ORIGIN))
        for event in events:
            carry, decision = _step(params, carry, sj.encode_event(event))
        assert code_name(Reason(int(decision.reason))) == reason and not bool(decision.publish)
        assert int(carry.mode) == WAITING


def _traced_event(**fields):
    base = {"kind": jnp.int32(0), "t": jnp.float32(2.0), "cell": jnp.int32(4),
            "confidence": jnp.float32(0.9), "goal": jnp.asarray([1.0, 0.0, 1.0]),
            "depth_m": jnp.float32(2.0), "stage": jnp.int32(0), "valid": jnp.asarray(True),
            "status": jnp.int32(0)}  # fmt: skip
    return sj.SupervisorEvent(**{**base, **fields})


@pytest.mark.parametrize(
    "fields, reason",
    [
        ({}, Reason.PUBLISHED),  # the control: a third good prediction publishes
        ({"confidence": jnp.asarray(True)}, Reason.EVENT_MALFORMED),  # bool dtype
        ({"cell": jnp.float32(4.0)}, Reason.EVENT_MALFORMED),  # float dtype
        ({"goal": jnp.zeros(2)}, Reason.EVENT_MALFORMED),  # wrong shape
        ({"cell": jnp.int32(9)}, Reason.CELL_OUT_OF_GRID),
        ({"cell": jnp.int32(-1)}, Reason.CELL_OUT_OF_GRID),
        ({"kind": jnp.int32(7)}, Reason.EVENT_MALFORMED),
        ({"stage": jnp.int32(9)}, Reason.EVENT_MALFORMED),
        ({"kind": jnp.int32(1), "status": jnp.int32(0)}, Reason.EVENT_MALFORMED),
        ({"confidence": jnp.float32(jnp.nan)}, Reason.LOW_CONFIDENCE),
        ({"goal": jnp.asarray([jnp.nan, 0.0, 1.0])}, Reason.GOAL_NOT_FINITE),
        ({"t": jnp.float32(jnp.nan)}, Reason.TIME_NOT_MONOTONIC),
    ],
)
def test_the_jax_step_checks_dtypes_shapes_and_ranges_inside_jit(fields, reason):
    params, carry = sj.make_params(CONFIG), sj.init_carry(jnp.asarray(ORIGIN))
    for t in (0.0, 1.0):
        carry, _ = _step(params, carry, _traced_event(t=jnp.float32(t)))
    carry, decision = _step(params, carry, _traced_event(**fields))
    assert Reason(int(decision.reason)) == reason
    assert bool(decision.publish) == (reason == Reason.PUBLISHED)


# ---------------------------------------------------------------------------------------------
# The JAX port against the reference, and its transforms.
N_SEQUENCES = 10_000  # 1e5: python -m tests.supervisor_sequences 100000 (docs/grounding.md)


@pytest.fixture(scope="module")
def batch():
    """Random cases and the JAX port's traces of them (one vmapped, jitted scan)."""
    configs, origins, sequences = seqs.random_batch(N_SEQUENCES, seed=0)
    return configs, origins, sequences, seqs.batch_trace(configs, origins, sequences)


def _row(trace: dict, i: int) -> dict:
    return {k: v[i : i + 1] for k, v in trace.items()}


def test_jax_port_equals_the_reference_on_random_sequences(batch):
    configs, origins, sequences, ours = batch
    ref = seqs.reference_batch(configs, origins, sequences)
    seqs.check_equal(ours, ref, configs, sequences)
    # The sequences reach every reason, and publish often enough for the comparison to bite.
    assert set(np.unique(ref["reason"]).tolist()) == {int(r) for r in Reason}
    assert (ref["action"] == Action.PUBLISH).sum() > N_SEQUENCES // 2
    assert (ref["reason"] == Reason.REFINED).sum() > N_SEQUENCES // 20


_single_trace = jax.jit(seqs.trace)


def test_vmap_equals_a_loop_and_a_second_call_does_not_recompile(batch):
    configs, origins, sequences, ours = batch
    for i in range(6):  # different settings and events, same shapes: one program
        params, carry = sj.make_params(configs[i]), sj.init_carry(jnp.asarray(origins[i]))
        single = seqs.jax_trace(*_single_trace(params, carry, sj.encode_events(sequences[i])))
        seqs.check_equal({k: v[None] for k, v in single.items()}, _row(ours, i),
                         configs[i : i + 1], sequences[i : i + 1])  # fmt: skip
    assert _single_trace._cache_size() == 1


def test_jit_equals_eager(batch):
    configs, origins, sequences, ours = batch
    i = next(i for i in range(N_SEQUENCES) if (ours["action"][i, :6] == Action.PUBLISH).any())
    params, carry = sj.make_params(configs[i]), sj.init_carry(jnp.asarray(origins[i]))
    decisions, active = [], []
    with jax.disable_jit():  # op by op, as Python executes it
        for event in sequences[i][:6]:
            carry, decision = sj.step(params, carry, sj.encode_event(event))
            decisions.append(decision)
            active.append(carry.active_goal)
    eager = seqs.jax_trace(seqs.stack(decisions), np.stack(active))
    jitted = {k: v[:, :6] for k, v in _row(ours, i).items()}
    seqs.check_equal({k: v[None] for k, v in eager.items()}, jitted, configs[i : i + 1],
                     sequences[i : i + 1])  # fmt: skip


def test_a_non_finite_takeoff_position_starts_the_jax_port_aborted():
    carry = sj.init_carry(jnp.asarray([0.0, jnp.nan, 1.0]))
    assert int(carry.mode) == ABORTED
    _, decision = _step(sj.make_params(CONFIG), carry, _traced_event())
    assert Reason(int(decision.reason)) == Reason.ABORTED and not bool(decision.publish)
