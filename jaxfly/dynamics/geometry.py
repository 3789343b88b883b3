"""Obstacle layouts for the MJX backend: fixed slots of static types, plain arrays per world.

A :class:`Geometry` holds rows in the formats of :mod:`jaxfly.world`'s scenes (world ENU, z up,
metres, radians), each row with a bool mask:

* vertical cylinder ``[x, y, radius, z_min, z_max]``;
* yawed box ``[cx, cy, cz, hx, hy, hz, yaw]`` (centre, half extents in its own frame);
* capsule ``[x0, y0, z0, x1, y1, z1, radius]`` (a segment swept by a sphere);

plus an optional floor plane at ``floor_z``. The number of slots of each type and whether there
is a floor are static: they shape the compiled MuJoCo model. The rows are data: with a leading
world axis, every world of a batch has its own layout (``mjx_backend.make_params`` writes them
into the batched ``geom_pos``, ``geom_quat``, ``geom_size`` and ``geom_rbound``).

MuJoCo collides a vertical cylinder as the capsule that contains it (same axis and radius, its
caps beyond the cylinder's ends): MJX has no box-cylinder collision and ``mjx.ray`` skips
cylinder geoms. A masked slot, and the floor of a world whose
``floor_z`` is NaN, is parked :data:`PARK_DEPTH` below the origin at a millimetre's size, out of
reach of any vehicle, so it never touches one. This module imports nothing above dynamics.
"""

from __future__ import annotations

import numpy as np
from flax import struct

CYLINDER_WIDTH, BOX_WIDTH, CAPSULE_WIDTH = 5, 7, 7
PARK_DEPTH = 1.0e4  # m below the origin: where masked slots wait
_PARKED_SIZE = 1.0e-3  # m


@struct.dataclass
class Geometry:
    """An obstacle layout (see the module docstring); a leading axis batches it over worlds.

    Attributes:
        cylinders: ``[x, y, radius, z_min, z_max]`` rows, shape (..., C, 5).
        cylinder_mask: Which cylinder rows are real, (..., C) bool.
        boxes: ``[cx, cy, cz, hx, hy, hz, yaw]`` rows, (..., B, 7).
        box_mask: (..., B) bool.
        capsules: ``[x0, y0, z0, x1, y1, z1, radius]`` rows, (..., K, 7).
        capsule_mask: (..., K) bool.
        floor_z: Floor height per world [m], shape (...); NaN: this world has no floor.
        has_floor: Whether the model has a floor slot at all (static).
    """

    cylinders: np.ndarray
    cylinder_mask: np.ndarray
    boxes: np.ndarray
    box_mask: np.ndarray
    capsules: np.ndarray
    capsule_mask: np.ndarray
    floor_z: np.ndarray
    has_floor: bool = struct.field(pytree_node=False, default=False)

    @property
    def counts(self) -> tuple[int, int, int]:
        """Slots per type: (cylinders, boxes, capsules)."""
        return self.cylinder_mask.shape[-1], self.box_mask.shape[-1], self.capsule_mask.shape[-1]

    @property
    def batch_shape(self) -> tuple[int, ...]:
        """Leading (world) axes; ``()`` for one layout shared by every world."""
        return tuple(self.cylinder_mask.shape[:-1])

    @property
    def has_geometry(self) -> bool:
        """Whether anything can be collided with (then MJX contacts are enabled)."""
        return self.has_floor or sum(self.counts) > 0


def _rows(name: str, rows: object, width: int) -> np.ndarray:
    array = np.asarray(rows, np.float32)
    if array.size == 0 and array.ndim < 2:
        array = np.zeros((0, width), np.float32)
    if array.ndim < 2 or array.shape[-1] != width:
        raise ValueError(f"{name} must have shape (..., n, {width}), got {array.shape}")
    return array


def _mask(name: str, mask: object | None, rows: np.ndarray) -> np.ndarray:
    if mask is None:
        return np.ones(rows.shape[:-1], bool)
    mask = np.asarray(mask, bool)
    if mask.shape != rows.shape[:-1]:
        raise ValueError(
            f"{name} must have shape {rows.shape[:-1]} (one per row), got {mask.shape}"
        )
    return mask


def layout_from_rows(
    cylinders: object = (),
    cylinder_mask: object | None = None,
    boxes: object = (),
    box_mask: object | None = None,
    capsules: object = (),
    capsule_mask: object | None = None,
    floor_z: object | None = None,
) -> Geometry:
    """A :class:`Geometry` from plain rows (NumPy or JAX arrays, or nested sequences).

    Args:
        cylinders: ``[x, y, radius, z_min, z_max]`` rows, (..., C, 5); ``()`` for none.
        cylinder_mask: Real rows, (..., C) (None: all).
        boxes: ``[cx, cy, cz, hx, hy, hz, yaw]`` rows, (..., B, 7).
        box_mask: (..., B) (None: all).
        capsules: ``[x0, y0, z0, x1, y1, z1, radius]`` rows, (..., K, 7).
        capsule_mask: (..., K) (None: all).
        floor_z: Floor height, a scalar or one per world (NaN: no floor there); None: no floor.

    Returns:
        The layout; leading axes (the same for every array) batch it over worlds.

    Raises:
        ValueError: For a row of the wrong width, a mask of the wrong shape, different world
            axes, or a real row with a non-positive radius, height, half extent or NaN.
    """
    cyl = _rows("cylinders", cylinders, CYLINDER_WIDTH)
    box = _rows("boxes", boxes, BOX_WIDTH)
    cap = _rows("capsules", capsules, CAPSULE_WIDTH)
    masks = (
        _mask("cylinder_mask", cylinder_mask, cyl),
        _mask("box_mask", box_mask, box),
        _mask("capsule_mask", capsule_mask, cap),
    )
    # Types without rows take the batch shape of the others.
    shapes = {m.shape[:-1] for m in masks if m.shape[-1] > 0}
    if floor_z is not None and np.ndim(floor_z) > 0:
        shapes.add(np.shape(floor_z))
    if len(shapes) > 1:
        raise ValueError(f"every array must have the same world axes, got {sorted(shapes)}")
    batch = shapes.pop() if shapes else ()

    def fit(rows: np.ndarray, mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        if rows.shape[-2] == 0:
            return np.zeros((*batch, 0, rows.shape[-1]), np.float32), np.zeros((*batch, 0), bool)
        return rows, mask

    (cyl, m_cyl), (box, m_box), (cap, m_cap) = (
        fit(r, m) for r, m in zip((cyl, box, cap), masks, strict=True)
    )
    cyl_extent = np.stack([cyl[..., 2], cyl[..., 4] - cyl[..., 3]], -1)
    checks = (
        ("cylinder radius and height", cyl, m_cyl, cyl_extent),
        ("box half extents", box, m_box, box[..., 3:6]),
        ("capsule radius", cap, m_cap, cap[..., 6:7]),
    )
    for what, rows, mask, positive in checks:
        real_rows, real_positive = rows[mask], positive[mask]
        if not np.all(np.isfinite(real_rows)) or not np.all(real_positive > 0):
            raise ValueError(f"every real row needs finite values and a {what} > 0")
    if floor_z is None:
        floor = np.full(batch, np.nan, np.float32)
    else:
        floor = np.broadcast_to(np.asarray(floor_z, np.float32), batch).copy()
    return Geometry(cyl, m_cyl, box, m_box, cap, m_cap, floor, has_floor=floor_z is not None)


EMPTY = layout_from_rows()


def _segment_quaternion(direction: np.ndarray) -> np.ndarray:
    """Unit quaternions (w, x, y, z) turning +z onto each unit ``direction``, (..., 4)."""
    ax, ay, az = direction[..., 0], direction[..., 1], direction[..., 2]
    q = np.stack([1.0 + az, -ay, ax, np.zeros_like(az)], axis=-1)
    flipped = az < -1.0 + 1e-6  # pointing down: half a turn about x
    q = np.where(flipped[..., None], np.array([0.0, 1.0, 0.0, 0.0]), q)
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


def _park(mask: np.ndarray, pos: np.ndarray, quat: np.ndarray, size: np.ndarray) -> tuple:
    parked = ~mask[..., None]
    pos = np.where(parked, np.array([0.0, 0.0, -PARK_DEPTH]), pos)
    quat = np.where(parked, np.array([1.0, 0.0, 0.0, 0.0]), quat)
    size = np.where(parked, _PARKED_SIZE, size)
    return pos, quat, size


def mujoco_geoms(layout: Geometry) -> dict[str, np.ndarray]:
    """MuJoCo geom values of every slot (masked ones parked), in :func:`slot_names`'s order.

    Returns:
        ``pos`` (..., S, 3), ``quat`` (..., S, 4), ``size`` (..., S, 3), ``rbound`` (..., S) and
        ``aabb`` (..., S, 6): the floor first (if any), then cylinders, boxes and capsules.
    """
    cyl, box, cap = layout.cylinders, layout.boxes, layout.capsules

    def ones(rows: np.ndarray) -> np.ndarray:
        return np.broadcast_to(np.array([1.0, 0.0, 0.0, 0.0]), (*rows.shape[:-1], 4))

    half = 0.5 * (cyl[..., 4] - cyl[..., 3])
    cyl_pos = np.stack([cyl[..., 0], cyl[..., 1], cyl[..., 3] + half], -1)
    cyl_size = np.stack([cyl[..., 2], half, np.zeros_like(half)], -1)
    yaw = 0.5 * box[..., 6]
    box_quat = np.stack([np.cos(yaw), 0 * yaw, 0 * yaw, np.sin(yaw)], -1)
    p0, p1 = cap[..., 0:3], cap[..., 3:6]
    length = np.linalg.norm(p1 - p0, axis=-1)
    axis = np.where(
        length[..., None] > 1e-9, (p1 - p0) / np.maximum(length, 1e-9)[..., None], [0.0, 0.0, 1.0]
    )
    cap_size = np.stack([cap[..., 6], np.maximum(0.5 * length, 1e-6), 0 * length], -1)
    parts = [
        _park(layout.cylinder_mask, cyl_pos, ones(cyl), cyl_size),
        _park(layout.box_mask, box[..., 0:3], box_quat, box[..., 3:6]),
        _park(layout.capsule_mask, 0.5 * (p0 + p1), _segment_quaternion(axis), cap_size),
    ]
    if layout.has_floor:
        z = layout.floor_z[..., None]
        zero = np.zeros_like(z)
        floor_pos = np.stack([zero, zero, np.where(np.isnan(z), -PARK_DEPTH, z)], -1)
        plane = np.broadcast_to(np.array([0.0, 0.0, 0.05]), floor_pos.shape)
        parts.insert(0, (floor_pos, ones(floor_pos), plane))
    pos, quat, size = (
        np.concatenate(p, axis=-2).astype(np.float32) for p in zip(*parts, strict=True)
    )
    is_box = np.array([kind == "box" for _, kind in slot_names(layout)], bool)
    rbound = np.where(
        is_box,
        np.linalg.norm(size, axis=-1),
        size[..., 0] + size[..., 1],
    )
    # Local bounding boxes (centre, half sizes) as MuJoCo's geom_aabb.
    half_box = np.where(
        is_box[:, None],
        size,
        np.stack([size[..., 0], size[..., 0], size[..., 0] + size[..., 1]], -1),
    )
    aabb = np.concatenate([np.zeros_like(half_box), half_box], axis=-1)
    if layout.has_floor:
        rbound[..., 0] = 0.0  # MuJoCo's convention for planes (never pruned by distance)
        aabb[..., 0, 3:] = [1e10, 1e10, 0.0]
    return {
        "pos": pos,
        "quat": quat,
        "size": size,
        "rbound": rbound.astype(np.float32),
        "aabb": aabb.astype(np.float32),
    }


def slot_names(layout: Geometry) -> list[tuple[str, str]]:
    """``(geom name, MuJoCo type)`` of every slot, in :func:`mujoco_geoms`'s order."""
    n_cyl, n_box, n_cap = layout.counts
    names = [("floor", "plane")] if layout.has_floor else []
    names += [(f"cylinder{i}", "capsule") for i in range(n_cyl)]
    names += [(f"box{i}", "box") for i in range(n_box)]
    names += [(f"capsule{i}", "capsule") for i in range(n_cap)]
    return names
