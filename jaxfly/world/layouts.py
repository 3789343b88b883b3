"""Scene generators from a seed (jit and vmap), in one registry by name.

* ``lab``: the paper's setting, an indoor volume of 6 x 5 x 3 m with marked operating bounds, a
  take-off pose and the three referents (trash bin, chair, fire extinguisher) placed within view of
  the take-off pose (chair to the left, bin ahead, extinguisher to the right, as in the paper's
  Table IV), positions, yaws, sizes and colours randomised (ranges in docs/world.md); any referent
  may be left out.
* ``lab_clutter``: the paper's cluttered runs, a chair, a tool case, two tripods, a table and a
  freestanding panel between the take-off pose and the trash bin.
* ``forest``: the planner benchmark's random forest (:mod:`jaxfly.world.forest`) as a layout.

A :class:`Layout` is a pytree: ``jax.vmap(lambda k: lab(k, spec))(keys)`` makes thousands.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Sequence

import jax
import jax.numpy as jnp
from flax import struct

from jaxfly.world import objects
from jaxfly.world.forest import DENSITIES, random_forest
from jaxfly.world.scene import (
    BOX_WIDTH,
    CAPSULE_WIDTH,
    CYLINDER_WIDTH,
    REFERENTS,
    Part,
    Scene,
    class_id,
)


@struct.dataclass
class Layout:
    """One generated world: the scene and the mission's frame of reference.

    Attributes:
        scene: The semantic scene.
        takeoff: (4,) take-off pose ``[x, y, z, yaw]`` (on the floor) [m, rad].
        bounds_half: (3,) half extents of the operating bounds, centred on the take-off position.
        referent_instance: (len(REFERENTS),) instance of each referent, -1 where absent.
    """

    scene: Scene
    takeoff: jax.Array
    bounds_half: jax.Array
    referent_instance: jax.Array


@dataclasses.dataclass(frozen=True)
class LabSpec:
    """Distribution of a lab layout (metres, degrees; the take-off pose is the origin, facing +x).

    Attributes:
        room_x: Room extent along x (the take-off pose at x = 0).
        room_y: Room extent along y.
        room_height: Ceiling height.
        bounds_half: Operating bounds' half extents about the take-off position.
        present: Which referents (in ``REFERENTS`` order) are placed.
        bearing_deg: Bearing range of each referent from the take-off pose (+ is left).
        distance_m: Distance range of each referent from the take-off pose.
        min_gap_m: Least floor gap between two objects' footprints.
        candidates: Candidate placements per object (the first that keeps the gap is taken).
        clutter: Clutter objects placed between take-off and the bin (``lab_clutter``).
        clutter_x: Distance band of the clutter along x.
        clutter_y: Lateral band of the clutter.
    """

    room_x: tuple[float, float] = (-1.5, 4.5)
    room_y: tuple[float, float] = (-2.5, 2.5)
    room_height: float = 3.0
    bounds_half: tuple[float, float, float] = (4.0, 2.2, 1.5)
    present: tuple[bool, bool, bool] = (True, True, True)
    bearing_deg: tuple[tuple[float, float], ...] = ((-4.0, 4.0), (12.0, 22.0), (-22.0, -12.0))
    distance_m: tuple[tuple[float, float], ...] = ((2.2, 3.2), (1.8, 3.0), (1.8, 3.0))
    min_gap_m: float = 0.25
    candidates: int = 24
    clutter: tuple[str, ...] = ()
    clutter_x: tuple[float, float] = (0.8, 2.6)
    clutter_y: tuple[float, float] = (-1.8, 1.8)


CLUTTER = ("chair", "tool case", "tripod", "tripod", "table", "panel")
LAB = LabSpec()
LAB_CLUTTER = LabSpec(
    present=(True, False, False),
    distance_m=((3.0, 3.6), (1.8, 3.0), (1.8, 3.0)),
    clutter=CLUTTER,
)

_WALL = 0.1  # wall, floor and ceiling thickness [m]


def _room(spec: LabSpec) -> list[tuple[str, Part]]:
    """Floor, four walls and the ceiling as boxes (outside the room's free volume)."""
    (x0, x1), (y0, y1), top = spec.room_x, spec.room_y, spec.room_height
    cx, cy, hx, hy = 0.5 * (x0 + x1), 0.5 * (y0 + y1), 0.5 * (x1 - x0), 0.5 * (y1 - y0)
    t = 0.5 * _WALL

    def slab(*row: float) -> Part:
        return Part(
            jnp.zeros((0, CYLINDER_WIDTH)),
            jnp.asarray([row + (0.0,)], jnp.float32),
            jnp.zeros((0, CAPSULE_WIDTH)),
        )

    walls = [
        slab(x1 + t, cy, 0.5 * top, t, hy + _WALL, 0.5 * top),
        slab(x0 - t, cy, 0.5 * top, t, hy + _WALL, 0.5 * top),
        slab(cx, y1 + t, 0.5 * top, hx, t, 0.5 * top),
        slab(cx, y0 - t, 0.5 * top, hx, t, 0.5 * top),
    ]
    floor = slab(cx, cy, -t, hx + _WALL, hy + _WALL, t)
    ceiling = slab(cx, cy, top + t, hx + _WALL, hy + _WALL, t)
    return [("floor", floor)] + [("wall", w) for w in walls] + [("ceiling", ceiling)]


def assemble(items: Sequence[tuple[str, Part, jax.Array, jax.Array]]) -> Scene:
    """A scene of one instance per item ``(class name, part, rgb (3,), present)`` (traceable)."""
    rows: dict[str, list[jax.Array]] = {"cylinders": [], "boxes": [], "capsules": []}
    owner: dict[str, list[jax.Array]] = {k: [] for k in rows}
    live: dict[str, list[jax.Array]] = {k: [] for k in rows}
    for index, (_, part, _, present) in enumerate(items):
        for field in rows:
            arr = getattr(part, field)
            rows[field].append(arr)
            owner[field].append(jnp.full((arr.shape[0],), index, jnp.int32))
            live[field].append(jnp.full((arr.shape[0],), present, bool))
    widths = {"cylinders": CYLINDER_WIDTH, "boxes": BOX_WIDTH, "capsules": CAPSULE_WIDTH}

    def cat(field: str) -> tuple[jax.Array, jax.Array, jax.Array]:
        arr = jnp.concatenate(rows[field]) if rows[field] else jnp.zeros((0, widths[field]))
        if arr.shape[0] == 0:  # keep one masked row so every type has a shape
            return jnp.zeros((1, widths[field])), jnp.zeros((1,), bool), jnp.zeros((1,), jnp.int32)
        return arr.astype(jnp.float32), jnp.concatenate(live[field]), jnp.concatenate(owner[field])

    (cyl, cyl_m, cyl_i), (box, box_m, box_i), (cap, cap_m, cap_i) = map(cat, rows)
    return Scene(
        cylinders=cyl,
        cylinder_mask=cyl_m,
        cylinder_instance=cyl_i,
        boxes=box,
        box_mask=box_m,
        box_instance=box_i,
        capsules=cap,
        capsule_mask=cap_m,
        capsule_instance=cap_i,
        instance_class=jnp.asarray([class_id(name) for name, *_ in items], jnp.int32),
        instance_colour=jnp.stack([jnp.asarray(rgb, jnp.float32) for _, _, rgb, _ in items]),
        instance_mask=jnp.stack([jnp.asarray(p, bool) for *_, p in items]),
    )


def _pick(
    xy: jax.Array,
    radius: jax.Array,
    placed: list[tuple[jax.Array, jax.Array]],
    gap: float,
) -> jax.Array:
    """The first candidate (rows of ``xy``) whose footprint keeps ``gap`` from every placed one.

    Returns:
        (xy (2,), whether it fits); when none fits, the first candidate and False.
    """
    ok = jnp.ones(xy.shape[0], bool)
    for p_xy, p_r in placed:
        ok &= jnp.linalg.norm(xy - p_xy, axis=1) >= radius + p_r + gap
    return xy[jnp.argmax(ok)], jnp.any(ok)


def lab(key: jax.Array, spec: LabSpec = LAB) -> Layout:
    """A lab layout from a key: room, referents (and clutter for ``lab_clutter``)."""
    keys = jax.random.split(key, 3 * len(REFERENTS) + 3 * len(spec.clutter) + 1)
    items: list[tuple[str, Part, jax.Array, jax.Array]] = [
        (name, part, objects.colour(keys[-1], name), jnp.asarray(True))
        for name, part in _room(spec)
    ]
    placed: list[tuple[jax.Array, jax.Array]] = [(jnp.zeros(2), jnp.asarray(0.5))]  # take-off area
    referent_instance = []
    for i, name in enumerate(REFERENTS):
        k_shape, k_where, k_col = keys[3 * i : 3 * i + 3]
        template = objects.TEMPLATES[name](k_shape)
        k_b, k_d, k_y = jax.random.split(k_where, 3)
        n = spec.candidates
        bearing = jnp.deg2rad(
            jax.random.uniform(
                k_b, (n,), minval=spec.bearing_deg[i][0], maxval=spec.bearing_deg[i][1]
            )
        )
        dist = jax.random.uniform(
            k_d, (n,), minval=spec.distance_m[i][0], maxval=spec.distance_m[i][1]
        )
        xy, _ = _pick(  # three referents in wide bearing bins always find room
            jnp.stack([dist * jnp.cos(bearing), dist * jnp.sin(bearing)], 1),
            template.footprint,
            placed,
            spec.min_gap_m,
        )
        yaw = _yaw_facing_takeoff(xy) + jax.random.uniform(k_y, (), minval=-0.6, maxval=0.6)
        if spec.present[i]:
            placed.append((xy, template.footprint))
        referent_instance.append(len(items) if spec.present[i] else -1)
        items.append(
            (
                name,
                objects.place(template.part, xy, yaw),
                objects.colour(k_col, name),
                jnp.asarray(spec.present[i]),
            )
        )
    base = 3 * len(REFERENTS)
    for j, name in enumerate(spec.clutter):
        k_shape, k_where, k_col = keys[base + 3 * j : base + 3 * j + 3]
        template = objects.TEMPLATES[name](k_shape)
        k_x, k_yy, k_yaw = jax.random.split(k_where, 3)
        n = spec.candidates
        xy = jnp.stack(
            [
                jax.random.uniform(k_x, (n,), minval=spec.clutter_x[0], maxval=spec.clutter_x[1]),
                jax.random.uniform(k_yy, (n,), minval=spec.clutter_y[0], maxval=spec.clutter_y[1]),
            ],
            1,
        )
        xy, fits = _pick(xy, template.footprint, placed, spec.min_gap_m)
        # Clutter that finds no room is left out rather than overlapping another object.
        placed.append((xy, jnp.where(fits, template.footprint, -1e3)))
        yaw = jax.random.uniform(k_yaw, (), minval=-jnp.pi, maxval=jnp.pi)
        items.append(
            (
                name,
                objects.place(template.part, xy, yaw),
                objects.colour(k_col, name),
                fits,
            )
        )
    return Layout(
        scene=assemble(items),
        takeoff=jnp.zeros(4, jnp.float32),
        bounds_half=jnp.asarray(spec.bounds_half, jnp.float32),
        referent_instance=jnp.asarray(referent_instance, jnp.int32),
    )


def _yaw_facing_takeoff(xy: jax.Array) -> jax.Array:
    """Yaw that turns an object's +x towards the take-off point (a chair faces the drone)."""
    return jnp.arctan2(-xy[1], -xy[0])


def lab_clutter(key: jax.Array, spec: LabSpec = LAB_CLUTTER) -> Layout:
    """A cluttered lab layout: the bin behind clutter (see :data:`LAB_CLUTTER`)."""
    return lab(key, spec)


def forest(key: jax.Array, density: str = "mid") -> Layout:
    """The planner benchmark's forest as a layout (take-off at the origin, no room or referents)."""
    if density not in DENSITIES:
        raise ValueError(f"unknown forest density {density!r}; choose from {', '.join(DENSITIES)}")
    keep_out = jnp.asarray([[0.0, 0.0, 1.0], [7.0, 0.0, 1.0]])
    return Layout(
        scene=random_forest(key, DENSITIES[density], keep_out),
        takeoff=jnp.zeros(4, jnp.float32),
        bounds_half=jnp.asarray([9.0, 4.0, 1.5], jnp.float32),
        referent_instance=jnp.full((len(REFERENTS),), -1, jnp.int32),
    )


GENERATORS: dict[str, Callable[[jax.Array], Layout]] = {
    "lab": lab,
    "lab_clutter": lab_clutter,
    "forest": forest,
}


def generator(name: str) -> Callable[[jax.Array], Layout]:
    """The generator registered as ``name``.

    Raises:
        ValueError: For an unknown name (the message lists the choices).
    """
    if name not in GENERATORS:
        raise ValueError(f"unknown scene {name!r}; choose from {', '.join(GENERATORS)}")
    return GENERATORS[name]


def generate(name: str, key: jax.Array, count: int | None = None) -> Layout:
    """One layout (``count=None``) or ``count`` layouts on a leading axis, jitted."""
    gen = generator(name)
    if count is None:
        return jax.jit(gen)(key)
    return jax.jit(jax.vmap(gen))(jax.random.split(key, count))
