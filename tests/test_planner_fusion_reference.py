"""Depth fusion against a straightforward reference of EGO's rules, on random frames.

The reference below is the plain formulation: every ray sampled at once as (rays, samples, 3)
points, one scatter-add each for hits and misses, inflation by ``lax.reduce_window``. The library
computes the same counts another way (axis by axis, a flat scatter under ``vmap``, shifted-slice
dilation); the fused log-odds and the inflated grids must be bit-identical, under either of
``MapConfig.frame_rule``'s rules.
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax import lax

from jaxfly.planner import occupancy, raycast
from jaxfly.planner.occupancy import LogOddsMap, MapConfig
from jaxfly.stack import fusion
from jaxfly.world import camera

MAP = MapConfig(shape=(36, 30, 20), inflation=0.2, ground_height=0.0, ceiling_height=2.6)
INTR = camera.D435I_COLOUR_640X480.scaled(0.1)  # 64 x 48


def _reference_fuse_depth(cfg, m, depth, cam_pos, cam_rot, intr):  # noqa: ANN001, ANN202
    """EGO's ray casting, one scatter per count (see ``raycast.fuse_depth``)."""
    vs = jnp.arange(cfg.image_margin, intr.height - cfg.image_margin, cfg.pixel_skip)
    us = jnp.arange(cfg.image_margin, intr.width - cfg.image_margin, cfg.pixel_skip)
    v, u = jnp.meshgrid(vs, us, indexing="ij")
    d = depth[v, u].reshape(-1)
    rays = jnp.stack(
        [
            (u.reshape(-1) - intr.cx) / intr.fx,
            (v.reshape(-1) - intr.cy) / intr.fy,
            jnp.ones_like(d),
        ],
        -1,
    ).astype(depth.dtype)
    d = jnp.where((d == 0.0) | (d > cfg.max_depth), cfg.max_ray_length + 0.1, d)
    valid = jnp.isfinite(d) & (d >= cfg.min_depth)
    vec = (rays * jnp.where(valid, d, cfg.min_depth)[:, None]) @ cam_rot.T
    length = jnp.linalg.norm(vec, axis=-1)
    is_hit = valid & (length <= cfg.max_ray_length)
    reach = jnp.minimum(length, cfg.max_ray_length)
    unit = vec / jnp.maximum(length, 1e-9)[:, None]
    dims, n = jnp.asarray(cfg.shape), math.prod(cfg.shape)

    def flat_index(p):  # noqa: ANN001, ANN202
        idx = jnp.floor((p - m.origin) / cfg.resolution).astype(jnp.int32)
        safe = jnp.clip(idx, 0, dims - 1)
        flat = (safe[..., 0] * cfg.shape[1] + safe[..., 1]) * cfg.shape[2] + safe[..., 2]
        return flat, jnp.all((idx >= 0) & (idx < dims), axis=-1)

    end_flat, end_in = flat_index(cam_pos + unit * reach[:, None])
    hits = jnp.zeros(n, jnp.int32).at[jnp.where(is_hit & end_in, end_flat, n)].add(1, mode="drop")
    step = cfg.ray_step * cfg.resolution
    s = (jnp.arange(int(math.ceil((cfg.max_ray_length + cfg.resolution) / step))) + 0.5) * step
    flat, inside = flat_index(cam_pos + unit[:, None, :] * s[None, :, None].astype(unit.dtype))
    new_voxel = jnp.concatenate([jnp.ones_like(flat[:, :1], bool), flat[:, 1:] != flat[:, :-1]], 1)
    counted = valid[:, None] & inside & new_voxel & (s[None, :] < reach[:, None])
    counted &= ~(is_hit[:, None] & (flat == end_flat[:, None]))
    misses = jnp.zeros(n, jnp.int32).at[jnp.where(counted, flat, n)].add(1, mode="drop")
    old = m.log_odds.reshape(-1)
    hit_now = hits > 0 if cfg.frame_rule == "hit_wins" else hits >= misses
    new = jnp.clip(
        jnp.maximum(old, cfg.clamp_min) + jnp.where(hit_now, cfg.hit, cfg.miss),
        cfg.clamp_min,
        cfg.clamp_max,
    )
    return LogOddsMap(jnp.where(hits + misses > 0, new, old).reshape(cfg.shape), m.origin)


def _reference_fuse(cfg, m, depth, pose, intr):  # noqa: ANN001, ANN202
    """``stack.fusion.fuse`` from the reference fusion and a reduce_window inflation."""
    moved = occupancy.recenter(cfg, m, pose.position)
    cam_pos, cam_rot = camera.camera_frame(pose)
    depth = jnp.where(jnp.isnan(depth), 0.0, depth)
    fused = _reference_fuse_depth(cfg, moved, depth, cam_pos, cam_rot, intr)
    r = cfg.inflation_voxels
    occupied = fused.log_odds > cfg.occupied
    for axis in range(3):
        window, pad = [1, 1, 1], [(0, 0)] * 3
        window[axis], pad[axis] = 2 * r + 1, (r, r)
        occupied = lax.reduce_window(occupied, False, lax.bitwise_or, window, (1, 1, 1), pad)
    return fused, occupied


def _random_frames(rng: np.random.Generator, lanes: int) -> tuple:
    """Depth with holes (0, NaN), far and near readings; poses spread over the map."""
    depth = rng.uniform(0.1, 6.0, (lanes, INTR.height, INTR.width)).astype(np.float32)
    # Smooth patches (surfaces), so that neighbouring rays end in the same voxels.
    depth[:, : INTR.height // 2, : INTR.width // 2] = rng.uniform(0.5, 3.0, (lanes, 1, 1))
    depth[rng.random(depth.shape) < 0.05] = 0.0
    depth[rng.random(depth.shape) < 0.02] = np.nan
    pos = rng.uniform([-0.4, -0.4, 0.6], [0.4, 0.4, 1.4], (lanes, 3)).astype(np.float32)
    yaw = rng.uniform(-np.pi, np.pi, lanes)
    quat = np.stack([np.cos(yaw / 2), 0 * yaw, 0 * yaw, np.sin(yaw / 2)], -1).astype(np.float32)
    poses = jax.vmap(lambda p, q: camera.mounted_pose(p, q, camera.VLN_MOUNT))(pos, quat)
    return jnp.asarray(depth), poses


@pytest.mark.parametrize("frame_rule", occupancy.FRAME_RULES)
def test_fuse_equals_the_reference_on_random_frames_vmapped_and_alone(frame_rule: str) -> None:
    rng = np.random.default_rng(7)
    lanes = 3
    cfg = dataclasses.replace(MAP, frame_rule=frame_rule)
    new = jax.jit(jax.vmap(lambda m, d, p: fusion.fuse(cfg, m, d, p, INTR)))
    ref = jax.jit(jax.vmap(lambda m, d, p: _reference_fuse(cfg, m, d, p, INTR)))
    maps = jax.vmap(lambda c: fusion.empty(cfg, c)[0])(jnp.zeros((lanes, 3)) + 0.05)
    want = maps
    occupied_seen = 0
    still = _random_frames(rng, lanes)
    # Two frames from new poses (the map moves), then eight from one: voxels become occupied.
    for frame in range(10):
        depth, poses = _random_frames(rng, lanes) if frame < 2 else still
        maps, grids = new(maps, depth, poses)
        want, want_occ = ref(want, depth, poses)
        np.testing.assert_array_equal(maps.log_odds, want.log_odds)
        np.testing.assert_array_equal(maps.origin, want.origin)
        np.testing.assert_array_equal(grids.occupied, want_occ)
        occupied_seen += int(want_occ.sum())
    assert occupied_seen > 0, "the frames must make some voxels occupied"
    one = jax.tree.map(lambda x: x[0], (maps, depth, poses))
    alone, grid = jax.jit(lambda m, d, p: fusion.fuse(cfg, m, d, p, INTR))(*one)
    want_alone, want_grid = jax.jit(lambda m, d, p: _reference_fuse(cfg, m, d, p, INTR))(*one)
    np.testing.assert_array_equal(alone.log_odds, want_alone.log_odds)
    np.testing.assert_array_equal(grid.occupied, want_grid)


def test_voxel_counts_under_nested_vmap_equal_bincount() -> None:
    rng = np.random.default_rng(3)
    n = 50
    targets = rng.integers(-5, n + 5, (2, 3, 40)).astype(np.int32)  # some outside [0, n)
    counts = jax.jit(jax.vmap(jax.vmap(lambda t: raycast._voxel_counts(n, t))))(targets)
    for i in range(2):
        for j in range(3):
            t = targets[i, j]
            want = np.bincount(t[(t >= 0) & (t < n)], minlength=n)
            np.testing.assert_array_equal(counts[i, j], want)
    np.testing.assert_array_equal(
        raycast._voxel_counts(n, jnp.asarray(targets[0, 0])), counts[0, 0]
    )
