"""``tables.md`` and ``tables.json``: each simulated table beside the paper's numbers."""

from __future__ import annotations

import json
from pathlib import Path

from jaxfly.jsonsafe import json_ready
from jaxfly.sim.episode_metrics import FAILURES


def _f(x: float | None, digits: int = 2, scale: float = 1.0, unit: str = "") -> str:
    return "n/a" if x is None else f"{scale * x:.{digits}f}{unit}"


def _pct(x: float | None) -> str:
    return "n/a" if x is None else f"{100 * x:.0f} %"


def _table_i(t: dict) -> list[str]:
    lines = [
        "## Table I: open-vocabulary object-goal navigation (lab)",
        "",
        "| referent | flights | success (95 % CI) | paper | goal err. cm | paper | track err. cm "
        "| paper | collisions |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for r in [*t["rows"], t["overall"]]:
        lo, hi = r["success_ci95"]
        p = r["paper"]
        lines.append(
            f"| {r['referent']} | {r['flights']} | {_f(r['success_rate'])} ({lo:.2f}-{hi:.2f}) "
            f"| {p['success_rate']:.2f} | {_f(r['goal_error_cm'])} | {p['goal_error_cm']:.2f} "
            f"| {_f(r['tracking_error_cm'])} | {p['tracking_error_cm']:.2f} | {r['collisions']} |"
        )
    lines += ["", f"The paper flew {t['paper_flights_per_referent']} flights per referent."]
    stages = t.get("compute_per_stage")
    if stages:
        lines += [
            "",
            "Compute per stage (the simulated stand-in for the paper's GPU-utilisation column: "
            "device time per simulated second of one episode, each stage timed on its own):",
            "",
            "| stage | ms per simulated s | share |",
            "|---|---|---|",
        ]
        lines += [
            f"| {name} | {s['ms_per_sim_s']:.3g} | {_pct(s['share'])} |"
            for name, s in stages.items()
        ]
    return lines


def _table_ii(t: dict) -> list[str]:
    p = t["paper"]
    lines = [
        "## Table II: VLM inference timing",
        "",
        f"Modelled in the loop: {t['modelled_total_s']:.2f} s per answer ({t['modelled_note']}).",
        "",
        "| stage | median s | p95 s | max s | source |",
        "|---|---|---|---|---|",
    ]
    for name, label in (("time_to_first_token_s", "time to first token"), ("total_s", "total")):
        q = p[name]
        lines.append(
            f"| {label} | {q['median']:.2f} | {q['p95']:.2f} | {q['max']:.2f} "
            f"| paper (N = {p['queries']}) |"
        )
        m = t.get("measured", {}).get(name)
        if m:
            lines.append(
                f"| {label} | {m['median']:.2f} | {m['p95']:.2f} | {m['max']:.2f} "
                f"| measured (N = {m['n']}) |"
            )
    return lines


def _table_iii(t: dict) -> list[str]:
    lines = [
        "## Table III: grounding resolution (replayed frames)",
        "",
        f"{t['frames_with_referent']} logged frames with the referent in view; a goal is valid "
        f"within {t['tolerance_m']} m (horizontal) of the referent's footprint. Jitter: between "
        f"consecutive valid frames of a flight; hover jitter: only where the camera moved less "
        f"than {t['hover_m']} m between them.",
    ]
    variants = (
        ("rows", "As sensed"),
        ("rows_low_texture", f"Low-texture referent ({_pct(t['low_texture_invalid'])} of its "
                             "pixels without depth, the paper's reading of its single pixel)"),
    )  # fmt: skip
    for key, title in variants:
        lines += [
            "",
            f"{title}:",
            "",
            "| grid | valid-goal rate | paper | jitter m | hover jitter m | paper | depth valid "
            "| median err. m |",
            "|---|---|---|---|---|---|---|---|",
        ]
        for r in t[key]:
            p = r["paper"]
            lines.append(
                f"| {r['grid']} | {_f(r.get('valid_goal_rate'))} | {p['valid_goal_rate']:.2f} "
                f"| {_f(r.get('jitter_m'))} | {_f(r.get('hover_jitter_m'))} "
                f"| {p['jitter_m']:.2f} | {_f(r.get('depth_valid_rate'))} "
                f"| {_f(r.get('median_error_m'))} |"
            )
    return lines


def _table_iv(t: dict) -> list[str]:
    lines = [
        "## Table IV: region selection by prompted referent (replayed frames)",
        "",
        f"{t['frames']} logged frames, each asked for every referent.",
        "",
        "| prompted referent | in view | true region | not visible | paper | modal region "
        "| paper | share | paper |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for r in t["rows"]:
        p = r["paper"]
        lines.append(
            f"| {r['referent']} | {_pct(r['in_view_rate'])} | {r['true_region'] or 'absent'} "
            f"| {_pct(r['not_visible'])} | {_pct(p['not_visible'])} | {r['modal_region']} "
            f"| {p['modal_region']} | {_pct(r['share'])} | {_pct(p['share'])} |"
        )
    return lines


def _table_v(t: dict) -> list[str]:
    p = t["paper"]
    lines = [
        "## Table V: cluttered flights (trash bin)",
        "",
        f"{t['flights']} flights: {t['executed']} executed (paper: {p['executed']} of "
        f"{p['flights']}), {t['successes']} successes, {t['safe_no_commits']} safe no-commits "
        f"(paper: {p['safe_no_commits']}), {t['collisions']} collisions "
        f"({t['collisions_after_commit']} after a committed goal; paper: {p['collisions']}).",
        "",
        "| run (seed) | goal err. cm | mean track. err. cm | p90 track. err. cm | success |",
        "|---|---|---|---|---|",
    ]
    for r in t["runs"]:
        lines.append(
            f"| {r['seed']} | {_f(r['goal_error_cm'])} | {_f(r['tracking_mean_cm'])} "
            f"| {_f(r['tracking_p90_cm'])} | {'yes' if r['success'] else 'no'} |"
        )
    m, pm = t["mean"], p["mean"]
    lines.append(
        f"| **mean** | {_f(m['goal_error_cm'])} | {_f(m['tracking_mean_cm'])} "
        f"| {_f(m['tracking_p90_cm'])} | |"
    )
    lines.append(
        f"| paper mean | {pm['goal_error_cm']:.2f} | {pm['tracking_mean_cm']:.1f} "
        f"| {pm['tracking_p90_cm']:.1f} | |"
    )
    return lines


def _failures(t: dict) -> list[str]:
    sets = list(t)
    lines = [
        "## Failure attribution",
        "",
        "| label | " + " | ".join(sets) + " |",
        "|---|" + "---|" * len(sets),
        "| success | "
        + " | ".join(f"{t[s]['successes']} / {t[s]['flights']}" for s in sets)
        + " |",
    ]
    for label in FAILURES:
        cells = [t[s]["labels"][label] for s in sets]
        if any(c["count"] for c in cells):
            lines.append(
                f"| {label} | "
                + " | ".join(f"{c['count']} ({_pct(c['share'])})" for c in cells)
                + " |"
            )
    return lines


SECTIONS = {
    "table_I": _table_i,
    "table_II": _table_ii,
    "table_III": _table_iii,
    "table_IV": _table_iv,
    "table_V": _table_v,
    "failure_attribution": _failures,
}


def write(report: dict, out: Path) -> tuple[Path, Path]:
    """Writes ``tables.json`` (the report as is) and ``tables.md`` (every table it holds)."""
    out.mkdir(parents=True, exist_ok=True)
    json_path, md_path = out / "tables.json", out / "tables.md"
    json_path.write_text(json.dumps(json_ready(report), indent=2) + "\n")
    lines = ["# The paper's tables in simulation", "", report["header"], ""]
    for key, section in SECTIONS.items():
        if key in report:
            lines += [*section(report[key]), ""]
    figures = report.get("figures") or []
    if figures:
        lines += ["## Figures", ""] + [f"![{Path(f).stem}]({Path(f).name})" for f in figures]
    md_path.write_text("\n".join(lines) + "\n")
    return md_path, json_path
