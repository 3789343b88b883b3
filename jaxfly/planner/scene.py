"""Scene primitives (vertical cylinders, yawed boxes/walls) as plain arrays.

A :class:`Scene` is a fixed-capacity set of primitives with validity masks, so scenes batch with
``jax.vmap`` and the simulator can reuse them. The module offers exact signed distances (the
independent reference for clearance), conservative voxel rasterisation (used by
:func:`jaxfly.planner.occupancy.grid_from_scene`), ray casting and synthetic depth images, and a
seeded random-forest generator.

Conventions: world ENU, z up; a cylinder is ``[x, y, radius, z_min, z_max]``; a box is
``[cx, cy, cz, hx, hy, hz, yaw]`` (centre, half extents in its own frame, yaw about z).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct
from jax import lax

_FAR = 1e6  # "no primitive" distance; finite so that min/max and gradients stay NaN-free


@struct.dataclass
class Scene:
    """Fixed-capacity primitive set.

    Attributes:
        cylinders: Vertical cylinders ``[x, y, radius, z_min, z_max]``, shape (C, 5).
        cylinder_mask: Which cylinder rows are real, shape (C,) bool.
        boxes: Boxes ``[cx, cy, cz, hx, hy, hz, yaw]``, shape (B, 7).
        box_mask: Which box rows are real, shape (B,) bool.
    """

    cylinders: jax.Array
    cylinder_mask: jax.Array
    boxes: jax.Array
    box_mask: jax.Array


def make_scene(
    cylinders: np.ndarray | list | None = None,
    boxes: np.ndarray | list | None = None,
    capacity: tuple[int, int] | None = None,
) -> Scene:
    """Builds a scene from lists of primitives, padded to ``capacity`` = (C, B) rows.

    Raises:
        ValueError: If a primitive row has the wrong length or there are more than ``capacity``.
    """
    cyl = _rows(cylinders, 5, "cylinders must be rows [x, y, r, z_min, z_max]")
    box = _rows(boxes, 7, "boxes must be rows [cx, cy, cz, hx, hy, hz, yaw]")
    c_cap, b_cap = capacity if capacity is not None else (max(len(cyl), 1), max(len(box), 1))
    if len(cyl) > c_cap or len(box) > b_cap:
        raise ValueError(
            f"scene has {len(cyl)} cylinders / {len(box)} boxes, capacity {c_cap}/{b_cap}"
        )
    cyl_pad = np.zeros((c_cap, 5), np.float32)
    box_pad = np.zeros((b_cap, 7), np.float32)
    cyl_pad[: len(cyl)], box_pad[: len(box)] = cyl, box
    return Scene(
        cylinders=jnp.asarray(cyl_pad),
        cylinder_mask=jnp.arange(c_cap) < len(cyl),
        boxes=jnp.asarray(box_pad),
        box_mask=jnp.arange(b_cap) < len(box),
    )


def _rows(rows: np.ndarray | list | None, width: int, message: str) -> np.ndarray:
    """Validates a list of primitive rows into a float32 (M, width) array."""
    arr = np.asarray(rows if rows is not None else np.zeros((0, width)), np.float32)
    if arr.size == 0:
        return np.zeros((0, width), np.float32)
    if arr.ndim == 1:
        arr = arr[None, :]
    if arr.ndim != 2 or arr.shape[1] != width:
        raise ValueError(f"{message}; got shape {arr.shape}")
    return arr


def _box_local(boxes: jax.Array, p: jax.Array) -> jax.Array:
    """Point p (3,) in each box's frame, shape (B, 3)."""
    c, s = jnp.cos(boxes[:, 6]), jnp.sin(boxes[:, 6])
    d = p[None, :] - boxes[:, :3]
    return jnp.stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1], d[:, 2]], axis=1)


def signed_distance(scene: Scene, p: jax.Array) -> jax.Array:
    """Exact signed distance from point p (3,) to the nearest primitive (negative inside)."""
    cyl = scene.cylinders
    radial = jnp.linalg.norm(p[None, :2] - cyl[:, :2], axis=1) - cyl[:, 2]
    vertical = jnp.maximum(cyl[:, 3] - p[2], p[2] - cyl[:, 4])
    outside = jnp.hypot(jnp.maximum(radial, 0.0), jnp.maximum(vertical, 0.0))
    d_cyl = outside + jnp.minimum(jnp.maximum(radial, vertical), 0.0)
    q = jnp.abs(_box_local(scene.boxes, p)) - scene.boxes[:, 3:6]
    d_box = jnp.linalg.norm(jnp.maximum(q, 0.0), axis=1) + jnp.minimum(jnp.max(q, axis=1), 0.0)
    d_cyl = jnp.where(scene.cylinder_mask, d_cyl, _FAR)
    d_box = jnp.where(scene.box_mask, d_box, _FAR)
    return jnp.minimum(jnp.min(d_cyl, initial=_FAR), jnp.min(d_box, initial=_FAR))


def distances(scene: Scene, points: jax.Array) -> jax.Array:
    """Signed distances of points (M, 3) -> (M,)."""
    return jax.vmap(lambda p: signed_distance(scene, p))(points)


def _footprints(scene: Scene, xs: jax.Array, ys: jax.Array, half: float) -> jax.Array:
    """Does each primitive's footprint touch each xy cell (centres xs, ys, half size)? (P, X, Y)."""
    cyl = scene.cylinders
    gx = jnp.maximum(jnp.abs(xs[None, :, None] - cyl[:, 0, None, None]) - half, 0.0)
    gy = jnp.maximum(jnp.abs(ys[None, None, :] - cyl[:, 1, None, None]) - half, 0.0)
    cyl_fp = gx * gx + gy * gy <= (cyl[:, 2] ** 2)[:, None, None]
    box = scene.boxes
    c, s = jnp.abs(jnp.cos(box[:, 6])), jnp.abs(jnp.sin(box[:, 6]))
    dx = xs[None, :, None] - box[:, 0, None, None]
    dy = ys[None, None, :] - box[:, 1, None, None]
    cos, sin = jnp.cos(box[:, 6])[:, None, None], jnp.sin(box[:, 6])[:, None, None]
    lx, ly = cos * dx + sin * dy, -sin * dx + cos * dy
    hx, hy = box[:, 3, None, None], box[:, 4, None, None]
    # Separating-axis test of the cell square against the yawed rectangle (exact in 2-D).
    cell_r = (half * (c + s))[:, None, None]
    on_box_axes = (jnp.abs(lx) <= hx + cell_r) & (jnp.abs(ly) <= hy + cell_r)
    ext_x = (box[:, 3] * c + box[:, 4] * s)[:, None, None]
    ext_y = (box[:, 3] * s + box[:, 4] * c)[:, None, None]
    on_world_axes = (jnp.abs(dx) <= ext_x + half) & (jnp.abs(dy) <= ext_y + half)
    box_fp = on_box_axes & on_world_axes
    cyl_fp = cyl_fp & scene.cylinder_mask[:, None, None]
    box_fp = box_fp & scene.box_mask[:, None, None]
    return jnp.concatenate([cyl_fp, box_fp], axis=0)


def rasterize(
    scene: Scene, origin: jax.Array, shape: tuple[int, int, int], resolution: float
) -> jax.Array:
    """Conservative voxelisation: a voxel is occupied iff its cube intersects a primitive.

    Conservative (rather than centre-inside) so that a point in a free voxel of the grid inflated by
    r voxels is at least ``r * resolution`` from every primitive (see docs/planner.md).

    Args:
        scene: The primitives.
        origin: World position of the min corner of voxel (0, 0, 0).
        shape: Grid shape (nx, ny, nz).
        resolution: Voxel edge [m].

    Returns:
        Bool occupancy, shape ``shape``.
    """
    nx, ny, nz = shape
    half = 0.5 * resolution
    dtype = scene.cylinders.dtype
    xs = origin[0] + (jnp.arange(nx, dtype=dtype) + 0.5) * resolution
    ys = origin[1] + (jnp.arange(ny, dtype=dtype) + 0.5) * resolution
    zs = origin[2] + (jnp.arange(nz, dtype=dtype) + 0.5) * resolution
    foot = _footprints(scene, xs, ys, half)
    z_lo = jnp.concatenate([scene.cylinders[:, 3], scene.boxes[:, 2] - scene.boxes[:, 5]])
    z_hi = jnp.concatenate([scene.cylinders[:, 4], scene.boxes[:, 2] + scene.boxes[:, 5]])
    zmask = (zs[None, :] + half >= z_lo[:, None]) & (zs[None, :] - half <= z_hi[:, None])
    # any_p foot[p, x, y] & zmask[p, z] as one small matmul (P is tens, the grid is 1e5-1e6).
    hits = jnp.einsum(
        "pxy,pz->xyz",
        foot.astype(jnp.float32),
        zmask.astype(jnp.float32),
        precision=lax.Precision.HIGHEST,
    )
    return hits > 0.5


def raycast(scene: Scene, origin: jax.Array, direction: jax.Array) -> jax.Array:
    """Smallest ray parameter ``t > 0`` with ``origin + t * direction`` on a primitive (or inf).

    ``direction`` need not be unit length; t is in units of it.
    """
    inf = jnp.inf
    cyl = scene.cylinders
    o, d = origin, direction
    # Side wall: |o_xy + t d_xy - c|^2 = r^2.
    oc = o[None, :2] - cyl[:, :2]
    a = jnp.dot(d[:2], d[:2])
    b = 2.0 * oc @ d[:2]
    c = jnp.sum(oc * oc, axis=1) - cyl[:, 2] ** 2
    disc = b * b - 4.0 * a * c
    sq = jnp.sqrt(jnp.maximum(disc, 0.0))
    a_safe = jnp.where(a > 1e-12, a, 1.0)
    t_side = []
    for sign in (-1.0, 1.0):
        t = (-b + sign * sq) / (2.0 * a_safe)
        z = o[2] + t * d[2]
        ok = (disc >= 0.0) & (a > 1e-12) & (t > 1e-6) & (z >= cyl[:, 3]) & (z <= cyl[:, 4])
        t_side.append(jnp.where(ok, t, inf))
    t_caps = []
    dz_safe = jnp.where(jnp.abs(d[2]) > 1e-12, d[2], 1.0)
    for col in (3, 4):
        t = (cyl[:, col] - o[2]) / dz_safe
        xy = o[None, :2] + t[:, None] * d[None, :2]
        inside = jnp.sum((xy - cyl[:, :2]) ** 2, axis=1) <= cyl[:, 2] ** 2
        ok = (jnp.abs(d[2]) > 1e-12) & (t > 1e-6) & inside
        t_caps.append(jnp.where(ok, t, inf))
    t_cyl = jnp.minimum(jnp.minimum(*t_side), jnp.minimum(*t_caps))
    t_cyl = jnp.where(scene.cylinder_mask, t_cyl, inf)
    # Boxes: slab test in each box frame.
    box = scene.boxes
    lo = _box_local(box, o)
    cs, sn = jnp.cos(box[:, 6]), jnp.sin(box[:, 6])
    ld = jnp.stack(
        [cs * d[0] + sn * d[1], -sn * d[0] + cs * d[1], jnp.broadcast_to(d[2], cs.shape)], 1
    )
    ld_safe = jnp.where(jnp.abs(ld) > 1e-12, ld, 1e-12)
    t1 = (-box[:, 3:6] - lo) / ld_safe
    t2 = (box[:, 3:6] - lo) / ld_safe
    t_near = jnp.max(jnp.minimum(t1, t2), axis=1)
    t_far = jnp.min(jnp.maximum(t1, t2), axis=1)
    t_box = jnp.where(t_near > 1e-6, t_near, t_far)
    ok = (t_far >= jnp.maximum(t_near, 0.0)) & (t_box > 1e-6) & scene.box_mask
    t_box = jnp.where(ok, t_box, inf)
    return jnp.minimum(jnp.min(t_cyl, initial=inf), jnp.min(t_box, initial=inf))


@dataclasses.dataclass(frozen=True)
class Intrinsics:
    """Pinhole intrinsics of a depth camera (defaults: the RealSense D435 of EGO's simulator)."""

    width: int = 640
    height: int = 480
    fx: float = 387.229248046875
    fy: float = 387.229248046875
    cx: float = 321.04638671875
    cy: float = 243.44969177246094

    def scaled(self, factor: float) -> Intrinsics:
        """The same camera at ``factor`` times the resolution (for small test images)."""
        return Intrinsics(
            width=int(round(self.width * factor)),
            height=int(round(self.height * factor)),
            fx=self.fx * factor,
            fy=self.fy * factor,
            cx=self.cx * factor,
            cy=self.cy * factor,
        )


def render_depth(
    scene: Scene, cam_pos: jax.Array, cam_rot: jax.Array, intrinsics: Intrinsics
) -> jax.Array:
    """Synthetic z-depth image [m] (0 where nothing is hit), camera optical frame.

    Args:
        scene: Primitives.
        cam_pos: Camera position in the world.
        cam_rot: Rotation camera-optical (x right, y down, z forward) -> world, (3, 3).
        intrinsics: Pinhole model.

    Returns:
        Depth, shape (height, width).
    """
    v, u = jnp.meshgrid(
        jnp.arange(intrinsics.height, dtype=cam_pos.dtype),
        jnp.arange(intrinsics.width, dtype=cam_pos.dtype),
        indexing="ij",
    )
    rays = jnp.stack(
        [
            (u - intrinsics.cx) / intrinsics.fx,
            (v - intrinsics.cy) / intrinsics.fy,
            jnp.ones_like(u),
        ],
        axis=-1,
    )
    dirs = rays.reshape(-1, 3) @ cam_rot.T  # unit optical z, so t is the z-depth
    t = jax.vmap(lambda d: raycast(scene, cam_pos, d))(dirs)
    return jnp.where(jnp.isfinite(t), t, 0.0).reshape(intrinsics.height, intrinsics.width)


def optical_from_body() -> np.ndarray:
    """Rotation optical (x right, y down, z forward) -> body FLU for a forward-looking camera."""
    return np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]], np.float32)
