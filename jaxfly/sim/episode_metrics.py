"""Metrics and failure attribution of a VLN episode, under the paper's definitions.

* goal error: the horizontal distance from where the vehicle ends to the referent's footprint, 0
  when it ends above it (the reading under which the paper's Tables I and V add up: "ending
  directly above the referent ... (zero goal error)");
* success: goal error <= the success radius (0.20 m) and no collision;
* tracking error: flown position against the bridge's setpoint on the planned B-spline, mean and
  p90, from the first trajectory after the first published goal to the first goal reach;
* failure: one label per failed episode, the first failing stage in :data:`FAILURES` order.
"""

from __future__ import annotations

import collections
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from jaxfly.world import geometry
from jaxfly.world.scene import REFERENTS

# Failure labels, in the order the first failing stage is looked for.
FAILURES = (
    "collision",
    "no_commit_never_visible",
    "no_commit_not_visible",
    "no_commit_invalid_depth",
    "no_commit_out_of_bounds",
    "no_commit_no_consensus",
    "wrong_referent",
    "planner_rejected",
    "planner_failed",
    "left_view_before_refinement",
    "tracking_outside_radius",
    "timeout",
)
WRONG_REFERENT_M = 0.5  # a committed goal farther than this from the referent is another object's


def footprint_distance(layout: Any, referent: str, position: np.ndarray) -> float:
    """Horizontal distance from ``position`` to the referent's footprint (0 inside, inf absent)."""
    instance = layout.referent_instance[REFERENTS.index(referent)]
    return float(geometry.footprint_distance(layout.scene, instance, jnp.asarray(position)))


def _tracking_window(
    cfg: Any, layout: Any, referent: str, trace: Any, first_publish_s: float | None
) -> slice:
    """Ticks from the first trajectory after the first published goal to the first goal reach."""
    if first_publish_s is None:
        return slice(0, 0)
    tick_s = 0.01
    after = np.flatnonzero(
        trace.new_trajectory & (np.arange(len(trace.position)) * tick_s >= first_publish_s)
    )
    if not after.size:
        return slice(0, 0)
    start = int(after[0])
    instance = layout.referent_instance[REFERENTS.index(referent)]
    gaps = jax.vmap(lambda p: geometry.footprint_distance(layout.scene, instance, p))(
        jnp.asarray(trace.position[start:])
    )
    reach = np.flatnonzero(np.asarray(gaps) <= cfg.success_radius_m)
    return slice(start, start + int(reach[0]) + 1 if reach.size else len(trace.position))


def summarize(
    cfg: Any,
    layout: Any,
    referent: str,
    trace: Any,
    records: list[dict],
    answers: list,
    visible: list[bool],
) -> dict:
    """The episode's metrics (JSON-ready) and its failure label (None on success)."""
    sup = [r for r in records if r["kind"] == "supervisor"]
    published = [r for r in sup if r["action"] == "publish"]
    reasons = collections.Counter(r["reason"] for r in sup if r["action"] in ("reject", "suppress"))
    verdicts = collections.Counter(r["reason"] for r in sup if r["event"] == "planner")
    clearance = np.asarray(geometry.distances(layout.scene, trace.position))
    collision = bool(clearance.min() < cfg.body_radius_m)
    goal_error = footprint_distance(layout, referent, trace.position[-1])
    window = _tracking_window(
        cfg, layout, referent, trace, published[0]["t"] if published else None
    )
    err = np.linalg.norm(trace.position[window] - trace.setpoint[window], axis=1)
    last_goal = None if not published else published[-1]["goal"]
    goal_gap = footprint_distance(layout, referent, np.asarray(last_goal)) if last_goal else None
    success = bool(goal_error <= cfg.success_radius_m and not collision)
    metrics = {
        "success": success,
        "goal_error_m": goal_error if np.isfinite(goal_error) else None,
        "tracking_error_mean_m": float(err.mean()) if err.size else None,
        "tracking_error_p90_m": float(np.percentile(err, 90)) if err.size else None,
        "goals_published": len(published),
        "goals_suppressed": sum(1 for r in sup if r["action"] == "suppress"),
        "rejections": dict(reasons),
        "planner_reports": dict(verdicts),
        "collision": collision,
        "min_clearance_m": float(clearance.min()),
        "time_to_goal_s": (window.stop * 0.01)
        if err.size and window.stop < len(trace.position)
        else None,
        "flight_time_s": len(trace.position) * 0.01,
        "queries": len(answers),
        "referent_visible_queries": int(sum(visible)),
        "referent_present": bool(np.isfinite(goal_error)),
        "final_position": [float(x) for x in trace.position[-1]],
        "last_goal": last_goal,
        "last_goal_referent_distance_m": goal_gap,
    }
    metrics["failure"] = (
        None if success else failure_label(metrics, reasons, verdicts, visible, cfg)
    )
    return metrics


def failure_label(
    metrics: dict,
    reasons: collections.Counter,
    verdicts: collections.Counter,
    visible: list[bool],
    cfg: Any,
) -> str:
    """The first failing stage, in :data:`FAILURES` order."""
    if metrics["collision"]:
        return "collision"
    if metrics["goals_published"] == 0:
        if not any(visible):
            return "no_commit_never_visible"
        groups = {
            "no_commit_not_visible": reasons["not_visible"],
            "no_commit_invalid_depth": reasons["depth_invalid"] + reasons["projection_invalid"],
            "no_commit_out_of_bounds": reasons["out_of_bounds"],
        }
        label, count = max(groups.items(), key=lambda kv: kv[1])
        return label if count > 0 else "no_commit_no_consensus"
    gap = metrics["last_goal_referent_distance_m"]
    if gap is None or gap > WRONG_REFERENT_M:
        return "wrong_referent"
    if verdicts["planner_rejected"] and not verdicts["planner_done"]:
        return "planner_rejected"
    if verdicts["planner_failed"] and not verdicts["planner_done"]:
        return "planner_failed"
    if gap > cfg.success_radius_m:
        return "left_view_before_refinement"
    if verdicts["planner_done"]:
        return "tracking_outside_radius"
    return "timeout"
