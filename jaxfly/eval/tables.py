"""The paper's tables computed from simulated flights (plain dicts, JSON-ready).

Definitions (docs/eval.md): success is goal error <= 0.20 m and no collision; goal error is
the horizontal distance from where the vehicle ends to the referent's footprint (0 above it);
tracking error is flown against the planned B-spline from trajectory generation to the first
goal reach. Means are over the flights that have the quantity (a flight without a trajectory has
no tracking error).
"""

from __future__ import annotations

from collections import Counter

import numpy as np

from jaxfly.eval import paper
from jaxfly.eval.flights import FlightSet
from jaxfly.sim.episode import PAPER_VLM_LATENCY_S
from jaxfly.sim.episode_metrics import FAILURES
from jaxfly.sim.vln_config import VlnConfig
from jaxfly.sim.vln_report import wilson_interval
from jaxfly.world.scene import REFERENTS


def _mean_cm(rows: list[dict], key: str) -> float | None:
    values = [r[key] for r in rows if r.get(key) is not None]
    return 100.0 * float(np.mean(values)) if values else None


def _success_row(name: str, rows: list[dict]) -> dict:
    n = len(rows)
    k = sum(bool(r["success"]) for r in rows)
    lo, hi = wilson_interval(k, n)
    return {
        "referent": name,
        "flights": n,
        "successes": k,
        "success_rate": k / n if n else None,
        "success_ci95": [float(lo), float(hi)],
        "goal_error_cm": _mean_cm(rows, "goal_error_m"),
        "tracking_error_cm": _mean_cm(rows, "tracking_error_mean_m"),
        "collisions": sum(bool(r["collision"]) for r in rows),
    }


def table_i(lab: FlightSet, stage_ms: dict | None = None) -> dict:
    """Table I: success (Wilson 95 %), goal error, tracking error per referent and overall.

    Args:
        lab: The lab set.
        stage_ms: Per-stage compute time per simulated second (``jaxfly.sim.vln_profile``),
            the simulated stand-in for the paper's GPU-utilisation column; None leaves it out.
    """
    rows = []
    for name in REFERENTS:
        mine = [r for r, ref in zip(lab.rows, lab.referents, strict=True) if ref == name]
        if mine:
            rows.append({**_success_row(name, mine), "paper": paper.TABLE_I["rows"][name]})
    overall = {**_success_row("overall", lab.rows), "paper": paper.TABLE_I["overall"]}
    out = {"rows": rows, "overall": overall, "paper_flights_per_referent": 5}
    if stage_ms is not None:
        out["compute_per_stage"] = stage_ms
    return out


def table_ii(measured: dict | None = None) -> dict:
    """Table II: the VLM latency the loop modelled, and the measured one when a server ran.

    Args:
        measured: ``{"time_to_first_token_s": [...], "total_s": [...]}`` from a real server.
    """
    cfg = VlnConfig()
    modelled = cfg.latency_periods / cfg.camera_hz
    out = {
        "modelled_total_s": modelled,
        "modelled_from_s": PAPER_VLM_LATENCY_S,
        "modelled_note": (
            f"the paper's median total ({PAPER_VLM_LATENCY_S} s) rounded to the "
            f"{1 / cfg.camera_hz:.1f} s camera period: every oracle answer arrives "
            f"{modelled:.1f} s after its frame"
        ),
        "paper": paper.TABLE_II,
    }
    if measured:
        out["measured"] = {
            name: _quantiles(values) for name, values in measured.items() if len(values)
        }
    return out


def _quantiles(values: list[float]) -> dict:
    v = np.asarray(values, float)
    return {
        "n": int(v.size),
        "median": float(np.median(v)),
        "p95": float(np.percentile(v, 95)),
        "max": float(np.max(v)),
    }


def table_iii(ablation: dict) -> dict:
    """Table III: the replay's grid ablation beside the paper's."""
    beside = lambda rows: [{**r, "paper": paper.TABLE_III[r["grid"]]} for r in rows]  # noqa: E731
    return {
        **ablation,
        "rows": beside(ablation["rows"]),
        "rows_low_texture": beside(ablation["rows_low_texture"]),
    }


def table_iv(selection: dict) -> dict:
    """Table IV: region selection by prompt beside the paper's."""
    rows = [{**r, "paper": paper.TABLE_IV[r["referent"]]} for r in selection["rows"]]
    return {**selection, "rows": rows}


def table_v(clutter: FlightSet) -> dict:
    """Table V: the clutter flights: per executed run goal and tracking errors, and the counts."""
    runs = []
    for seed, r in zip(clutter.seeds, clutter.rows, strict=True):
        if r["tracking_error_mean_m"] is not None:  # a goal was committed, a trajectory flown
            runs.append(
                {
                    "seed": seed,
                    "goal_error_cm": _cm(r["goal_error_m"]),
                    "tracking_mean_cm": _cm(r["tracking_error_mean_m"]),
                    "tracking_p90_cm": _cm(r["tracking_error_p90_m"]),
                    "success": r["success"],
                    "collision": r["collision"],
                }
            )
    committed = [r for r in clutter.rows if r["goals_published"] > 0]

    def mean(key: str) -> float | None:
        values = [x[key] for x in runs if x[key] is not None]
        return float(np.mean(values)) if values else None

    return {
        "flights": len(clutter.rows),
        "executed": len(runs),
        "successes": sum(r["success"] for r in clutter.rows),
        "safe_no_commits": sum(
            r["goals_published"] == 0 and not r["collision"] for r in clutter.rows
        ),
        "collisions": sum(r["collision"] for r in clutter.rows),
        "collisions_after_commit": sum(r["collision"] for r in committed),
        "runs": runs,
        "mean": {k: mean(k) for k in ("goal_error_cm", "tracking_mean_cm", "tracking_p90_cm")},
        "paper": paper.TABLE_V,
    }


def _cm(x: float | None) -> float | None:
    return None if x is None else 100.0 * x


def failure_attribution(sets: dict[str, FlightSet]) -> dict:
    """Counts and shares of the failure labels (docs/episodes.md order) per set."""
    out = {}
    for name in ("lab", "clutter"):
        if name not in sets:
            continue
        labels = Counter(r["failure"] for r in sets[name].rows if r["failure"] is not None)
        n = len(sets[name].rows)
        out[name] = {
            "flights": n,
            "successes": n - sum(labels.values()),
            "labels": {
                label: {"count": labels[label], "share": labels[label] / n} for label in FAILURES
            },
        }
    return out
