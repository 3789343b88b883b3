"""Crash-aware statistics over episodes (NumPy, on the host).

Crashed episodes (limit violations and NaN/inf states alike) count in the crash rate and as
failures; they are excluded from every error statistic, never averaged in. An error statistic
over zero valid episodes is ``None`` (JSON ``null``), not a number.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

from jaxfly.sim.scenarios import Scenario


def success_mask(metrics: Mapping[str, np.ndarray], scenario: Scenario) -> np.ndarray:
    """Per-episode success: not crashed and the scenario's metric below its radius."""
    crashed = np.asarray(metrics["crashed"], bool)
    key = "final_error_m" if scenario.success_metric == "final" else "track_error_m"
    error = np.asarray(metrics[key], float)
    # NaN < radius is False, so a NaN error can never count as success.
    with np.errstate(invalid="ignore"):
        return ~crashed & np.isfinite(error) & (error < scenario.success_radius_m)


def _stat(values: np.ndarray, fn: str, q: float = 50.0) -> float | None:
    if values.size == 0:
        return None
    if fn == "mean":
        return float(np.mean(values))
    return float(np.percentile(values, q))


def summarize(metrics: Mapping[str, np.ndarray], scenario: Scenario) -> dict[str, float | None]:
    """Success/crash rates and error statistics over all episodes.

    Returns:
        ``success_rate``, ``crash_rate``, ``pos_err_median_m`` / ``pos_err_p90_m`` (final position
        error over non-crashed episodes) and ``track_err_mean_m`` (mean over non-crashed episodes
        of each one's mean tracking error).
    """
    crashed = np.asarray(metrics["crashed"], bool).reshape(-1)
    final = np.asarray(metrics["final_error_m"], float).reshape(-1)
    track = np.asarray(metrics["track_error_m"], float).reshape(-1)
    valid = ~crashed & np.isfinite(final) & np.isfinite(track)
    n = crashed.size
    return {
        "success_rate": float(np.mean(success_mask(metrics, scenario))) if n else None,
        "crash_rate": float(np.mean(crashed)) if n else None,
        "pos_err_median_m": _stat(final[valid], "percentile", 50.0),
        "pos_err_p90_m": _stat(final[valid], "percentile", 90.0),
        "track_err_mean_m": _stat(track[valid], "mean"),
    }
