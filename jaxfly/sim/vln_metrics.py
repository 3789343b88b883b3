"""The metrics of a batched VLN episode, accumulated in the carry (O(1) memory per episode).

The definitions are :mod:`jaxfly.sim.episode_metrics`' (docs/episodes.md), computed on the fly
instead of from a stored trace: the collision flag, the crash tick and the minimum clearance per
tick; the tracking error over the same window (the first trajectory after the first published
goal up to the first goal reach, both included) as a sum, a count and a fixed histogram (its p90 is
read from the histogram: ``HIST_BIN_M`` resolution); every supervisor decision counted by action
and reason; the failure label as an index into :data:`jaxfly.sim.episode_metrics.FAILURES`.
Written for one episode: ``jax.vmap`` it.
"""

from __future__ import annotations

import math
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from jaxfly.planner import Report
from jaxfly.sim.episode_metrics import FAILURES, WRONG_REFERENT_M
from jaxfly.stack.supervisor_codes import Action, Reason
from jaxfly.world import geometry
from jaxfly.world.scene import Scene

HIST_BIN_M = 0.005  # tracking-error histogram: 5 mm bins ...
HIST_BINS = 128  # ... up to 0.64 m; larger errors fall in the last bin
TICK_S = 0.01
N_ACTIONS, N_REASONS = len(Action), len(Reason)


@struct.dataclass
class VlnMetrics:
    """Per-episode accumulators.

    Attributes:
        ticks: Ticks flown (int32).
        collision: The body sphere touched the scene (sticky).
        crash_tick: The first tick in collision (-1: none).
        min_clearance: Least signed distance from the body centre to the scene [m].
        tracking: The tracking window has begun.
        reached: The vehicle has been within the success radius of the referent since.
        reach_tick: The tick of the first reach (-1: none).
        err_sum: Sum of tracking errors in the window [m].
        err_count: Ticks in the window.
        err_hist: (HIST_BINS,) histogram of the window's tracking errors.
        decisions: (actions, reasons) supervisor decisions by action and reason.
        queries: Grounding queries asked.
        visible_queries: Queries whose frame showed the referent (any pixel).
        plans: Planner calls that ran.
        deferred: Ticks on which a wanted plan waited (no lane slot free, or not a planning tick).
        verdicts: (4,) planner reports by :class:`jaxfly.planner.Report` code.
    """

    ticks: jax.Array
    collision: jax.Array
    crash_tick: jax.Array
    min_clearance: jax.Array
    tracking: jax.Array
    reached: jax.Array
    reach_tick: jax.Array
    err_sum: jax.Array
    err_count: jax.Array
    err_hist: jax.Array
    decisions: jax.Array
    queries: jax.Array
    visible_queries: jax.Array
    plans: jax.Array
    deferred: jax.Array
    verdicts: jax.Array


def init() -> VlnMetrics:
    """Empty accumulators."""
    i32, f32 = jnp.int32, jnp.float32
    no = jnp.asarray(False)
    return VlnMetrics(
        ticks=jnp.zeros((), i32),
        collision=no,
        crash_tick=jnp.asarray(-1, i32),
        min_clearance=jnp.asarray(jnp.inf, f32),
        tracking=no,
        reached=no,
        reach_tick=jnp.asarray(-1, i32),
        err_sum=jnp.zeros((), f32),
        err_count=jnp.zeros((), i32),
        err_hist=jnp.zeros(HIST_BINS, i32),
        decisions=jnp.zeros((N_ACTIONS, N_REASONS), i32),
        queries=jnp.zeros((), i32),
        visible_queries=jnp.zeros((), i32),
        plans=jnp.zeros((), i32),
        deferred=jnp.zeros((), i32),
        verdicts=jnp.zeros(len(Report), i32),
    )


def on_tick(
    m: VlnMetrics,
    scene: Scene,
    referent: jax.Array,
    tick: jax.Array,
    position: jax.Array,
    setpoint: jax.Array,
    new_trajectory: jax.Array,
    report: jax.Array,
    planned: jax.Array,
    deferred: jax.Array,
    published: jax.Array,
    success_radius_m: float,
    body_radius_m: float,
) -> VlnMetrics:
    """One tick's contribution (``position`` after the tick; ``tick`` its global index)."""
    clearance = geometry.signed_distance(scene, position)
    hit = geometry.collides(scene, position, body_radius_m)
    tracking = m.tracking | (published & new_trajectory)
    in_window = tracking & ~m.reached
    near = geometry.footprint_distance(scene, referent, position) <= success_radius_m
    reach_now = in_window & near
    err = jnp.linalg.norm(position - setpoint)
    err_ok = in_window & jnp.isfinite(err)
    bin_ = jnp.clip(jnp.floor(err / HIST_BIN_M), 0, HIST_BINS - 1).astype(jnp.int32)
    bin_ = jnp.where(jnp.isfinite(err), bin_, HIST_BINS - 1)
    return m.replace(
        ticks=m.ticks + 1,
        collision=m.collision | hit,
        crash_tick=jnp.where(hit & ~m.collision, tick, m.crash_tick),
        min_clearance=jnp.minimum(
            m.min_clearance, jnp.where(jnp.isnan(clearance), -jnp.inf, clearance)
        ),
        tracking=tracking,
        reached=m.reached | reach_now,
        reach_tick=jnp.where(reach_now, tick, m.reach_tick),
        err_sum=m.err_sum + jnp.where(err_ok, err, 0.0),
        err_count=m.err_count + err_ok.astype(jnp.int32),
        err_hist=m.err_hist.at[bin_].add(err_ok.astype(jnp.int32)),
        plans=m.plans + planned.astype(jnp.int32),
        deferred=m.deferred + deferred.astype(jnp.int32),
        verdicts=m.verdicts.at[jnp.clip(report, 0, len(Report) - 1)].add(
            (report > 0).astype(jnp.int32)
        ),
    )


def on_decision(
    m: VlnMetrics, action: jax.Array, reason: jax.Array, happened: jax.Array
) -> VlnMetrics:
    """Counts one supervisor decision (``happened``: the event was real)."""
    return m.replace(decisions=m.decisions.at[action, reason].add(happened.astype(jnp.int32)))


def _p90(hist: jax.Array, count: jax.Array) -> jax.Array:
    """The 90th percentile from the histogram: the centre of the bin that holds it."""
    cum = jnp.cumsum(hist)
    k = jnp.argmax(cum >= 0.9 * count)
    return jnp.where(count > 0, (k + 0.5) * HIST_BIN_M, jnp.nan)


def finish(
    m: VlnMetrics,
    scene: Scene,
    referent: jax.Array,
    final_position: jax.Array,
    last_goal: jax.Array,
    success_radius_m: float,
) -> dict:
    """The episode's metrics as arrays (names as in ``episode_metrics.summarize``).

    ``failure`` is an index into :data:`jaxfly.sim.episode_metrics.FAILURES` (-1: success).
    """
    f32 = jnp.float32
    goal_error = geometry.footprint_distance(scene, referent, final_position)
    success = (goal_error <= success_radius_m) & ~m.collision
    d = m.decisions
    published = jnp.sum(d[Action.PUBLISH])
    reasons = d[Action.REJECT] + d[Action.SUPPRESS]
    by_reason = jnp.sum(d, axis=0)
    gap = geometry.footprint_distance(scene, referent, jnp.nan_to_num(last_goal, nan=1e6))
    gap = jnp.where(jnp.all(jnp.isfinite(last_goal)), gap, jnp.inf)
    groups = jnp.stack(
        [
            reasons[Reason.NOT_VISIBLE],
            reasons[Reason.DEPTH_INVALID] + reasons[Reason.PROJECTION_INVALID],
            reasons[Reason.OUT_OF_BOUNDS],
        ]
    )
    no_commit = jnp.where(
        m.visible_queries == 0,
        FAILURES.index("no_commit_never_visible"),
        jnp.where(
            jnp.max(groups) > 0,
            FAILURES.index("no_commit_not_visible") + jnp.argmax(groups),
            FAILURES.index("no_commit_no_consensus"),
        ),
    )
    done_ = by_reason[Reason.PLANNER_DONE] > 0
    cases = [
        (m.collision, "collision"),
        (published == 0, None),
        (~(gap <= WRONG_REFERENT_M), "wrong_referent"),
        ((by_reason[Reason.PLANNER_REJECTED] > 0) & ~done_, "planner_rejected"),
        ((by_reason[Reason.PLANNER_FAILED] > 0) & ~done_, "planner_failed"),
        (gap > success_radius_m, "left_view_before_refinement"),
        (done_, "tracking_outside_radius"),
    ]
    label = jnp.asarray(FAILURES.index("timeout"))
    for cond, name in reversed(cases):
        label = jnp.where(cond, no_commit if name is None else FAILURES.index(name), label)
    count = m.err_count
    return {
        "success": success,
        "goal_error_m": jnp.where(jnp.isfinite(goal_error), goal_error, jnp.nan).astype(f32),
        "tracking_error_mean_m": jnp.where(count > 0, m.err_sum / jnp.maximum(count, 1), jnp.nan),
        "tracking_error_p90_m": _p90(m.err_hist, count).astype(f32),
        "goals_published": published,
        "goals_suppressed": jnp.sum(d[Action.SUPPRESS]),
        "rejections": reasons,
        "decisions": d,
        "collision": m.collision,
        "crash_tick": m.crash_tick,
        "min_clearance_m": m.min_clearance,
        "time_to_goal_s": jnp.where(m.reached, (m.reach_tick + 1) * TICK_S, jnp.nan).astype(f32),
        "flight_time_s": (m.ticks * TICK_S).astype(f32),
        "queries": m.queries,
        "referent_visible_queries": m.visible_queries,
        "referent_present": referent >= 0,
        "final_position": final_position,
        "last_goal": last_goal,
        "last_goal_referent_distance_m": jnp.where(jnp.isfinite(gap), gap, jnp.nan).astype(f32),
        "plans": m.plans,
        "plans_deferred": m.deferred,
        "planner_verdicts": m.verdicts,
        "failure": jnp.where(success, -1, label).astype(jnp.int32),
    }


def names(codes: type, counts: np.ndarray) -> dict:
    """``{lower-case name: count}`` of the non-zero entries of a per-code count vector."""
    return {codes(i).name.lower(): int(c) for i, c in enumerate(np.asarray(counts)) if c}


def records(out: dict) -> list[dict]:
    """One JSON-ready dict per episode, with the names and units of ``episode.json``."""
    n = len(np.asarray(out["success"]))

    def num(x: Any) -> float | None:
        x = float(x)
        return x if math.isfinite(x) else None

    rows = []
    for i in range(n):
        decisions = np.asarray(out["decisions"][i])
        planner = {
            Reason(r).name.lower(): int(decisions[:, r].sum())
            for r in (Reason.PLANNER_DONE, Reason.PLANNER_REJECTED, Reason.PLANNER_FAILED)
            if decisions[:, r].sum()
        }
        failure = int(out["failure"][i])
        rows.append(
            {
                "success": bool(out["success"][i]),
                "goal_error_m": num(out["goal_error_m"][i]),
                "tracking_error_mean_m": num(out["tracking_error_mean_m"][i]),
                "tracking_error_p90_m": num(out["tracking_error_p90_m"][i]),
                "goals_published": int(out["goals_published"][i]),
                "goals_suppressed": int(out["goals_suppressed"][i]),
                "rejections": names(Reason, out["rejections"][i]),
                "planner_reports": planner,
                "collision": bool(out["collision"][i]),
                "crash_tick": int(out["crash_tick"][i]),
                "min_clearance_m": num(out["min_clearance_m"][i]),
                "time_to_goal_s": num(out["time_to_goal_s"][i]),
                "flight_time_s": num(out["flight_time_s"][i]),
                "queries": int(out["queries"][i]),
                "referent_visible_queries": int(out["referent_visible_queries"][i]),
                "referent_present": bool(out["referent_present"][i]),
                "final_position": [float(x) for x in out["final_position"][i]],
                "last_goal": [float(x) for x in out["last_goal"][i]]
                if np.all(np.isfinite(out["last_goal"][i]))
                else None,
                "plans": int(out["plans"][i]),
                "plans_deferred_ticks": int(out["plans_deferred"][i]),
                "failure": None if failure < 0 else FAILURES[failure],
                "actions": names(Action, decisions.sum(axis=1)),
            }
        )
    return rows
