"""Depth into the planner's map: one frame fused where the camera was, the map kept around the body.

One step of the perception the stack flies with, shared by simulation and the onboard runtime:
the camera's world pose from the body pose and the mount (:func:`jaxfly.world.camera.camera_frame`),
the local map recentred on the body, the depth frame fused into its log-odds
(:func:`jaxfly.planner.raycast.fuse_depth`, EGO-Planner's ray casting), then thresholded and
inflated into the grid the planner reads. Pure and written for one map: ``jax.jit`` it with the
map settings static, ``jax.vmap`` it over vehicles.

Depth is z-depth in metres aligned to the camera of ``intrinsics``; NaN and 0 both mean "no
reading" and, as in EGO, become free-space rays of ``max_ray_length`` (the RealSense reports
no-data as 0).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from jaxfly.planner.occupancy import (
    LogOddsMap,
    MapConfig,
    OccupancyGrid,
    empty_map,
    inflate,
    recenter,
)
from jaxfly.planner.raycast import fuse_depth
from jaxfly.world.camera import CameraPose, Intrinsics, camera_frame


def empty(cfg: MapConfig, centre: jax.Array) -> tuple[LogOddsMap, OccupancyGrid]:
    """A map of unknown voxels around ``centre`` and its grid (unknown is free to the planner)."""
    log_map = empty_map(cfg, jnp.asarray(centre, jnp.float32))
    return log_map, inflate(cfg, log_map)


def matching_intrinsics(intrinsics: Intrinsics, depth_shape: tuple[int, ...]) -> Intrinsics:
    """``intrinsics`` for an image of ``depth_shape`` (H, W): resized if the sizes differ.

    Raises:
        ValueError: If the depth image is not two-dimensional, or has another aspect ratio than
            the camera (it cannot be the same camera's image).
    """
    if len(depth_shape) != 2:
        raise ValueError(f"depth must be an (H, W) image, got shape {tuple(depth_shape)}")
    height, width = depth_shape
    if (intrinsics.width, intrinsics.height) == (width, height):
        return intrinsics
    return intrinsics.resized(width, height)


def fuse(
    cfg: MapConfig,
    log_map: LogOddsMap,
    depth: jax.Array,
    pose: CameraPose,
    intrinsics: Intrinsics,
) -> tuple[LogOddsMap, OccupancyGrid]:
    """Recentres the map on the body, fuses one depth frame seen from ``pose``, and inflates.

    Args:
        cfg: Map geometry and fusion constants (static).
        log_map: The map before this frame.
        depth: (H, W) z-depth [m]; NaN or 0 where there is no reading.
        pose: Body pose and camera mount at the frame's capture time.
        intrinsics: The depth image's camera (static; resized to the image if its size differs).

    Returns:
        ``(log_map, grid)``: the updated map and the planner's inflated grid of it; the map as it
        was (not recentred) when a field of ``pose`` is not finite.
    """
    intrinsics = matching_intrinsics(intrinsics, depth.shape)
    finite = jnp.all(jnp.stack([jnp.all(jnp.isfinite(x)) for x in jax.tree.leaves(pose)]))
    fused = recenter(cfg, log_map, pose.position.astype(log_map.origin.dtype))
    cam_pos, cam_rot = camera_frame(pose)  # body pose + mount -> the camera in the world
    depth = jnp.asarray(depth, jnp.float32)
    depth = jnp.where(jnp.isnan(depth), 0.0, depth)  # no reading: a free-space ray, as 0 is
    fused = fuse_depth(cfg, fused, depth, cam_pos, cam_rot, intrinsics)
    # A pose that is not finite (a lost odometry fix) would poison the map: keep it as it was.
    log_map = jax.tree.map(lambda new, old: jnp.where(finite, new, old), fused, log_map)
    return log_map, inflate(cfg, log_map)
