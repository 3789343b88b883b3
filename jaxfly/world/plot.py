"""Top and side views of a scene with matplotlib (for reports, figures and logs).

Cylinders are drawn as circles (top) and rectangles (side), boxes as their yawed footprints and
vertical extents, capsules as thick lines; each in its instance's colour. Room boxes (floor,
walls, ceiling) are drawn as outlines so the objects stay visible.
"""

from __future__ import annotations

import jax
import numpy as np
from matplotlib.axes import Axes
from matplotlib.patches import Circle, Polygon, Rectangle

from jaxfly.world.scene import Scene, class_id

_ROOM = ("floor", "wall", "ceiling")


def _room_instance(s: Scene, inst: int) -> bool:
    return int(s.instance_class[inst]) in {class_id(n) for n in _ROOM}


def _box_corners(row: np.ndarray) -> np.ndarray:
    cx, cy, _, hx, hy, _, yaw = row
    c, s = np.cos(yaw), np.sin(yaw)
    local = np.array([[hx, hy], [-hx, hy], [-hx, -hy], [hx, -hy]])
    return local @ np.array([[c, s], [-s, c]]) + [cx, cy]


def draw_top(ax: Axes, scene: Scene, room: bool = True) -> None:
    """Draws the scene seen from above (x right, y up) on ``ax``."""
    s = jax.device_get(scene)
    colour = np.asarray(s.instance_colour)
    for k in np.nonzero(s.cylinder_mask)[0]:
        x, y, r, _, _ = s.cylinders[k]
        ax.add_patch(Circle((x, y), r, color=colour[s.cylinder_instance[k]], zorder=3))
    for k in np.nonzero(s.box_mask)[0]:
        inst = int(s.box_instance[k])
        is_room = _room_instance(s, inst)
        if is_room and (not room or int(s.instance_class[inst]) != class_id("wall")):
            continue
        ax.add_patch(
            Polygon(
                _box_corners(s.boxes[k]),
                closed=True,
                color=colour[inst],
                zorder=1 if is_room else 2,
            )
        )
    for k in np.nonzero(s.capsule_mask)[0]:
        row = s.capsules[k]
        ax.plot(
            [row[0], row[3]], [row[1], row[4]], color=colour[s.capsule_instance[k]], lw=2, zorder=3
        )
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")


def draw_side(ax: Axes, scene: Scene) -> None:
    """Draws the scene seen from the side (x right, z up) on ``ax`` (room boxes left out)."""
    s = jax.device_get(scene)
    colour = np.asarray(s.instance_colour)
    for k in np.nonzero(s.cylinder_mask)[0]:
        x, _, r, z0, z1 = s.cylinders[k]
        ax.add_patch(
            Rectangle((x - r, z0), 2 * r, z1 - z0, color=colour[s.cylinder_instance[k]], zorder=2)
        )
    for k in np.nonzero(s.box_mask)[0]:
        inst = int(s.box_instance[k])
        if _room_instance(s, inst):
            continue
        corners = _box_corners(s.boxes[k])
        cz, hz = s.boxes[k][2], s.boxes[k][5]
        x0, x1 = corners[:, 0].min(), corners[:, 0].max()
        ax.add_patch(Rectangle((x0, cz - hz), x1 - x0, 2 * hz, color=colour[inst], zorder=2))
    for k in np.nonzero(s.capsule_mask)[0]:
        row = s.capsules[k]
        ax.plot(
            [row[0], row[3]], [row[2], row[5]], color=colour[s.capsule_instance[k]], lw=2, zorder=3
        )
    ax.axhline(0.0, color="0.4", lw=1)
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("z [m]")
