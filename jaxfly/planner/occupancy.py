"""The local voxel map: its configuration, recentring, inflation, and occupancy look-ups.

Two pytrees: :class:`LogOddsMap` (the probabilistic map, updated from depth images and the camera
pose by ray casting in :mod:`jaxfly.planner.raycast`, as EGO-Planner's
``GridMap::projectDepthImage`` + ``raycastProcess``) and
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

from jaxfly.world.geometry import rasterize
from jaxfly.world.scene import Scene

FRAME_RULES = ("majority", "hit_wins")  # MapConfig.frame_rule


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
        hit: Log-odds added to a voxel that a frame counts as hit (logit 0.65).
        miss: Log-odds added to one it counts as missed (logit 0.35).
        frame_rule: How a frame counts a voxel that some rays end in and others cross.
            ``"majority"`` (EGO's ``grid_map.cpp``): hit when its hits are at least its misses.
            ``"hit_wins"`` (OctoMap's ``computeUpdate``): hit when any ray ends in it, so a
            thin obstacle that most rays pass beside (a tripod's mast, a pole) still enters the
            map.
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
    frame_rule: str = "majority"
    min_depth: float = 0.2
    max_depth: float = 5.0
    max_ray_length: float = 4.5
    pixel_skip: int = 2
    image_margin: int = 1
    ray_step: float = 0.5

    def __post_init__(self) -> None:
        if self.frame_rule not in FRAME_RULES:
            raise ValueError(f"frame_rule must be one of {FRAME_RULES}, got {self.frame_rule!r}")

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
