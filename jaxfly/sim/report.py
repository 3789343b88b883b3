"""Sweep outputs: ``summary.json``, a per-airframe CSV, PNG plots and a Markdown report."""

from __future__ import annotations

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
)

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


def airframe_metrics(result: SweepResult) -> dict[str, np.ndarray]:
    """Per-airframe metrics aggregated over its K episodes (errors over non-crashed ones)."""
    e = result.episodes
    crash_time = np.where(e["crashed"], e["crash_time_s"], np.inf).min(axis=1)
    return {
        "success_rate": result.success.mean(axis=1),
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
    """Writes ``summary.json`` with exactly :data:`SUMMARY_KEYS`."""
    summary = {key: _json_value(result.summary[key]) for key in SUMMARY_KEYS}
    path = out / "summary.json"
    path.write_text(json.dumps(summary, indent=2) + "\n")
    return path


def write_csv(result: SweepResult, out: Path) -> Path:
    """Writes ``airframes.csv``: one row per airframe, parameters then metrics."""
    columns = {
        "airframe": np.arange(result.config.airframes),
        **airframe_table(result.airframes),
        **airframe_metrics(result),
    }
    path = out / "airframes.csv"
    table = np.column_stack([np.asarray(v, float) for v in columns.values()])
    # Vectorised (a million rows take seconds); NaN (crashed: no error) is written as "nan".
    np.savetxt(
        path,
        table,
        delimiter=",",
        header=",".join(columns),
        comments="",
        fmt=["%d"] + ["%.6g"] * (table.shape[1] - 1),
    )
    return path


def write_plots(result: SweepResult, out: Path) -> list[Path]:
    """Error against each parameter of :data:`PLOTTED_PARAMETERS`, and a success map."""
    import matplotlib

    matplotlib.use("Agg")  # file output only; never open a window
    import matplotlib.pyplot as plt

    params = airframe_table(result.airframes)
    metrics = airframe_metrics(result)
    error = metrics["final_error_median_m"]
    crashed = np.isnan(error)
    ceiling = np.nanmax(error) * 1.5 if np.any(~crashed) else 1.0
    paths = []
    for column, (label, log_x) in PLOTTED_PARAMETERS.items():
        fig, ax = plt.subplots(figsize=(6, 4))
        x = params[column]
        ax.scatter(x[~crashed], error[~crashed], s=6, alpha=0.6, label="flew")
        ax.scatter(
            x[crashed],
            np.full(crashed.sum(), ceiling),
            s=10,
            marker="x",
            color="red",
            label="crashed (plotted at top)",
        )
        ax.axhline(
            result.scenario.success_radius_m,
            color="gray",
            ls="--",
            lw=1,
            label=f"success radius {result.scenario.success_radius_m} m",
        )
        ax.set_xscale("log" if log_x else "linear")
        ax.set_yscale("log")
        ax.set_xlabel(label)
        ax.set_ylabel("final position error [m]")
        ax.set_title(f"{result.config.policy} / {result.config.scenario}")
        ax.legend(fontsize=7)
        fig.tight_layout()
        path = out / f"error_vs_{column}.png"
        fig.savefig(path, dpi=110)
        plt.close(fig)
        paths.append(path)
    fig, ax = plt.subplots(figsize=(6, 4.5))
    sc = ax.scatter(
        params["thrust_to_weight"],
        params["torque_to_inertia"],
        c=metrics["success_rate"],
        cmap="RdYlGn",
        vmin=0,
        vmax=1,
        s=8,
    )
    fig.colorbar(sc, ax=ax, label="success rate")
    ax.set_xlabel("thrust-to-weight [-]")
    ax.set_ylabel("torque-to-inertia [rad/s^2]")
    ax.set_title(f"success map: {result.config.policy} / {result.config.scenario}")
    fig.tight_layout()
    path = out / "success_map.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return [*paths, path]


def write_markdown(result: SweepResult, out: Path, plots: list[Path]) -> Path:
    """A short human-readable report linking the plots."""
    s = result.summary
    metrics = airframe_metrics(result)
    params = airframe_table(result.airframes)
    worst = np.argsort(-np.nan_to_num(metrics["final_error_median_m"], nan=np.inf))[:5]

    def fmt(value: object, unit: str = "") -> str:
        return "n/a (no valid episode)" if value is None else f"{value:.4g}{unit}"

    lines = [
        f"# Sweep: {s['policy']} on {s['scenario']} ({s['backend']} dynamics)",
        "",
        f"{result.scenario.description}.",
        "",
        f"{s['airframes']} airframes x {result.config.initial_states} initial state(s), seed "
        f"{s['seed']}, {result.n_steps} steps at {result.config.control_rate_hz} Hz, "
        f"{result.n_devices} device(s).",
        "",
        "| metric | value |",
        "|---|---|",
        f"| success rate | {s['success_rate']:.1%} |",
        f"| crash rate (incl. NaN states) | {s['crash_rate']:.1%} |",
        f"| final position error, median / p90 (non-crashed) | {fmt(s['pos_err_median_m'], ' m')}"
        f" / {fmt(s['pos_err_p90_m'], ' m')} |",
        f"| mean tracking error (non-crashed) | {fmt(s['track_err_mean_m'], ' m')} |",
        f"| rollout wall time (compile {result.compile_s:.1f} s excluded) | {s['wall_s']:.3f} s |",
        f"| environment steps / s | {s['env_steps_per_s']:.3g} |",
        "",
        "## Worst airframes",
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
    lines += ["", "Per-airframe parameters and metrics: [airframes.csv](airframes.csv)", ""]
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
