"""The local voxel map: log-odds fusion of depth images, inflation, and occupancy look-ups.

Two pytrees: :class:`LogOddsMap` (the probabilistic map, updated from depth images and the camera
pose by ray casting, as EGO-Planner's ``GridMap::projectDepthImage`` + ``raycastProcess``) and
:class:`OccupancyGrid` (the inflated boolean grid the planner reads, with EGO's conventions:
anything outside the map, below the virtual ground or above the virtual ceiling is occupied).
Both are fixed-shape arrays around a world-aligned origin; everything is jit-able and written for
one map.
"""

from __future__ import annotations

import dataclasses
import functools
import math

import jax
import jax.numpy as jnp
from flax import struct
from jax import lax
from jax.custom_batching import custom_vmap

from jaxfly.world.camera import Intrinsics
from jaxfly.world.geometry import rasterize
from jaxfly.world.scene import Scene

_SCATTER_STEPS = 2  # scan steps of the fusion's miss scatter (>= 2: a loop of one is inlined)
_INT32_LIMIT = 2**31 - 1


@dataclasses.dataclass(frozen=True)
class MapConfig:
    """Map geometry and the EGO-Planner fusion constants (``grid_map.cpp`` defaults).

    Attributes:
        resolution: Voxel edge [m].
        shape: Voxels (nx, ny, nz); the default is EGO's local update range +-5.5 x 5.5 x 4.5 m.
        inflation: Obstacle inflation radius [m]; the grid dilates by ceil(inflation / res) voxels
            (a cube, as EGO does).
        ground_height: Virtual ground: points below are occupied.
        ceiling_height: Virtual ceiling: points at or above are occupied.
        hit: Log-odds added when a voxel had at least as many hits as misses in a frame
            (logit 0.65).
        miss: Log-odds added otherwise (logit 0.35).
        clamp_min: Lower clamp (logit 0.12).
        clamp_max: Upper clamp (logit 0.90).
        occupied: Occupied above this log-odds (logit 0.80).
        min_depth: Depth readings below this are dropped [m].
        max_depth: Readings above this (or 0) become free-space rays [m].
        max_ray_length: Rays are truncated here; a truncated endpoint counts as a miss [m].
        pixel_skip: Use every n-th pixel in u and v.
        image_margin: Pixels skipped at the image border.
        ray_step: Sampling step along a ray as a fraction of the resolution.
    """

    resolution: float = 0.1
    shape: tuple[int, int, int] = (110, 110, 90)
    inflation: float = 0.099
    ground_height: float = -0.01
    ceiling_height: float = 2.5
    hit: float = 0.619
    miss: float = -0.619
    clamp_min: float = -1.99
    clamp_max: float = 2.20
    occupied: float = 1.386
    min_depth: float = 0.2
    max_depth: float = 5.0
    max_ray_length: float = 4.5
    pixel_skip: int = 2
    image_margin: int = 1
    ray_step: float = 0.5

    @property
    def inflation_voxels(self) -> int:
        """Inflation in whole voxels (EGO: ceil(inflation / resolution))."""
        return int(math.ceil(self.inflation / self.resolution - 1e-9))

    @property
    def unknown(self) -> float:
        """Log-odds of a never-observed voxel (EGO: clamp_min - 0.01)."""
        return self.clamp_min - 0.01


@struct.dataclass
class LogOddsMap:
    """Probabilistic local map.

    Attributes:
        log_odds: Per-voxel log-odds, shape ``MapConfig.shape``.
        origin: World position of the min corner of voxel (0, 0, 0), shape (3,).
    """

    log_odds: jax.Array
    origin: jax.Array


@struct.dataclass
class OccupancyGrid:
    """Inflated occupancy, as the planner reads it.

    Attributes:
        occupied: Inflated occupancy, bool, shape (nx, ny, nz); or a stack of maps (P, nx, ny,
            nz) that many problems share, this one being map ``layer``.
        origin: World position of the min corner of voxel (0, 0, 0), shape (3,).
        ground: Virtual ground height [m] (scalar array).
        ceiling: Virtual ceiling height [m] (scalar array).
        resolution: Voxel edge [m] (static).
        layer: Which map of a stacked ``occupied`` this is (int32 scalar); None for one map.
            A batch of lanes then reads one shared stack instead of each carrying its own copy
            (:mod:`jaxfly.planner.batch`).
    """

    occupied: jax.Array
    origin: jax.Array
    ground: jax.Array
    ceiling: jax.Array
    resolution: float = struct.field(pytree_node=False, default=0.1)
    layer: jax.Array | None = None

    @property
    def shape(self) -> tuple[int, int, int]:
        """Grid shape (nx, ny, nz)."""
        return tuple(self.occupied.shape[-3:])


def snapped_origin(cfg: MapConfig, center: jax.Array) -> jax.Array:
    """Origin of a map centred on ``center``, snapped to the world voxel lattice."""
    half = jnp.asarray(cfg.shape, center.dtype) * cfg.resolution / 2.0
    return jnp.round((center - half) / cfg.resolution) * cfg.resolution


def empty_map(cfg: MapConfig, center: jax.Array) -> LogOddsMap:
    """A map of unknown voxels centred on ``center``."""
    center = jnp.asarray(center, jnp.result_type(float))
    return LogOddsMap(
        log_odds=jnp.full(cfg.shape, cfg.unknown, center.dtype), origin=snapped_origin(cfg, center)
    )


def recenter(cfg: MapConfig, m: LogOddsMap, center: jax.Array) -> LogOddsMap:
    """Moves the window to ``center`` by whole voxels; voxels entering the window are unknown."""
    new_origin = snapped_origin(cfg, jnp.asarray(center, m.origin.dtype))
    shift = jnp.round((new_origin - m.origin) / cfg.resolution).astype(jnp.int32)
    grid = m.log_odds
    for axis in range(3):
        size = cfg.shape[axis]
        src = jnp.arange(size) + shift[axis]
        inside = (src >= 0) & (src < size)
        grid = jnp.take(grid, jnp.clip(src, 0, size - 1), axis=axis)
        mask_shape = [1, 1, 1]
        mask_shape[axis] = size
        grid = jnp.where(inside.reshape(mask_shape), grid, cfg.unknown)
    return LogOddsMap(log_odds=grid, origin=new_origin)


def voxel_index(origin: jax.Array, resolution: float, points: jax.Array) -> jax.Array:
    """Integer voxel indices of points (..., 3) (or of one coordinate, given that axis's origin)."""
    return jnp.floor((points - origin) / resolution).astype(jnp.int32)


def _flat_index(shape: tuple[int, int, int], idx: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Flattened index and in-bounds flag of integer voxel indices (..., 3)."""
    dims = jnp.asarray(shape, jnp.int32)
    inside = jnp.all((idx >= 0) & (idx < dims), axis=-1)
    safe = jnp.clip(idx, 0, dims - 1)
    # A sum over the axis (exact in int32) rather than elementwise: XLA keeps a reduction's
    # result instead of recomputing it inside each consumer (the ray samples read their ray's
    # end voxel once per sample).
    strides = jnp.asarray([shape[1] * shape[2], shape[2], 1], jnp.int32)
    return jnp.sum(safe * strides, axis=-1), inside


def is_occupied(grid: OccupancyGrid, points: jax.Array) -> jax.Array:
    """Inflated occupancy of points (..., 3); outside the map, the ground or the ceiling counts."""
    return _occupied(grid, tuple(points[..., k] for k in range(3)))


def is_occupied_axis_major(grid: OccupancyGrid, points: jax.Array) -> jax.Array:
    """:func:`is_occupied` of points given axis-major, (3, ...): x, y and z as rows.

    The same lookups for the planner's axis-major control points: read as rows of three, each
    coordinate is a strided load, which XLA:CPU does not vectorise.
    """
    return _occupied(grid, (points[0], points[1], points[2]))


def _occupied(grid: OccupancyGrid, coords: tuple[jax.Array, jax.Array, jax.Array]) -> jax.Array:
    """:func:`is_occupied` from the three coordinate arrays (any equal shape)."""
    res, shape = grid.resolution, grid.shape
    idx = [voxel_index(grid.origin[k], res, c) for k, c in enumerate(coords)]
    inside = functools.reduce(
        jnp.logical_and, [(i >= 0) & (i < dim) for i, dim in zip(idx, shape, strict=True)]
    )
    # Indexed per axis, not by a flat index: XLA turns a gather from the flattened grid back
    # into per-axis indices with integer divisions.
    safe = tuple(jnp.clip(i, 0, dim - 1) for i, dim in zip(idx, shape, strict=True))
    if grid.layer is None:
        occ = grid.occupied[safe]
    else:
        if grid.occupied.ndim != 4:
            raise ValueError(
                "a grid with a layer reads a stack of maps: occupied must be (P, nx, ny, nz),"
                f" got shape {grid.occupied.shape}"
            )
        occ = grid.occupied[(grid.layer, *safe)]
    z = coords[2]
    return occ | ~inside | (z < grid.ground) | (z >= grid.ceiling)


def dilate(occupied: jax.Array, radius: int) -> jax.Array:
    """Cube dilation by ``radius`` voxels (EGO's inflation), separable along the three axes.

    Each axis is an OR of ``2 * radius + 1`` shifted slices of the zero-padded grid: one
    elementwise fusion, about twice as fast on XLA:CPU as ``lax.reduce_window`` (0.5 vs 1.0 ms a
    80 x 70 x 30 grid at radius 2, vmapped over 16 grids; 2-core CPU, 2026-12-24).
    """
    if radius <= 0:
        return occupied
    out = occupied
    for axis in range(3):
        size = out.shape[axis]
        pad = [(0, 0)] * 3
        pad[axis] = (radius, radius)
        padded = jnp.pad(out, pad)
        out = functools.reduce(
            jnp.logical_or,
            [lax.slice_in_dim(padded, d, d + size, axis=axis) for d in range(2 * radius + 1)],
        )
    return out


def inflate(cfg: MapConfig, m: LogOddsMap) -> OccupancyGrid:
    """Thresholds the log-odds and inflates: the planner's view of a fused map."""
    occupied = dilate(m.log_odds > cfg.occupied, cfg.inflation_voxels)
    return _grid(cfg, occupied, m.origin)


def _grid(cfg: MapConfig, occupied: jax.Array, origin: jax.Array) -> OccupancyGrid:
    dtype = origin.dtype
    return OccupancyGrid(
        occupied=occupied,
        origin=origin,
        ground=jnp.asarray(cfg.ground_height, dtype),
        ceiling=jnp.asarray(cfg.ceiling_height, dtype),
        resolution=cfg.resolution,
    )


def grid_from_scene(cfg: MapConfig, scene: Scene, origin: jax.Array) -> OccupancyGrid:
    """The inflated grid of a scene of primitives (the map "built from primitives")."""
    origin = jnp.asarray(origin, jnp.result_type(float))
    occupied = rasterize(scene, origin, cfg.shape, cfg.resolution)
    return _grid(cfg, dilate(occupied, cfg.inflation_voxels), origin)


def _pixel_rays(
    cfg: MapConfig, intr: Intrinsics, depth: jax.Array
) -> tuple[jax.Array, jax.Array, jax.Array]:
    """Camera-frame ray vectors (unit z), depths and validity for the used pixels."""
    vs = jnp.arange(cfg.image_margin, intr.height - cfg.image_margin, cfg.pixel_skip)
    us = jnp.arange(cfg.image_margin, intr.width - cfg.image_margin, cfg.pixel_skip)
    v, u = jnp.meshgrid(vs, us, indexing="ij")
    d = depth[v, u].reshape(-1)
    dtype = depth.dtype
    rays = jnp.stack(
        [
            (u.reshape(-1).astype(dtype) - intr.cx) / intr.fx,
            (v.reshape(-1).astype(dtype) - intr.cy) / intr.fy,
            jnp.ones(d.shape, dtype),
        ],
        axis=-1,
    )
    # EGO: 0 or beyond max_depth becomes a free-space ray just longer than max_ray_length.
    far = (d == 0.0) | (d > cfg.max_depth)
    d = jnp.where(far, cfg.max_ray_length + 0.1, d)
    valid = jnp.isfinite(d) & (d >= cfg.min_depth)
    return rays, jnp.where(valid, d, cfg.min_depth), valid


def fuse_depth(
    cfg: MapConfig,
    m: LogOddsMap,
    depth: jax.Array,
    cam_pos: jax.Array,
    cam_rot: jax.Array,
    intrinsics: Intrinsics,
) -> LogOddsMap:
    """One frame of EGO's depth fusion: project, ray-cast, count, update the log-odds.

    Each used pixel gives a point; an endpoint within ``max_ray_length`` of the camera is a hit,
    a longer ray is cut there and its end is a miss. Every voxel a ray crosses between the camera
    and its endpoint counts one miss for that ray (rays are sampled every
    ``ray_step * resolution``; consecutive samples in the same voxel count once). A voxel touched
    this frame gets ``+hit`` if its hits are at least its misses, else ``+miss`` (an unknown
    voxel starts from ``clamp_min``), then the value is clamped.

    Args:
        cfg: Map configuration.
        m: The map (already centred where wanted; see :func:`recenter`).
        depth: z-depth image [m], shape (height, width).
        cam_pos: Camera position, world.
        cam_rot: Rotation camera-optical (x right, y down, z forward) -> world.
        intrinsics: Pinhole model of ``depth``.

    Returns:
        The updated map.
    """
    rays, d, valid = _pixel_rays(cfg, intrinsics, depth)
    vec = (rays * d[:, None]) @ cam_rot.T  # camera -> endpoint, world frame
    length = jnp.linalg.norm(vec, axis=-1)
    is_hit = valid & (length <= cfg.max_ray_length)
    reach = jnp.minimum(length, cfg.max_ray_length)
    unit = vec / jnp.maximum(length, 1e-9)[:, None]
    end = cam_pos + unit * reach[:, None]
    n_vox = math.prod(cfg.shape)
    end_flat, end_in = _flat_index(cfg.shape, voxel_index(m.origin, cfg.resolution, end))
    hit_ok = is_hit & end_in
    hits = _voxel_counts(n_vox, jnp.where(hit_ok, end_flat, n_vox))
    misses = _count_misses(cfg, m.origin, cam_pos, unit, reach, valid, is_hit, end_flat)
    touched = (hits + misses) > 0
    delta = jnp.where(hits >= misses, cfg.hit, cfg.miss)
    old = m.log_odds.reshape(-1)
    base = jnp.maximum(old, cfg.clamp_min)  # unknown voxels start from clamp_min
    new = jnp.clip(base + delta, cfg.clamp_min, cfg.clamp_max)
    log_odds = jnp.where(touched, new, old).reshape(cfg.shape)
    return LogOddsMap(log_odds=log_odds, origin=m.origin)


def _count_misses(
    cfg: MapConfig,
    origin: jax.Array,
    cam_pos: jax.Array,
    unit: jax.Array,
    reach: jax.Array,
    valid: jax.Array,
    is_hit: jax.Array,
    end_flat: jax.Array,
) -> jax.Array:
    """Per-voxel count of rays crossing it (one per ray).

    The samples' voxel indices are computed for all rays at once (one vectorised kernel) and
    scattered in ``_SCATTER_STEPS`` steps of a ``lax.scan``. The loop is there to keep the two
    apart: without it XLA:CPU fuses the index arithmetic into the scatter, where it runs on a
    flattened index, element by element, about three times slower than index + scatter.
    """
    n_vox = math.prod(cfg.shape)
    step = cfg.ray_step * cfg.resolution
    n_steps = int(math.ceil((cfg.max_ray_length + cfg.resolution) / step))
    s = (jnp.arange(n_steps, dtype=unit.dtype) + 0.5) * step
    targets = _miss_targets(cfg, origin, cam_pos, s, unit, reach, valid, is_hit, end_flat)
    n_rays = unit.shape[0]
    rows = -(-n_rays // _SCATTER_STEPS)
    pad = rows * _SCATTER_STEPS - n_rays
    targets = jnp.pad(targets, ((0, pad), (0, 0)), constant_values=n_vox)  # n_vox: no voxel
    targets = targets.reshape(_SCATTER_STEPS, rows, n_steps)

    def add(misses: jax.Array, part: jax.Array) -> tuple[jax.Array, None]:
        return misses + _voxel_counts(n_vox, part), None

    misses, _ = lax.scan(add, jnp.zeros(n_vox, jnp.int32), targets)
    return misses


def _miss_targets(
    cfg: MapConfig,
    origin: jax.Array,
    cam_pos: jax.Array,
    s: jax.Array,
    unit: jax.Array,
    reach: jax.Array,
    valid: jax.Array,
    is_hit: jax.Array,
    end_flat: jax.Array,
) -> jax.Array:
    """Flat voxel index of every miss sample of rays (R,), as (R, S); ``prod(shape)`` where none.

    Samples ``s`` (S,) along each ray, laid out (R, S); a sample counts if its voxel is inside the
    map, differs from the previous sample's, lies before the ray's end and is not a hit ray's end
    voxel. The coordinates are computed axis by axis: a trailing axis of 3 defeats XLA:CPU's
    vectorisation. The arithmetic is :func:`voxel_index` of ``cam_pos + unit * s``.
    """
    idx, inside = [], True
    for k in range(3):
        i = voxel_index(origin[k], cfg.resolution, cam_pos[k] + unit[:, k, None] * s)
        inside = inside & (i >= 0) & (i < cfg.shape[k])
        idx.append(jnp.clip(i, 0, cfg.shape[k] - 1))
    flat = (idx[0] * cfg.shape[1] + idx[1]) * cfg.shape[2] + idx[2]
    # The previous sample's (clipped) voxel; -1 before the first sample, which always counts.
    prev = jnp.pad(flat[:, :-1], ((0, 0), (1, 0)), constant_values=-1)
    not_end_voxel = ~(is_hit[:, None] & (flat == end_flat[:, None]))
    counted = valid[:, None] & inside & (flat != prev) & (s < reach[:, None]) & not_end_voxel
    return jnp.where(counted, flat, math.prod(cfg.shape))


def _voxel_counts(n: int, targets: jax.Array) -> jax.Array:
    """How often each index in [0, n) occurs in ``targets``, int32 (n,); other values drop out.

    A scatter-add of ones. Under ``jax.vmap`` the lanes' scatters become one scatter into the
    flat (lanes * n) index space instead of vmap's batched scatter, whose two-component index
    costs XLA:CPU about twice as much per update (measured on 16 lanes of 430k updates each).
    """

    @custom_vmap
    def count(t: jax.Array) -> jax.Array:
        # Index n collects what drops out; promised in bounds, so XLA adds no checks.
        idx = jnp.where((t >= 0) & (t < n), t, n).reshape(-1, 1)
        dnums = lax.ScatterDimensionNumbers(
            update_window_dims=(), inserted_window_dims=(0,), scatter_dims_to_operand_dims=(0,)
        )
        ones = jnp.ones(idx.shape[0], jnp.int32)
        out = lax.scatter_add(
            jnp.zeros(n + 1, jnp.int32),
            idx,
            ones,
            dnums,
            mode=lax.GatherScatterMode.PROMISE_IN_BOUNDS,
        )
        return out[:n]

    @count.def_vmap
    def _batched(axis_size: int, in_batched: list[bool], t: jax.Array) -> tuple[jax.Array, bool]:
        if not in_batched[0]:
            return count(t), False
        lane = lax.broadcasted_iota(jnp.int32, t.shape, 0)
        if axis_size * n >= _INT32_LIMIT:  # the flat index would overflow: vmap's own scatter
            inside = (t >= 0) & (t < n)
            safe = jnp.where(inside, t, n)
            return jnp.zeros((axis_size, n), jnp.int32).at[lane, safe].add(1, mode="drop"), True
        flat = jnp.where((t >= 0) & (t < n), t + lane * n, axis_size * n)
        return _voxel_counts(axis_size * n, flat).reshape(axis_size, n), True

    return count(targets)


def camera_pose(
    body_pos: jax.Array, body_rot: jax.Array, optical_to_body: jax.Array, offset: jax.Array
) -> tuple[jax.Array, jax.Array]:
    """World pose of a body-mounted camera: position and rotation optical -> world."""
    return body_pos + body_rot @ offset, body_rot @ optical_to_body
