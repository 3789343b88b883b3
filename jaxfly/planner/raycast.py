"""Depth fusion by ray casting: EGO-Planner's ``GridMap::projectDepthImage`` + ``raycastProcess``.

One frame updates a :class:`~jaxfly.planner.occupancy.LogOddsMap`: every used pixel's ray counts
a hit in its end voxel and a miss in every voxel it crosses before, and each touched voxel moves
by ``MapConfig.hit`` or ``miss`` by the frame's ``frame_rule``. Written for one map; under
``vmap`` the lanes' counts become one flat scatter (:func:`_voxel_counts`).
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
from jax import lax
from jax.custom_batching import custom_vmap

from jaxfly.planner.occupancy import LogOddsMap, MapConfig, _flat_index, voxel_index
from jaxfly.world.camera import Intrinsics

_SCATTER_STEPS = 2  # scan steps of the fusion's miss scatter (>= 2: a loop of one is inlined)
_INT32_LIMIT = 2**31 - 1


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
    this frame gets ``+hit`` if its hits are at least its misses (``cfg.frame_rule``
    ``"hit_wins"``: if it has any hit), else ``+miss`` (an unknown voxel starts from
    ``clamp_min``), then the value is clamped.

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
    hit_now = hits > 0 if cfg.frame_rule == "hit_wins" else hits >= misses
    delta = jnp.where(hit_now, cfg.hit, cfg.miss)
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
