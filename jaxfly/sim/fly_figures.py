"""The paper's Fig. 4 (a grounding frame) and Fig. 5 (planned against flown) for one episode."""

from __future__ import annotations

from pathlib import Path

import cv2
from matplotlib.figure import Figure

from jaxfly.grounding.grid import GRID_MODES, axis_starts
from jaxfly.world import plot


def trajectory_png(episode: dict, path: Path) -> None:
    """Top and side views: scene, take-off, published goals, planned setpoints and flown path."""
    trace, layout = episode["trace"], episode["layout"]
    fig = Figure(figsize=(11, 4.2))  # no pyplot: files only, no display or global state
    top, side = fig.subplots(1, 2)
    plot.draw_top(top, layout.scene)
    plot.draw_side(side, layout.scene)
    flown, planned = trace.position, trace.setpoint
    for ax, (i, j) in ((top, (0, 1)), (side, (0, 2))):
        ax.plot(planned[:, i], planned[:, j], color="tab:blue", lw=1.5, label="planned (bridge)")
        ax.plot(flown[:, i], flown[:, j], color="tab:orange", lw=1.5, label="flown")
        ax.plot(flown[0, i], flown[0, j], "o", color="tab:green", label="take-off")
        goals = [r["goal"] for r in episode["records"] if r.get("action") == "publish"]
        for g in goals:
            ax.plot(g[i], g[j], "*", color="gold", ms=14, mec="k", label="goal")
        ax.autoscale()
    m = episode["metrics"]
    top.set_title(
        f"goal error {m['goal_error_m'] or 0:.2f} m, "
        f"tracking {m['tracking_error_mean_m'] or 0:.2f} m mean, "
        f"{'success' if m['success'] else m['failure']}"
    )
    handles, labels = top.get_legend_handles_labels()
    unique = dict(zip(labels, handles, strict=False))
    top.legend(unique.values(), unique.keys(), loc="lower right", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=90)


def frame_png(episode: dict, path: Path) -> None:
    """The last logged grounding frame with the 3x3 grid, the chosen cell and the goal's pixel."""
    if not episode["frames"]:
        return
    t, rgb, answer = next(
        (f for f in reversed(episode["frames"]) if f[2].valid), episode["frames"][-1]
    )
    scale = 4
    img = cv2.resize(rgb, None, fx=scale, fy=scale, interpolation=cv2.INTER_NEAREST)[
        :, :, ::-1
    ].copy()
    h, w = rgb.shape[:2]
    grid = GRID_MODES["3x3"]
    rows, cols = axis_starts(h, grid.rows), axis_starts(w, grid.cols)
    for v in rows[1:-1]:
        cv2.line(img, (0, v * scale), (w * scale, v * scale), (255, 255, 255), 1)
    for u in cols[1:-1]:
        cv2.line(img, (u * scale, 0), (u * scale, h * scale), (255, 255, 255), 1)
    if answer.cell >= 0:
        r, c = divmod(answer.cell, grid.cols)
        cv2.rectangle(
            img,
            (cols[c] * scale, rows[r] * scale),
            (cols[c + 1] * scale, rows[r + 1] * scale),
            (255, 128, 0),
            3,
        )
    if answer.pixel is not None and answer.valid:
        cv2.circle(
            img, (int(answer.pixel[0] * scale), int(answer.pixel[1] * scale)), 6, (0, 215, 255), -1
        )
    label = f"t={t:.1f}s {answer.region or 'invalid'} conf={answer.confidence:.2f} {answer.reason}"
    cv2.putText(img, label[:60], (8, 22), cv2.FONT_HERSHEY_SIMPLEX, 0.55, (255, 255, 255), 1)
    cv2.imwrite(str(path), img)
