"""The paper's Fig. 4 (a grounding frame) and Fig. 5 (planned against flown) for one episode."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import cv2
import numpy as np
from matplotlib.figure import Figure

from jaxfly.grounding.grid import GRID_MODES, axis_starts
from jaxfly.world import plot
from jaxfly.world.scene import Scene


def trajectory_png(episode: dict, path: Path) -> None:
    """Fig. 5 of an episode of the single-episode runner (:func:`trajectory_figure`)."""
    trace = episode["trace"]
    goals = [r["goal"] for r in episode["records"] if r.get("action") == "publish"]
    title = outcome_title(episode["metrics"])
    trajectory_figure(episode["layout"].scene, trace.position, trace.setpoint, goals, title, path)


def trajectory_figure(
    scene: Scene,
    flown: np.ndarray,
    planned: np.ndarray,
    goals: Sequence[np.ndarray],
    title: str,
    path: Path,
) -> None:
    """Top and side views: scene, take-off, published goals, planned setpoints and flown path.

    Args:
        scene: The episode's scene.
        flown: Flown positions (T, 3).
        planned: The bridge's setpoints at the same ticks (T, 3).
        goals: Published goals.
        title: Above the top view.
        path: The PNG written.
    """
    fig = Figure(figsize=(11, 4.2))  # no pyplot: files only, no display or global state
    top, side = fig.subplots(1, 2)
    plot.draw_top(top, scene)
    plot.draw_side(side, scene)
    for ax, (i, j) in ((top, (0, 1)), (side, (0, 2))):
        ax.plot(planned[:, i], planned[:, j], color="tab:blue", lw=1.5, label="planned (bridge)")
        ax.plot(flown[:, i], flown[:, j], color="tab:orange", lw=1.5, label="flown")
        ax.plot(flown[0, i], flown[0, j], "o", color="tab:green", label="take-off")
        for g in goals:
            ax.plot(g[i], g[j], "*", color="gold", ms=14, mec="k", label="goal")
        ax.autoscale()
    top.set_title(title)
    handles, labels = top.get_legend_handles_labels()
    unique = dict(zip(labels, handles, strict=False))
    top.legend(unique.values(), unique.keys(), loc="lower right", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=90)


def outcome_title(m: dict) -> str:
    """A figure title from an episode record: goal error, tracking error, outcome."""
    return (
        f"goal error {m['goal_error_m'] or 0:.2f} m, "
        f"tracking {m['tracking_error_mean_m'] or 0:.2f} m mean, "
        f"{'success' if m['success'] else m['failure']}"
    )


def frame_png(episode: dict, path: Path) -> None:
    """Fig. 4 of an episode of the single-episode runner: its last valid grounding frame."""
    if not episode["frames"]:
        return
    t, rgb, answer = next(
        (f for f in reversed(episode["frames"]) if f[2].valid), episode["frames"][-1]
    )
    label = f"t={t:.1f}s {answer.region or 'invalid'} conf={answer.confidence:.2f} {answer.reason}"
    pixel = answer.pixel if answer.pixel is not None and answer.valid else None
    frame_figure(rgb, answer.cell, pixel, label, path)


def frame_figure(
    rgb: np.ndarray, cell: int, pixel: Sequence[float] | None, label: str, path: Path
) -> None:
    """A grounding frame with the 3x3 grid, the chosen cell and the goal's pixel, enlarged 4x.

    Args:
        rgb: The frame (H, W, 3), uint8.
        cell: The chosen cell (row-major; < 0: none).
        pixel: The goal's pixel (u, v), or None.
        label: Drawn in the top-left corner.
        path: The PNG written.
    """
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
    if cell >= 0:
        r, c = divmod(cell, grid.cols)
        cv2.rectangle(
            img,
            (cols[c] * scale, rows[r] * scale),
            (cols[c + 1] * scale, rows[r + 1] * scale),
            (255, 128, 0),
            3,
        )
    if pixel is not None:
        cv2.circle(img, (int(pixel[0] * scale), int(pixel[1] * scale)), 6, (0, 215, 255), -1)
    cv2.putText(img, label[:60], (8, 22), cv2.FONT_HERSHEY_SIMPLEX, 0.55, (255, 255, 255), 1)
    cv2.imwrite(str(path), img)
