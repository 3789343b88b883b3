"""Hand-made scenes for tests, demos and the onboard ``sim`` camera: upright cylinders in a room.

A floor (z = 0, instance 0), a back wall facing the camera (instance 1) and upright cylinders
standing on the floor (instances 2, 3, ...; the first is the referent by convention). Generated
layouts (:mod:`jaxfly.world.layouts`) are the general case; these keep small fixtures readable.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import NamedTuple

from jaxfly.world.scene import Scene, make_scene

FIRST_OBJECT = 2  # instance id of the first cylinder (after the floor and the back wall)
_HALF = 20.0  # half extent of the floor and the wall [m]: beyond any camera's view here


class Upright(NamedTuple):
    """An upright cylinder on the floor (a bin, a chair's bulk, an extinguisher)."""

    x: float
    y: float
    radius: float
    height: float
    name: str = "trash bin"
    colour: tuple[float, float, float] = (0.16, 0.55, 0.24)


def cylinder_room(
    objects: Sequence[Upright], wall_x: float = 4.5, capacity: int | None = None
) -> Scene:
    """A floor, a back wall at ``x = wall_x`` and the cylinders (padded to ``capacity`` rows)."""
    floor = [0.0, 0.0, -0.05, _HALF, _HALF, 0.05, 0.0]
    wall = [wall_x + 0.05, 0.0, _HALF, 0.05, _HALF, _HALF, 0.0]
    instances = [("floor", (0.47, 0.47, 0.47)), ("wall", (0.78, 0.75, 0.63))]
    instances += [(o.name, o.colour) for o in objects]
    n = len(objects)
    rows = [[o.x, o.y, o.radius, 0.0, o.height] for o in objects]
    cap = max(capacity or n, 1)
    return make_scene(
        rows or None,
        [floor, wall],
        None,
        (cap, 2, 1, cap + FIRST_OBJECT),
        instances=instances,
        cylinder_instance=list(range(FIRST_OBJECT, FIRST_OBJECT + n)),
        box_instance=[0, 1],
    )
