"""The semantic scene: primitives of fixed capacity, with instances, classes and colours.

One :class:`Scene` serves the whole stack: the camera renders it, the map rasterises it, the
oracle grounder reads its instance ids, the dynamics collides with it, the plots draw it and MuJoCo
loads its MJCF export. Capacities are fixed and unused rows are masked, so thousands of layouts
``vmap`` and a new layout of the same capacity never recompiles.

Primitive rows (world ENU, z up, metres, radians):

* vertical cylinder ``[x, y, radius, z_min, z_max]``;
* yawed box ``[cx, cy, cz, hx, hy, hz, yaw]`` (centre, half extents in its own frame, yaw about z);
* capsule ``[x0, y0, z0, x1, y1, z1, radius]`` (a segment swept by a sphere: tripod legs, hoses).

Every primitive belongs to an instance (``*_instance``, an index into the instance table); every
instance has a class (an index into :data:`CLASSES`) and an RGB colour in [0, 1].
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

# The class table. Referents and clutter of the paper's indoor flights, then the room and the
# generic obstacles of the forest benchmark.
CLASSES: tuple[str, ...] = (
    "floor",
    "wall",
    "ceiling",
    "trash bin",
    "chair",
    "fire extinguisher",
    "table",
    "tool case",
    "tripod",
    "panel",
    "pole",
    "obstacle",
)
REFERENTS: tuple[str, ...] = ("trash bin", "chair", "fire extinguisher")

CYLINDER_WIDTH, BOX_WIDTH, CAPSULE_WIDTH = 5, 7, 7


def class_id(name: str) -> int:
    """Index of a class name in :data:`CLASSES`.

    Raises:
        ValueError: For an unknown name (the message lists the known ones).
    """
    try:
        return CLASSES.index(name)
    except ValueError:
        raise ValueError(
            f"unknown class name {name!r}; known classes: {', '.join(CLASSES)}"
        ) from None


class Capacity(NamedTuple):
    """Row counts of a scene: cylinders, boxes, capsules and instances."""

    cylinders: int
    boxes: int
    capsules: int = 1
    instances: int = 1


@struct.dataclass
class Scene:
    """Fixed-capacity semantic scene (a pytree: batch it with a leading axis and ``vmap``).

    Attributes:
        cylinders: Vertical cylinders ``[x, y, radius, z_min, z_max]``, shape (C, 5).
        cylinder_mask: Which cylinder rows are real, (C,) bool.
        cylinder_instance: Instance of each cylinder, (C,) int32.
        boxes: Boxes ``[cx, cy, cz, hx, hy, hz, yaw]``, shape (B, 7).
        box_mask: Which box rows are real, (B,) bool.
        box_instance: Instance of each box, (B,) int32.
        capsules: Capsules ``[x0, y0, z0, x1, y1, z1, radius]``, shape (K, 7).
        capsule_mask: Which capsule rows are real, (K,) bool.
        capsule_instance: Instance of each capsule, (K,) int32.
        instance_class: Class of each instance (index into :data:`CLASSES`), (I,) int32.
        instance_colour: RGB of each instance in [0, 1], (I, 3).
        instance_mask: Which instances exist, (I,) bool.
    """

    cylinders: jax.Array
    cylinder_mask: jax.Array
    cylinder_instance: jax.Array
    boxes: jax.Array
    box_mask: jax.Array
    box_instance: jax.Array
    capsules: jax.Array
    capsule_mask: jax.Array
    capsule_instance: jax.Array
    instance_class: jax.Array
    instance_colour: jax.Array
    instance_mask: jax.Array

    @property
    def capacity(self) -> Capacity:
        """The row counts (static: they shape every compiled program that takes the scene)."""
        return Capacity(
            self.cylinders.shape[-2],
            self.boxes.shape[-2],
            self.capsules.shape[-2],
            self.instance_class.shape[-1],
        )


class Part(NamedTuple):
    """Primitive rows of one instance, before padding (numpy, any counts)."""

    cylinders: np.ndarray
    boxes: np.ndarray
    capsules: np.ndarray


def _rows(rows: np.ndarray | Sequence | None, width: int, field: str) -> np.ndarray:
    """Validates primitive rows into a float32 (M, width) array (M may be 0)."""
    arr = np.asarray(rows if rows is not None else np.zeros((0, width)), np.float32)
    if arr.size == 0:
        return np.zeros((0, width), np.float32)
    if arr.ndim == 1:
        arr = arr[None, :]
    if arr.ndim != 2 or arr.shape[1] != width:
        raise ValueError(f"{field} must be rows of {width} numbers; got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{field} holds a non-finite value")
    return arr


def _check_sizes(cyl: np.ndarray, box: np.ndarray, cap: np.ndarray) -> None:
    """Raises ValueError for a primitive of zero or negative size, naming the field and row."""
    checks = (
        ("cylinders radius", cyl[:, 2] if len(cyl) else np.zeros(0)),
        ("cylinders height (z_max - z_min)", cyl[:, 4] - cyl[:, 3] if len(cyl) else np.zeros(0)),
        ("boxes half extents", box[:, 3:6].min(axis=1) if len(box) else np.zeros(0)),
        ("capsules radius", cap[:, 6] if len(cap) else np.zeros(0)),
    )
    for field, values in checks:
        bad = np.nonzero(~(values > 0))[0]
        if bad.size:
            raise ValueError(f"{field} must be > 0; row {int(bad[0])} has {float(values[bad[0]])}")


def make_scene(
    cylinders: np.ndarray | Sequence | None = None,
    boxes: np.ndarray | Sequence | None = None,
    capsules: np.ndarray | Sequence | None = None,
    capacity: Sequence[int] | None = None,
    *,
    instances: Sequence[tuple[str, tuple[float, float, float]]] | None = None,
    cylinder_instance: Sequence[int] | None = None,
    box_instance: Sequence[int] | None = None,
    capsule_instance: Sequence[int] | None = None,
) -> Scene:
    """Builds a scene from primitive rows, padded to ``capacity``.

    Without ``instances`` every primitive is an instance of its own of class ``"obstacle"`` (grey),
    which is what planning benchmarks need.

    Args:
        cylinders: Rows ``[x, y, radius, z_min, z_max]``.
        boxes: Rows ``[cx, cy, cz, hx, hy, hz, yaw]``.
        capsules: Rows ``[x0, y0, z0, x1, y1, z1, radius]``.
        capacity: ``(C, B[, K[, I]])`` rows to pad to (default: the counts given, at least 1).
        instances: ``(class name, rgb)`` per instance.
        cylinder_instance: Instance index of each cylinder row (with ``instances``).
        box_instance: Instance index of each box row.
        capsule_instance: Instance index of each capsule row.

    Raises:
        ValueError: Wrong row width, a non-finite value, a zero-size primitive, more rows than the
            capacity, an unknown class name or an instance index out of range (the message names
            the field).
    """
    cyl = _rows(cylinders, CYLINDER_WIDTH, "cylinders")
    box = _rows(boxes, BOX_WIDTH, "boxes")
    cap = _rows(capsules, CAPSULE_WIDTH, "capsules")
    _check_sizes(cyl, box, cap)
    counts = (len(cyl), len(box), len(cap))
    cap_given = tuple(int(c) for c in capacity) if capacity is not None else ()
    if len(cap_given) not in (0, 2, 3, 4):
        raise ValueError(f"capacity must be (C, B[, K[, I]]); got {capacity}")
    rows = tuple(max(n, 1) for n in counts)
    rows = cap_given[:3] + rows[len(cap_given[:3]) :]
    for name, got, room in zip(("cylinders", "boxes", "capsules"), counts, rows, strict=True):
        if got > room:
            raise ValueError(f"scene has {got} {name}, over the capacity of {room}")
    if instances is None:
        # One instance slot per primitive slot, so that scenes of one capacity share one shape.
        starts = np.cumsum((0,) + rows)
        owner = [np.arange(starts[i], starts[i] + counts[i], dtype=np.int32) for i in range(3)]
        instances = [("obstacle", (0.55, 0.55, 0.55))] * int(starts[3])
        mask_instances = np.concatenate(
            [np.arange(r) < n for r, n in zip(rows, counts, strict=True)]
        )
    else:
        given = (cylinder_instance, box_instance, capsule_instance)
        owner = [
            np.asarray(g if g is not None else np.zeros(n), np.int32)
            for g, n in zip(given, counts, strict=True)
        ]
        mask_instances = None
    n_inst = cap_given[3] if len(cap_given) == 4 else max(len(instances), 1)
    scene = _assemble(cyl, box, cap, owner, list(instances), Capacity(*rows, n_inst))
    if mask_instances is not None:
        scene = scene.replace(
            instance_mask=jnp.asarray(np.pad(mask_instances, (0, n_inst - len(mask_instances))))
        )
    return scene


def _assemble(
    cyl: np.ndarray,
    box: np.ndarray,
    cap: np.ndarray,
    owner: list[np.ndarray],
    instances: list[tuple[str, tuple[float, float, float]]],
    capacity: Capacity,
) -> Scene:
    """Pads validated rows into a :class:`Scene`."""
    names = ("cylinders", "boxes", "capsules", "instances")
    for name, got, room in zip(
        names, (len(cyl), len(box), len(cap), len(instances)), capacity, strict=True
    ):
        if got > room:
            raise ValueError(f"scene has {got} {name}, over the capacity of {room}")
    for name, idx, rows in zip(names[:3], owner, (cyl, box, cap), strict=True):
        if len(idx) != len(rows):
            raise ValueError(f"{name[:-1]}_instance needs one index per row ({len(rows)})")
        if len(idx) and (idx.min() < 0 or idx.max() >= len(instances)):
            raise ValueError(f"{name[:-1]}_instance index out of range 0..{len(instances) - 1}")
    classes = np.asarray([class_id(name) for name, _ in instances] or np.zeros(0), np.int32)
    colours = np.asarray([rgb for _, rgb in instances] or np.zeros((0, 3)), np.float32)

    def pad(arr: np.ndarray, rows: int, fill: float = 0.0) -> jax.Array:
        out = np.full((rows,) + arr.shape[1:], fill, arr.dtype)
        out[: len(arr)] = arr
        return jnp.asarray(out)

    return Scene(
        cylinders=pad(cyl, capacity.cylinders),
        cylinder_mask=jnp.arange(capacity.cylinders) < len(cyl),
        cylinder_instance=pad(owner[0], capacity.cylinders),
        boxes=pad(box, capacity.boxes),
        box_mask=jnp.arange(capacity.boxes) < len(box),
        box_instance=pad(owner[1], capacity.boxes),
        capsules=pad(cap, capacity.capsules),
        capsule_mask=jnp.arange(capacity.capsules) < len(cap),
        capsule_instance=pad(owner[2], capacity.capsules),
        instance_class=pad(classes, capacity.instances, class_id("obstacle")),
        instance_colour=pad(colours.reshape(-1, 3), capacity.instances),
        instance_mask=jnp.arange(capacity.instances) < len(instances),
    )


def instances_of(scene: Scene, name: str) -> jax.Array:
    """Mask of the instances of a class, (I,) bool (traceable: ``name`` is resolved eagerly)."""
    return scene.instance_mask & (scene.instance_class == class_id(name))


def _empty_rows(width: int) -> tuple[jax.Array, jax.Array]:
    return jnp.zeros((1, width), jnp.float32), jnp.zeros((1,), bool)


def primitives_scene(
    cylinders: jax.Array | None,
    cylinder_mask: jax.Array | None,
    boxes: jax.Array | None,
    box_mask: jax.Array | None,
    capsules: jax.Array | None = None,
    capsule_mask: jax.Array | None = None,
    *,
    cylinder_class: str = "obstacle",
    box_class: str = "obstacle",
    capsule_class: str = "obstacle",
    colour: tuple[float, float, float] = (0.55, 0.55, 0.55),
) -> Scene:
    """A scene in which every primitive is an instance of its own (traceable: jit and vmap).

    For generated obstacle fields (the forest): masked rows stay masked, each type has one class.
    A ``None`` type gets one masked row.
    """
    cyl, cyl_m = (
        (cylinders, cylinder_mask) if cylinders is not None else _empty_rows(CYLINDER_WIDTH)
    )
    box, box_m = (boxes, box_mask) if boxes is not None else _empty_rows(BOX_WIDTH)
    cap, cap_m = (capsules, capsule_mask) if capsules is not None else _empty_rows(CAPSULE_WIDTH)
    n_c, n_b, n_k = cyl.shape[0], box.shape[0], cap.shape[0]
    classes = jnp.concatenate(
        [
            jnp.full((n_c,), class_id(cylinder_class), jnp.int32),
            jnp.full((n_b,), class_id(box_class), jnp.int32),
            jnp.full((n_k,), class_id(capsule_class), jnp.int32),
        ]
    )
    return Scene(
        cylinders=jnp.asarray(cyl, jnp.float32),
        cylinder_mask=jnp.asarray(cyl_m, bool),
        cylinder_instance=jnp.arange(n_c, dtype=jnp.int32),
        boxes=jnp.asarray(box, jnp.float32),
        box_mask=jnp.asarray(box_m, bool),
        box_instance=jnp.arange(n_c, n_c + n_b, dtype=jnp.int32),
        capsules=jnp.asarray(cap, jnp.float32),
        capsule_mask=jnp.asarray(cap_m, bool),
        capsule_instance=jnp.arange(n_c + n_b, n_c + n_b + n_k, dtype=jnp.int32),
        instance_class=classes,
        instance_colour=jnp.broadcast_to(jnp.asarray(colour, jnp.float32), (n_c + n_b + n_k, 3)),
        instance_mask=jnp.concatenate(
            [jnp.asarray(cyl_m, bool), jnp.asarray(box_m, bool), jnp.asarray(cap_m, bool)]
        ),
    )


def class_mask(scene: Scene, instance: jax.Array, name: str) -> jax.Array:
    """Pixels of a rendered instance image that show class ``name`` (the oracle's segmentation)."""
    return (instance >= 0) & instances_of(scene, name)[jnp.maximum(instance, 0)]
