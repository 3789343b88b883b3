"""Figures of ``jaxfly bench plan``: plan quality, batch steps, time split, the printed rows.

Pure functions of the planner's results and the measured times, apart from the bench's loop so
that each can be checked on its own (``time_breakdown`` on a known split, say).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from jaxfly.planner import bspline
from jaxfly.planner.config import Status
from jaxfly.world import geometry


def quality(problems, result) -> dict:  # noqa: ANN001
    """Success rate, worst clearance and median path ratio over the successful plans."""

    def one(sc, sp, start, goal):  # noqa: ANN001, ANN202
        t = jnp.linspace(0.0, 1.0, 800) * sp.duration
        pts = bspline.sample(sp, t)
        clearance = jnp.min(geometry.distances(sc, pts))
        length = jnp.sum(jnp.linalg.norm(pts[1:] - pts[:-1], axis=-1))
        return clearance, length / jnp.linalg.norm(goal - start)

    clearance, ratio = jax.jit(jax.vmap(one))(
        problems.scene, result.spline, problems.start, problems.goal
    )
    ok = np.asarray(result.status) == Status.OK
    status = np.asarray(result.status)
    return {
        "success_rate": float(ok.mean()),
        "clearance_min_m": float(np.asarray(clearance)[ok].min()) if ok.any() else float("nan"),
        "clearance_median_m": float(np.median(np.asarray(clearance)[ok]))
        if ok.any()
        else float("nan"),
        "path_ratio": float(np.median(np.asarray(ratio)[ok])) if ok.any() else float("nan"),
        "status_counts": {s.name: int((status == s).sum()) for s in Status},
        "refined_rate": float(np.asarray(result.refined).mean()),
    }


def step_figures(times_s, work, steps, lanes: int) -> dict:  # noqa: ANN001
    """What a ``plan_batch`` call's steps cost and how busy its lanes were (medians over calls).

    ``steps`` holds each call's (batch steps, lane steps, round changes)
    (:class:`jaxfly.planner.batch.Steps`).
    ``lane_utilisation`` is the evaluations done over the lane steps: 1 when no lane ever
    waits, low when a long tail of busy lanes keeps the batch stepping (the tail's own smaller
    batch, ``BatchConfig.tail_fraction``, counts its lanes only).
    """
    steps = np.asarray(steps, float).reshape(-1, 3)
    return {
        "steps_median": float(np.median(steps[:, 0])),
        "changes_median": float(np.median(steps[:, 2])),
        "step_ms_median": float(np.median(times_s / steps[:, 0]) * 1e3),
        "lanes": lanes,
        "lane_utilisation": float(np.median(work[:, 0] / steps[:, 1])),
    }


def time_breakdown(times_s, work) -> dict:  # noqa: ANN001
    """Least-squares split of single-plan times into fixed, per-round and per-evaluation parts.

    ``time = fixed + per_round * rounds + per_evaluation * evaluations`` over the problems, with
    the medians of both counts: where a plan's time goes, measured from the same calls.
    """
    design = np.column_stack([np.ones(len(times_s)), work[:, 1], work[:, 0]])
    fixed, per_round, per_eval = np.linalg.lstsq(design, np.asarray(times_s) * 1e6, rcond=None)[0]
    return {
        "fixed_us": float(fixed),
        "per_round_us": float(per_round),
        "per_evaluation_us": float(per_eval),
        "evaluations_median": float(np.median(work[:, 0])),
        "rounds_median": float(np.median(work[:, 1])),
    }


def format_row(row: dict) -> str:
    """One row's headline line: quality, latency and plans/s."""
    return (
        f"batch {row['batch']:>5}  {row['density']:>4}  success {row['success_rate']:.3f}  "
        f"clear_min {row['clearance_min_m']:.3f} m  path x{row['path_ratio']:.3f}  "
        f"lat {row['latency_ms_median']:.2f}/{row['latency_ms_p90']:.2f} ms  "
        f"{row['plans_per_s']:.0f} plans/s"
    )


def detail_lines(row: dict) -> list[str]:
    """The lines under a row's headline for the figures it holds (steps, profile, split)."""
    lines = []
    if "steps" in row:
        sf = row["steps"]
        lines.append(
            f"  plan_batch: {sf['steps_median']:.0f} steps x {sf['step_ms_median']:.3f} ms"
            f" on {sf['lanes']} lanes, lane utilisation {sf['lane_utilisation']:.2f},"
            f" {sf['changes_median']:.0f} round changes"
        )
    if "profile" in row:
        pf = row["profile"]
        ops = ", ".join(f"{o['op']} {100 * o['share']:.0f} %" for o in pf["top_ops"][:3])
        lines.append(f"  profile: {pf['events']} events, {pf['busy_ms']:.1f} ms busy; {ops}")
    if "time_breakdown" in row:
        tb = row["time_breakdown"]
        lines.append(
            f"  per plan: {tb['evaluations_median']:.0f} evaluations x "
            f"{tb['per_evaluation_us']:.1f} us + {tb['rounds_median']:.0f} rounds x "
            f"{tb['per_round_us']:.0f} us + {tb['fixed_us']:.0f} us fixed (least squares)"
        )
    return lines
