"""Sweep outputs: ``summary.json``, a per-airframe CSV, PNG plots and a Markdown report.

With several policies (:mod:`jaxfly.policy.spec`) every output holds all of them: ``policies`` in
the summary, a ``policy`` column in the CSV (one row per policy and airframe), one colour per
policy in the plots, one table row per policy in the report and the airframes where they
disagree.
"""

from __future__ import annotations

import io
import json
import math
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from jaxfly.dynamics import Airframe
from jaxfly.sim.sweep import SweepResult

SUMMARY_KEYS = (
    "policy",
    "scenario",
    "backend",
    "airframes",
    "seed",
    "success_rate",
    "crash_rate",
    "pos_err_median_m",
    "pos_err_p90_m",
    "track_err_mean_m",
    "wall_s",
    "env_steps_per_s",
    "policies",
)
# summary.json's entry per policy: its name there -> the key of the policy's run summary.
POLICY_KEYS = {
    "success_rate": "success_rate",
    "crash_rate": "crash_rate",
    "final_error_median_m": "pos_err_median_m",
    "final_error_p90_m": "pos_err_p90_m",
    "track_err_mean_m": "track_err_mean_m",
    "wall_s": "wall_s",
    "env_steps_per_s": "env_steps_per_s",
}
# Success is plotted against these (binned by quantile), one line per policy.
SUCCESS_PARAMETERS = ("mass_kg", "thrust_to_weight", "motor_tau_rise_s")
SUCCESS_BINS = 10

# CSV parameter column -> (plot label, log-scale x axis)
PLOTTED_PARAMETERS = {
    "mass_kg": ("mass [kg]", True),
    "thrust_to_weight": ("thrust-to-weight [-]", False),
    "motor_tau_rise_s": ("motor time constant, rising [s]", False),
    "torque_to_inertia": ("torque-to-inertia [rad/s^2]", False),
}


def airframe_table(airframes: Airframe) -> dict[str, np.ndarray]:
    """Per-airframe physical parameters (host NumPy), one column each."""
    a = airframes
    return {
        "mass_kg": np.asarray(a.mass),
        "thrust_to_weight": np.asarray(a.thrust_to_weight()),
        "torque_to_inertia": np.asarray(a.torque_to_inertia()),
        "motor_tau_rise_s": np.asarray(a.motor_tau_rise)[:, 0],
        "motor_tau_fall_s": np.asarray(a.motor_tau_fall)[:, 0],
        "arm_length_m": np.linalg.norm(np.asarray(a.rotor_positions)[:, 0, :2], axis=-1),
        "inertia_xx": np.asarray(a.inertia)[:, 0],
        "inertia_yy": np.asarray(a.inertia)[:, 1],
        "inertia_zz": np.asarray(a.inertia)[:, 2],
        "torque_constant_m": np.asarray(a.torque_constant)[:, 0],
        "disturbance_force_std_n": np.asarray(a.disturbance_force_std),
        "hover_command": np.asarray(a.hover_command()),
    }


def _nan_median(x: np.ndarray) -> np.ndarray:
    """Row-wise median over finite entries, NaN for rows without any (no warnings)."""
    out = np.full(x.shape[0], np.nan)
    for i, row in enumerate(x):
        finite = row[np.isfinite(row)]
        if finite.size:
            out[i] = np.median(finite)
    return out


def airframe_metrics(result: SweepResult, label: str | None = None) -> dict[str, np.ndarray]:
    """Per-airframe metrics of one policy (default: the first) over its K episodes.

    Errors are over the non-crashed episodes.
    """
    run = result.runs[label] if label is not None else None
    e = result.episodes if run is None else run.episodes
    success = result.success if run is None else run.success
    crash_time = np.where(e["crashed"], e["crash_time_s"], np.inf).min(axis=1)
    return {
        "success_rate": success.mean(axis=1),
        "crash_rate": e["crashed"].mean(axis=1),
        "nonfinite_rate": e["nonfinite"].mean(axis=1),
        "final_error_median_m": _nan_median(e["final_error_m"]),
        "track_error_median_m": _nan_median(e["track_error_m"]),
        "max_error_m": e["max_error_m"].max(axis=1),
        "first_crash_time_s": np.where(np.isfinite(crash_time), crash_time, np.nan),
    }


def _json_value(value: object) -> object:
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def write_summary(result: SweepResult, out: Path) -> Path:
    """Writes ``summary.json`` with exactly :data:`SUMMARY_KEYS` (the first policy's at the top).

    ``policies`` holds every policy's :data:`POLICY_KEYS` and ``compile_s``, by label.
    """
    summary = {key: _json_value(result.summary[key]) for key in SUMMARY_KEYS if key != "policies"}
    summary["policies"] = {
        label: {
            **{key: _json_value(run.summary[src]) for key, src in POLICY_KEYS.items()},
            "compile_s": run.compile_s,
        }
        for label, run in result.runs.items()
    }
    path = out / "summary.json"
    path.write_text(json.dumps(summary, indent=2) + "\n")
    return path


def write_csv(result: SweepResult, out: Path) -> Path:
    """Writes ``airframes.csv``: one row per policy and airframe, parameters then metrics."""
    params = airframe_table(result.airframes)
    header = ["policy", "airframe", *params, *airframe_metrics(result)]
    path = out / "airframes.csv"
    with path.open("w") as f:
        f.write(",".join(header) + "\n")
        for label in result.runs:
            columns = {
                "airframe": np.arange(result.config.airframes),
                **params,
                **airframe_metrics(result, label),
            }
            table = np.column_stack([np.asarray(v, float) for v in columns.values()])
            # Vectorised (a million rows take seconds); NaN (crashed: no error) is "nan".
            buffer = io.StringIO()
            np.savetxt(buffer, table, delimiter=",", fmt=["%d"] + ["%.6g"] * (table.shape[1] - 1))
            f.writelines(f"{label},{line}\n" for line in buffer.getvalue().splitlines())
    return path


def _pyplot() -> Any:
    import matplotlib  # the file backend is chosen only when a figure is written

    matplotlib.use("Agg")  # file output only; never open a window
    import matplotlib.pyplot as plt

    return plt


def _error_plot(result: SweepResult, column: str, label: str, log_x: bool, out: Path) -> Path:
    """Final error against one parameter, one colour per policy; crashes marked at the top."""
    plt = _pyplot()
    x = airframe_table(result.airframes)[column]
    per_policy = {name: airframe_metrics(result, name) for name in result.runs}
    errors = np.stack([m["final_error_median_m"] for m in per_policy.values()])
    ceiling = np.nanmax(errors) * 1.5 if np.any(np.isfinite(errors)) else 1.0
    fig, ax = plt.subplots(figsize=(6, 4))
    for i, (name, error) in enumerate(zip(per_policy, errors, strict=True)):
        crashed = np.isnan(error)
        colour = f"C{i}"
        ax.scatter(x[~crashed], error[~crashed], s=6, alpha=0.6, color=colour, label=name)
        ax.scatter(x[crashed], np.full(crashed.sum(), ceiling), s=10, marker="x", color=colour,
                   label=f"{name}: crashed (plotted at top)")  # fmt: skip
    radius = result.scenario.success_radius_m
    ax.axhline(radius, color="gray", ls="--", lw=1, label=f"success radius {radius} m")
    ax.set_xscale("log" if log_x else "linear")
    ax.set_yscale("log")
    title = f"{result.summary['policy']} / {result.config.scenario}"
    return _save(fig, ax, label, "final position error [m]", title, out / f"error_vs_{column}.png")


def _save(fig: Any, ax: Any, xlabel: str, ylabel: str, title: str, path: Path) -> Path:
    """Labels, legend, then the PNG (the figure is closed)."""
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    _pyplot().close(fig)
    return path


def success_by_bin(x: np.ndarray, success: np.ndarray, bins: int = SUCCESS_BINS) -> tuple:
    """Success rate in quantile bins of ``x``: (bin centres, rates, airframes per bin)."""
    edges = np.unique(np.quantile(x, np.linspace(0.0, 1.0, bins + 1)))
    which = np.clip(np.searchsorted(edges, x, side="right") - 1, 0, max(len(edges) - 2, 0))
    count = np.bincount(which, minlength=max(len(edges) - 1, 1))
    hits = np.bincount(which, weights=success, minlength=len(count))
    centres = 0.5 * (edges[:-1] + edges[1:]) if len(edges) > 1 else edges
    keep = count > 0
    return centres[keep], hits[keep] / count[keep], count[keep]


def _success_plot(result: SweepResult, column: str, label: str, log_x: bool, out: Path) -> Path:
    """Success rate against one parameter (quantile bins), one line per policy."""
    plt = _pyplot()
    x = airframe_table(result.airframes)[column]
    fig, ax = plt.subplots(figsize=(6, 4))
    for name in result.runs:
        centres, rate, _ = success_by_bin(x, airframe_metrics(result, name)["success_rate"])
        ax.plot(centres, rate, marker="o", ms=3, label=name)
    ax.set_xscale("log" if log_x else "linear")
    ax.set_ylim(-0.02, 1.02)
    title = f"success: {result.summary['policy']} / {result.config.scenario}"
    ylabel = f"success rate ({SUCCESS_BINS} quantile bins)"
    return _save(fig, ax, label, ylabel, title, out / f"success_vs_{column}.png")


def _success_map(result: SweepResult, name: str, out: Path, path_name: str) -> Path:
    plt = _pyplot()
    params = airframe_table(result.airframes)
    fig, ax = plt.subplots(figsize=(6, 4.5))
    sc = ax.scatter(
        params["thrust_to_weight"],
        params["torque_to_inertia"],
        c=airframe_metrics(result, name)["success_rate"],
        cmap="RdYlGn",
        vmin=0,
        vmax=1,
        s=8,
    )
    fig.colorbar(sc, ax=ax, label="success rate")
    ax.set_xlabel("thrust-to-weight [-]")
    ax.set_ylabel("torque-to-inertia [rad/s^2]")
    ax.set_title(f"success map: {name} / {result.config.scenario}")
    fig.tight_layout()
    path = out / path_name
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def write_plots(result: SweepResult, out: Path) -> list[Path]:
    """Error and success against parameters (policies overlaid), and a success map per policy.

    The first policy's map is ``success_map.png``, the others' ``success_map_<i>.png``.
    """
    paths = [
        _error_plot(result, column, label, log_x, out)
        for column, (label, log_x) in PLOTTED_PARAMETERS.items()
    ]
    paths += [
        _success_plot(result, column, *PLOTTED_PARAMETERS[column], out)
        for column in SUCCESS_PARAMETERS
    ]
    for i, name in enumerate(result.runs):
        paths.append(_success_map(result, name, out, f"success_map{f'_{i}' if i else ''}.png"))
    return paths


def _fmt(value: object, unit: str = "") -> str:
    return "n/a" if value is None or not np.isfinite(value) else f"{value:.4g}{unit}"


def _policy_rows(result: SweepResult) -> list[str]:
    """One table row per policy."""
    rows = [
        "| policy | success rate | crashes (incl. NaN) | final error median / p90 (non-crashed) | "
        "mean tracking error | rollout wall s (compile s) | env steps/s |",
        "|---|---|---|---|---|---|---|",
    ]
    for name, run in result.runs.items():
        r = run.summary
        rows.append(
            f"| `{name}` | {r['success_rate']:.1%} | {r['crash_rate']:.1%} | "
            f"{_fmt(r['pos_err_median_m'], ' m')} / {_fmt(r['pos_err_p90_m'], ' m')} | "
            f"{_fmt(r['track_err_mean_m'], ' m')} | {r['wall_s']:.3f} ({run.compile_s:.1f}) | "
            f"{r['env_steps_per_s']:.3g} |"
        )
    return rows


def disagreements(result: SweepResult) -> np.ndarray:
    """Airframes whose success rate differs between the policies (indices, most split first)."""
    rates = np.stack([airframe_metrics(result, name)["success_rate"] for name in result.runs])
    spread = rates.max(axis=0) - rates.min(axis=0)
    split = np.flatnonzero(spread > 0)
    return split[np.argsort(-spread[split], kind="stable")]


def _disagreement_rows(result: SweepResult, params: dict, limit: int = 10) -> list[str]:
    split = disagreements(result)
    names = list(result.runs)
    lines = [
        "## Where the policies disagree",
        "",
        f"{len(split)} of {result.config.airframes} airframes have different success rates "
        f"under {', '.join(f'`{n}`' for n in names)}"
        + (f"; the {min(limit, len(split))} most split:" if len(split) else "."),
        "",
    ]
    if not len(split):
        return lines
    rates = {n: airframe_metrics(result, n)["success_rate"] for n in names}
    lines += [
        "| airframe | mass [kg] | T/W | tau rise [s] | "
        + " | ".join(f"`{n}`" for n in names)
        + " |",
        "|---|---|---|---|" + "---|" * len(names),
    ]
    for i in split[:limit]:
        lines.append(
            f"| {i} | {params['mass_kg'][i]:.3g} | {params['thrust_to_weight'][i]:.2f} | "
            f"{params['motor_tau_rise_s'][i]:.3f} | "
            + " | ".join(f"{rates[n][i]:.0%}" for n in names)
            + " |"
        )
    return [*lines, ""]


def write_markdown(result: SweepResult, out: Path, plots: list[Path]) -> Path:
    """A short human-readable report: a row per policy, disagreements, worst airframes, plots."""
    s = result.summary
    first = next(iter(result.runs))
    metrics = airframe_metrics(result, first)
    params = airframe_table(result.airframes)
    worst = np.argsort(-np.nan_to_num(metrics["final_error_median_m"], nan=np.inf))[:5]
    lines = [
        f"# Sweep: {s['policy']} on {s['scenario']} ({s['backend']} dynamics)",
        "",
        f"{result.scenario.description}.",
        "",
        f"{s['airframes']} airframes x {result.config.initial_states} initial state(s), seed "
        f"{s['seed']}, {result.n_steps} steps at {result.config.control_rate_hz} Hz, "
        f"{result.n_devices} device(s); every policy flies the same airframes from the same "
        "initial states. Rollout wall time excludes compilation.",
        "",
        *_policy_rows(result),
        "",
    ]
    if len(result.runs) > 1:
        lines += _disagreement_rows(result, params)
    lines += [
        f"## Worst airframes (`{first}`)",
        "",
        "| airframe | mass [kg] | T/W | torque/inertia | tau rise [s] | final error [m] |",
        "|---|---|---|---|---|---|",
    ]
    for i in worst:
        err = metrics["final_error_median_m"][i]
        lines.append(
            f"| {i} | {params['mass_kg'][i]:.3g} | {params['thrust_to_weight'][i]:.2f} | "
            f"{params['torque_to_inertia'][i]:.0f} | {params['motor_tau_rise_s'][i]:.3f} | "
            f"{'crashed' if np.isnan(err) else f'{err:.3f}'} |"
        )
    lines += ["", "## Plots", ""] + [f"![{p.stem}]({p.name})" for p in plots]
    lines += [
        "",
        "Per-policy, per-airframe parameters and metrics: [airframes.csv](airframes.csv)",
        "",
    ]
    path = out / "report.md"
    path.write_text("\n".join(lines))
    return path


def write_outputs(
    result: Any,
    out: Path,
    summary: Callable[[Any, Path], Path],
    table: Callable[[Any, Path], Path],
    plots: Callable[[Any, Path], list[Path]],
    markdown: Callable[[Any, Path, list[Path]], Path],
) -> dict[str, Path | list[Path]]:
    """Writes a sweep's outputs into ``out`` (created if missing) with the given writers.

    The plots come first: the report links them.
    """
    out.mkdir(parents=True, exist_ok=True)
    plot_paths = plots(result, out)
    return {
        "summary": summary(result, out),
        "csv": table(result, out),
        "plots": plot_paths,
        "report": markdown(result, out, plot_paths),
    }


def write_all(result: SweepResult, out: Path) -> dict[str, Path | list[Path]]:
    """Writes every output into ``out`` (created if missing)."""
    return write_outputs(result, out, write_summary, write_csv, write_plots, write_markdown)
