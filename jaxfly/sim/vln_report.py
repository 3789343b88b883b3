"""VLN sweep outputs: ``summary.json``, a per-episode CSV, success plots and a Markdown report.

The plots bin the episodes by one airframe parameter at a time (equal-count bins, so every bin's
rate rests on about as many episodes) and draw each bin's success rate with its Wilson 95 % score
interval, which stays inside [0, 1] and is honest for the small counts and rates near 0 or 1 that
a stress test produces (the normal approximation is not).
"""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from jaxfly.jsonsafe import json_ready
from jaxfly.sim.episode_metrics import FAILURES
from jaxfly.sim.report import airframe_table, write_outputs
from jaxfly.sim.vln_sweep import VlnSweepResult

Z95 = 1.959963984540054  # the standard normal's 97.5 % quantile
MAX_BINS = 10
# CSV parameter column -> (plot label, log-scale x axis)
PLOTTED_PARAMETERS = {
    "mass_kg": ("mass [kg]", True),
    "thrust_to_weight": ("thrust-to-weight [-]", False),
    "motor_tau_rise_s": ("motor time constant, rising [s]", False),
}
VECTOR_KEYS = ("final_position", "last_goal")  # record lists written as _x, _y, _z columns


def wilson_interval(
    successes: np.ndarray | int, n: np.ndarray | int, z: float = Z95
) -> tuple[np.ndarray, np.ndarray]:
    """Wilson score interval of a binomial rate; (0, 1) where ``n`` is 0.

    Args:
        successes: Successes per group.
        n: Trials per group.
        z: Normal quantile of the confidence level (default: 95 %).

    Returns:
        Lower and upper bounds, shaped as the inputs.
    """
    k, n = np.asarray(successes, float), np.asarray(n, float)
    m = np.maximum(n, 1.0)
    p = k / m
    denom = 1.0 + z**2 / m
    centre = (p + z**2 / (2 * m)) / denom
    half = z * np.sqrt(p * (1 - p) / m + z**2 / (4 * m**2)) / denom
    # Exactly 0 (1) with no success (failure): the formula gives it only up to rounding.
    lo, hi = np.where(k == 0, 0.0, centre - half), np.where(k == m, 1.0, centre + half)
    return np.where(n > 0, lo, 0.0), np.where(n > 0, hi, 1.0)


def binned_success(
    x: np.ndarray, success: np.ndarray, n_bins: int = MAX_BINS
) -> dict[str, np.ndarray]:
    """Success rate in equal-count bins of ``x`` with Wilson 95 % intervals.

    Args:
        x: (E,) one parameter per episode.
        success: (E,) per-episode success.
        n_bins: Most bins (fewer where ``x`` repeats values: quantile edges are merged).

    Returns:
        ``lo``, ``hi`` (bin edges; the last bin includes its upper edge), ``n``, ``successes``,
        ``rate``, ``ci_lo``, ``ci_hi``, one entry per bin.

    Raises:
        ValueError: For empty or mismatched inputs or ``n_bins`` < 1.
    """
    x, success = np.asarray(x, float), np.asarray(success, bool)
    if x.shape != success.shape or x.size == 0 or n_bins < 1:
        raise ValueError(
            f"binned_success needs x and success of one non-empty shape and n_bins >= 1, "
            f"got {x.shape}, {success.shape}, {n_bins}"
        )
    edges = np.unique(np.quantile(x, np.linspace(0.0, 1.0, n_bins + 1)))
    if edges.size == 1:  # one value: one bin of zero width
        edges = np.repeat(edges, 2)
    which = np.clip(np.searchsorted(edges, x, side="right") - 1, 0, edges.size - 2)
    bins = edges.size - 1
    n = np.bincount(which, minlength=bins)
    k = np.bincount(which, weights=success, minlength=bins).astype(int)
    lo, hi = wilson_interval(k, n)
    rate = np.where(n > 0, k / np.maximum(n, 1), np.nan)
    return {
        "lo": edges[:-1],
        "hi": edges[1:],
        "n": n,
        "successes": k,
        "rate": rate,
        "ci_lo": lo,
        "ci_hi": hi,
    }


def default_bins(episodes: int) -> int:
    """Bins for a plot of ``episodes`` episodes: about sqrt(E), at most :data:`MAX_BINS`."""
    return max(1, min(MAX_BINS, round(math.sqrt(episodes))))


def episode_parameters(result: VlnSweepResult) -> dict[str, np.ndarray]:
    """:func:`jaxfly.sim.report.airframe_table`, one row per episode (its airframe's)."""
    return {k: v[result.airframe_index] for k, v in airframe_table(result.airframes).items()}


def write_summary(result: VlnSweepResult, out: Path) -> Path:
    """Writes ``summary.json`` (non-finite numbers as ``null``)."""
    path = out / "summary.json"
    path.write_text(json.dumps(json_ready(result.summary), indent=2) + "\n")
    return path


def _flat(record: dict) -> dict[str, Any]:
    """One CSV row from a :func:`jaxfly.sim.vln.records` dict.

    Vectors become ``_x/_y/_z`` columns, count dicts ``name=count;...`` text, booleans 0/1,
    ``None`` an empty cell; ``failure`` is the label's text (empty on success).
    """
    row: dict[str, Any] = {}
    for key, value in record.items():
        if key in VECTOR_KEYS:
            for axis, v in zip("xyz", value or (None,) * 3, strict=True):
                row[f"{key}_{axis}"] = "" if v is None else f"{v:.6g}"
        elif isinstance(value, dict):
            row[key] = ";".join(f"{name}={count}" for name, count in sorted(value.items()))
        elif isinstance(value, bool):
            row[key] = int(value)
        elif isinstance(value, float):
            row[key] = f"{value:.6g}"
        else:
            row[key] = "" if value is None else value
    return row


def write_csv(result: VlnSweepResult, out: Path) -> Path:
    """Writes ``episodes.csv``: indices and seed, the airframe's parameters, the metrics."""
    params = episode_parameters(result)
    path = out / "episodes.csv"
    with path.open("w", newline="") as f:
        writer = None
        for e, record in enumerate(result.records):
            row = {
                "episode": e,
                "airframe": int(result.airframe_index[e]),
                "layout": int(result.layout_index[e]),
                "layout_seed": int(result.layout_seed[e]),
                **{k: f"{v[e]:.6g}" for k, v in params.items()},
                **_flat(record),
            }
            if writer is None:
                writer = csv.DictWriter(f, fieldnames=list(row))
                writer.writeheader()
            writer.writerow(row)
    return path


def write_plots(result: VlnSweepResult, out: Path) -> list[Path]:
    """Binned success with Wilson intervals against each of :data:`PLOTTED_PARAMETERS`."""
    import matplotlib  # the file backend is chosen only when a figure is written

    matplotlib.use("Agg")  # file output only; never open a window
    import matplotlib.pyplot as plt

    params = episode_parameters(result)
    success = np.asarray(result.out["success"], bool)
    failure = np.asarray(result.out["failure"])
    s = result.summary
    colours = plt.get_cmap("tab20")
    paths = []
    for column, (label, log_x) in PLOTTED_PARAMETERS.items():
        x = params[column]
        b = binned_success(x, success, default_bins(x.size))
        mid = np.sqrt(b["lo"] * b["hi"]) if log_x else (b["lo"] + b["hi"]) / 2
        fig, ax = plt.subplots(figsize=(8.5, 4.2))
        ax.errorbar(
            mid,
            b["rate"],
            yerr=[b["rate"] - b["ci_lo"], b["ci_hi"] - b["rate"]],
            xerr=[mid - b["lo"], b["hi"] - mid],
            fmt="o",
            color="black",
            capsize=3,
            label="success per bin (Wilson 95 %)",
        )
        ax.axhline(s["success_rate"], color="gray", ls="--", lw=1, label="overall success")
        # Failed episodes as a strip under the axis, one marker colour per failure label
        # (tab20's dark shades first: they stay visible on white).
        for i, name in enumerate(FAILURES):
            hit = failure == i
            if hit.any():
                colour = colours((2 * i) % 20 + (2 * i) // 20)
                y = np.full(hit.sum(), -0.05 - 0.03 * (i % 3))
                ax.scatter(x[hit], y, s=12, marker="x", color=colour, label=f"failed: {name}")
        ax.set_xscale("log" if log_x else "linear")
        ax.set_ylim(-0.15, 1.05)
        ax.set_xlabel(label)
        ax.set_ylabel("success rate")
        ax.set_title(f"{s['policy']} in {s['scene']}: {s['episodes']} episodes")
        ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0))
        fig.tight_layout()
        path = out / f"success_vs_{column}.png"
        fig.savefig(path, dpi=110)
        plt.close(fig)
        paths.append(path)
    return paths


def _bin_text(b: dict[str, np.ndarray], i: int) -> str:
    return (
        f"{b['lo'][i]:.3g} - {b['hi'][i]:.3g} | {b['n'][i]} | {b['rate'][i]:.1%} "
        f"[{b['ci_lo'][i]:.1%}, {b['ci_hi'][i]:.1%}]"
    )


def write_markdown(result: VlnSweepResult, out: Path, plots: list[Path]) -> Path:
    """The report: summary, failure labels, worst and best parameter bins, plots."""
    s = result.summary
    n = s["episodes"]

    def fmt(value: float | None, unit: str) -> str:
        return "n/a (no episode has one)" if value is None else f"{value:.3g} {unit}"

    lines = [
        f'# VLN sweep: {s["policy"]} in {s["scene"]}, "{s["instruction"]}"',
        "",
        f"{s['airframes']} airframes x {s['layouts_per_airframe']} layout(s) = {n} episodes, "
        f"seed {s['seed']}, {s['duration_s']:g} s timeout, {s['oracle']} grounding oracle, "
        f"on {s['device']}.",
        "",
        "| metric | value |",
        "|---|---|",
        f"| success rate | {s['success_rate']:.1%} |",
        f"| crash (collision) rate | {s['crash_rate']:.1%} |",
        f"| goal error, median / p90 | {fmt(s['goal_error_median_m'], 'm')} / "
        f"{fmt(s['goal_error_p90_m'], 'm')} |",
        f"| tracking error, mean / p90 | {fmt(s['tracking_error_mean_m'], 'm')} / "
        f"{fmt(s['tracking_error_p90_m'], 'm')} |",
        f"| time to goal, median | {fmt(s['time_to_goal_median_s'], 's')} |",
        f"| compile | {s['compile_s']:.1f} s |",
        f"| run (compile excluded) | {s['wall_s']:.2f} s ({s['periods']} camera periods) |",
        f"| episodes / s | {s['episodes_per_s']:.3g} |",
        f"| simulated s / wall s | {s['sim_s_per_wall_s']:.3g} |",
        "",
        "## Outcomes",
        "",
        "| outcome | episodes | share |",
        "|---|---|---|",
        f"| success | {round(s['success_rate'] * n)} | {s['success_rate']:.1%} |",
    ]
    lines += [
        f"| {label} | {round(rate * n)} | {rate:.1%} |"
        for label, rate in s["failure_rates"].items()
    ]
    lines += [
        "",
        "## Worst and best parameter bins",
        "",
        "Equal-count bins per parameter; success rate with its Wilson 95 % interval.",
        "",
        "| parameter | worst bin | n | success | best bin | n | success |",
        "|---|---|---|---|---|---|---|",
    ]
    params = episode_parameters(result)
    success = np.asarray(result.out["success"], bool)
    for column, (label, _) in PLOTTED_PARAMETERS.items():
        b = binned_success(params[column], success, default_bins(n))
        order = np.lexsort((-b["n"], b["rate"]))  # lowest rate first; larger bins first on ties
        lines.append(f"| {label} | {_bin_text(b, order[0])} | {_bin_text(b, order[-1])} |")
    lines += ["", "## Plots", ""] + [f"![{p.stem}]({p.name})" for p in plots]
    lines += ["", "Per-episode parameters and metrics: [episodes.csv](episodes.csv)", ""]
    path = out / "report.md"
    path.write_text("\n".join(lines))
    return path


def write_all(result: VlnSweepResult, out: Path) -> dict[str, Path | list[Path]]:
    """Writes every output into ``out`` (created if missing)."""
    return write_outputs(result, out, write_summary, write_csv, write_plots, write_markdown)
