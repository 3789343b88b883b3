"""Random supervisor event sequences, and the JAX port checked against the Python reference.

The sequences mix qualifying predictions (so runs of K form, publish, get suppressed or refine),
every kind of fault (wrong types, cells outside the grid, NaN fields, out-of-bounds goals,
failed stages), planner reports, aborts, malformed objects and time running backwards; each
sequence has its own settings (both consensus rules, refinement on and off, K from 1 to 3). All
numbers are multiples of 1/4, so float32 (JAX) and float64 (Python) compare them identically.

``python -m tests.supervisor_sequences 100000`` checks 1e5 sequences (the suite checks 1e4).
"""

from __future__ import annotations

import dataclasses
import math
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

from jaxfly.grounding.pipeline import GroundingResult
from jaxfly.planner import Report
from jaxfly.stack import supervisor_jax as sj
from jaxfly.stack.supervisor import (
    Abort,
    PlannerReport,
    SupervisorConfig,
    init_supervisor,
    supervisor_step,
)
from jaxfly.stack.supervisor_codes import ConsensusRule

LENGTH = 24  # events per sequence
_BASES = {0: (1.0, 1.0, 1.0), 2: (1.0, -1.0, 1.0), 4: (1.5, 0.0, 1.0), 13: (0.5, 0.5, 1.25)}
_OFFSETS = [(0.0, 0.0, 0.0)] * 3 + [
    (0.25, 0.0, 0.0),
    (0.5, 0.0, 0.0),
    (0.0, 0.75, 0.0),
    (1.0, 0.0, 0.0),
]
_FAULTS = {
    "cell": [-1, 9, 25, True, 4.0, None, np.int64(4), 2**40],
    "confidence": [0.25, math.nan, math.inf, True, "high", None, 1, np.float32(0.75), np.bool_(1)],
    "goal": [
        (3.0, 0.0, 1.0),
        (0.0, 0.0, 2.5),
        (math.nan, 0.0, 1.0),
        None,
        ("a", 0.0, 1.0),
        np.array([1.5, 0.0, 1.0]),
        (1.0, 2.0),
        "goal",
    ],  # fmt: skip
    "depth_m": [None, math.nan, 0.0, -1.0, math.inf, "2"],
    "stage": ["not_visible", "projection", "parse", "backend", "weird", None],
    "valid": [False, None, 1, np.bool_(True)],
    "t": ["x", None, math.nan],
}
_GARBAGE = ["go to the bin", None, 3, {"cell": 4}, (1.0, 0.0, 1.0)]


def prediction(t, cell=4, goal=(1.0, 0.0, 1.0), confidence=0.9, stage="ok", valid=True,
               depth_m=2.0, region="center") -> GroundingResult:  # fmt: skip
    """A grounding result as the pipeline would produce it (fields may be set to anything)."""
    reason = "ok" if stage == "ok" else f"scripted {stage}"
    return GroundingResult(t=t, region=region, cell=cell, confidence=confidence, valid=valid,
                           stage=stage, reason=reason, goal=goal, depth_m=depth_m)  # fmt: skip


def _pick(options: list, u: float) -> object:
    return options[int(u * len(options))]


def random_config(rng: np.random.Generator) -> SupervisorConfig:
    """Settings drawn so that every rule and threshold gets exercised."""
    u = rng.random(7).tolist()
    return SupervisorConfig(
        consensus_k=_pick([1, 2, 3, 3], u[0]),
        min_goal_separation_m=_pick([0.3, 0.6], u[1]),
        min_publish_interval_s=_pick([0.0, 2.0], u[2]),
        n_cells=_pick([9, 25], u[3]),
        consensus_rule=_pick(list(ConsensusRule), u[4]),
        refine=bool(u[5] < 0.5),
        refine_distance_m=_pick([0.5, 1.0], u[6]),
    )


_CELLS, _CONFIDENCES = [4, 4, 4, 0, 2, 13], [0.5, 0.9, 1.0]
_STATUSES, _STEPS = [Report.DONE, Report.REJECTED, Report.FAILED], [0.25, 0.5, 1.0, 2.0]


def _random_event(u: list[float], t: float) -> object:
    """One event from uniform numbers (drawn in bulk: a Generator call per field is slow)."""
    if u[0] < 0.80:
        cell = _pick(_CELLS, u[1])
        base, offset = _BASES[cell], _pick(_OFFSETS, u[2])
        goal = (base[0] + offset[0], base[1] + offset[1], base[2] + offset[2])
        fields = {"cell": cell, "goal": goal, "confidence": _pick(_CONFIDENCES, u[3])}
        if u[4] < 0.3:
            name = _pick(list(_FAULTS), u[5])
            fields[name] = _pick(_FAULTS[name], u[6])
        return prediction(fields.pop("t", t), **fields)
    if u[0] < 0.90:
        report = PlannerReport(t, _pick(_STATUSES, u[1]))
        if u[2] < 0.1:  # a report whose status was forged past the constructor
            object.__setattr__(report, "status", _pick([0, 5], u[3]))
        return report
    if u[0] < 0.93:
        return Abort(t if u[1] < 0.8 else "late", "test")
    return _pick(_GARBAGE, u[1])


def random_sequence(rng: np.random.Generator, length: int = LENGTH) -> list:
    """One sequence of events on a clock that mostly moves forward in steps of 1/4 s to 2 s."""
    t, events = 0.0, []
    for u in rng.random((length, 9)).tolist():  # Python floats: numpy scalars are slow here
        t += -0.5 if u[8] < 0.04 else _pick(_STEPS, u[7])  # now and then time runs backwards
        events.append(_random_event(u, t))
    return events


def reference_trace(config: SupervisorConfig, origin, events: list) -> dict:
    """The Python reference's decisions, as arrays shaped like the JAX port's."""
    state = init_supervisor(origin)
    out = {k: [] for k in ("action", "reason", "mode", "streak", "goal_id", "goal", "active")}
    nan3 = (math.nan,) * 3
    for event in events:
        state, record = supervisor_step(config, state, event)
        published = record.goal_id is not None
        out["action"].append(int(record.action))
        out["reason"].append(int(record.reason))
        out["mode"].append(int(record.to_mode))
        out["streak"].append(record.streak)
        out["goal_id"].append(record.goal_id if published else -1)
        out["goal"].append(record.goal if published else nan3)
        out["active"].append(nan3 if state.active_goal is None else state.active_goal)
    return {k: np.asarray(v) for k, v in out.items()}


def trace(params: sj.SupervisorParams, carry: sj.SupervisorCarry, events: sj.SupervisorEvent):
    """``sj.run`` that also returns the active goal after every step."""

    def body(c, e):
        c, decision = sj.step(params, c, e)
        return c, (decision, c.active_goal)

    return jax.lax.scan(body, carry, events)[1]


_batch_trace = jax.jit(jax.vmap(trace))


def jax_trace(decisions: sj.Decision, active: np.ndarray) -> dict:
    """The JAX port's decisions in the layout of :func:`reference_trace`."""
    fields = ("action", "reason", "mode", "streak", "goal_id", "goal")
    return {**{k: np.asarray(getattr(decisions, k)) for k in fields}, "active": np.asarray(active)}


def stack(trees: list) -> object:
    """Pytrees stacked along a new leading axis (numpy, on the host)."""
    return jax.tree.map(lambda *xs: np.stack(xs), *trees)


def random_batch(n: int, seed: int) -> tuple[list, list, list]:
    """(configs, take-off positions, event sequences) of ``n`` random cases."""
    rng = np.random.default_rng(seed)
    configs = [random_config(rng) for _ in range(n)]
    origins = [_pick([(0.0, 0.0, 1.0), (0.5, -0.5, 1.0)], u) for u in rng.random(n).tolist()]
    return configs, origins, [random_sequence(rng) for _ in range(n)]


def batch_trace(configs: list, origins: list, sequences: list) -> dict:
    """The JAX port over a batch (one vmapped, jitted scan), fields with a leading batch axis."""
    params = stack([sj.make_params(c) for c in configs])
    carries = jax.vmap(sj.init_carry)(jnp.asarray(origins))
    flat = sj.encode_events([event for events in sequences for event in events])
    events = jax.tree.map(lambda x: x.reshape(len(sequences), -1, *x.shape[1:]), flat)
    return jax_trace(*jax.device_get(_batch_trace(params, carries, events)))


def reference_batch(configs: list, origins: list, sequences: list) -> dict:
    """The reference's traces of a batch, fields with a leading batch axis."""
    traces = [reference_trace(*case) for case in zip(configs, origins, sequences, strict=True)]
    return {k: np.stack([trace[k] for trace in traces]) for k in traces[0]}


def check_equal(ours: dict, ref: dict, configs: list, sequences: list) -> None:
    """Raises AssertionError naming the first sequence and step where the traces differ."""
    for key, want in ref.items():
        got = ours[key]
        differs = got != want
        if got.dtype.kind == "f":
            differs &= ~(np.isnan(got) & np.isnan(want))  # NaN (no goal) equals NaN
        bad = np.argwhere(differs.reshape(*want.shape[:2], -1).any(axis=2))
        if bad.size:
            i, step = bad[0]
            shown = "\n".join(f"  {j}: {e!r}" for j, e in enumerate(sequences[i][: step + 1]))
            raise AssertionError(
                f"sequence {i}, step {step}: {key} {got[i, step]} (JAX) != {want[i, step]} "
                f"(reference)\n{dataclasses.asdict(configs[i])}\n{shown}"
            )


def compare(n: int, seed: int = 0) -> tuple[int, float, float]:
    """Runs ``n`` random sequences through both versions; raises AssertionError on a difference.

    Returns:
        (number of publications, seconds in the reference, seconds in JAX incl. compiling).
    """
    configs, origins, sequences = random_batch(n, seed)
    t0 = time.perf_counter()
    ref = reference_batch(configs, origins, sequences)
    t1 = time.perf_counter()
    ours = batch_trace(configs, origins, sequences)
    t2 = time.perf_counter()
    check_equal(ours, ref, configs, sequences)
    return int((ref["goal_id"] >= 0).sum()), t1 - t0, t2 - t1


if __name__ == "__main__":
    count = int(sys.argv[1]) if len(sys.argv) > 1 else 100_000
    published, t_ref, t_jax = compare(count, seed=int(sys.argv[2]) if len(sys.argv) > 2 else 1)
    print(f"{count} sequences of {LENGTH} events equal ({published} publications); "
          f"reference {t_ref:.1f} s, JAX {t_jax:.1f} s")  # fmt: skip
