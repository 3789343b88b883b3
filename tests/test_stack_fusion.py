"""The stack's map fusion: a rendered wall seen from a mounted camera, fused into the local map.

The camera pose is checked against scipy's rotations (an independent composition of the body
attitude and the mount); what the map holds against the scene's geometry. Small images and maps.
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from jaxfly.planner import occupancy, raycast
from jaxfly.stack import fusion
from jaxfly.world import camera, rendering, scene

MAP = occupancy.MapConfig(shape=(40, 40, 24), pixel_skip=1)
INTR = camera.D435I_COLOUR_640X480.scaled(0.1)  # 64 x 48
MOUNT = camera.CameraMount(translation=(0.1, 0.02, -0.03), pitch_down_rad=0.2)
WALL_X = 2.03  # the wall's near face, inside a voxel (a face on a voxel boundary is a coin toss)
WALL = scene.make_scene(boxes=[[WALL_X + 0.1, 0.0, 1.0, 0.1, 1.5, 1.0, 0.0]])
FUSE = jax.jit(fusion.fuse, static_argnums=0)
POS_TOL = 1e-5  # float32 rounding of a composed pose [m]


def _pose(yaw: float, position: tuple[float, float, float] = (0.0, 0.0, 1.0)) -> camera.CameraPose:
    xyzw = Rotation.from_euler("ZY", [yaw, 0.05]).as_quat()  # a little nose-down pitch too
    return camera.mounted_pose(jnp.asarray(position), jnp.asarray(np.roll(xyzw, 1)), MOUNT)


@functools.cache
def _depth(yaw: float) -> np.ndarray:
    cam_pos, cam_rot = camera.camera_frame(_pose(yaw))
    return np.asarray(rendering.render_depth(WALL, cam_pos, cam_rot, INTR))


def _scipy_camera(pose: camera.CameraPose) -> tuple[np.ndarray, np.ndarray]:
    """Camera origin and optical -> world rotation, composed with scipy."""
    body = Rotation.from_quat(np.roll(np.asarray(pose.quaternion, np.float64), -1))
    pitch = Rotation.from_rotvec([0.0, MOUNT.pitch_down_rad, 0.0])  # nose down about body +y
    optical_to_forward = Rotation.from_matrix(camera.FORWARD_CAMERA_ROTATION)
    optical_to_world = body * pitch * optical_to_forward
    origin = np.asarray(pose.position, np.float64) + body.apply(MOUNT.translation)
    return origin, optical_to_world.as_matrix()


def test_fusion_uses_the_mounted_camera_pose() -> None:
    pose, depth = _pose(0.3), _depth(0.3)
    origin, rot = _scipy_camera(pose)
    got_origin, got_rot = camera.camera_frame(pose)
    np.testing.assert_allclose(got_origin, origin, atol=POS_TOL)
    np.testing.assert_allclose(got_rot, rot, atol=POS_TOL)
    start, _ = fusion.empty(MAP, jnp.zeros(3))
    log_map, grid = FUSE(MAP, start, depth, pose, INTR)
    # The reference: recentre on the body, fuse from scipy's camera pose, inflate.
    ref = occupancy.recenter(MAP, start, pose.position)
    origin, rot = jnp.asarray(origin, jnp.float32), jnp.asarray(rot, jnp.float32)
    ref = jax.jit(raycast.fuse_depth, static_argnums=0)(MAP, ref, depth, origin, rot, INTR)
    np.testing.assert_array_equal(log_map.origin, ref.origin)
    # A ray sample within float32 rounding of a voxel face may fall either side.
    assert np.mean(np.asarray(log_map.log_odds) != np.asarray(ref.log_odds)) < 1e-4
    np.testing.assert_array_equal(grid.occupied, occupancy.inflate(MAP, log_map).occupied)


def test_the_map_holds_the_wall_and_the_free_space_before_it() -> None:
    pose = _pose(0.0)
    start, _ = fusion.empty(MAP, jnp.array([5.0, 5.0, 1.0]))  # elsewhere: recentred on the body
    log_map, grid = FUSE(MAP, start, _depth(0.0), pose, INTR)
    expected_origin = occupancy.snapped_origin(MAP, pose.position)
    np.testing.assert_allclose(log_map.origin, expected_origin, atol=POS_TOL)
    # Points on the wall's face seen by the camera (ahead, within the image's field of view).
    face = jnp.array([[WALL_X + 0.02, y, z] for y in (-0.3, 0.0, 0.3) for z in (0.8, 1.0)])
    assert np.all(np.asarray(occupancy.is_occupied(grid, face)))
    free = jnp.array([[x, 0.0, 0.9] for x in (0.8, 1.2, 1.6)])  # between the camera and the wall
    assert not np.any(np.asarray(occupancy.is_occupied(grid, free)))
    occupied = np.argwhere(np.asarray(log_map.log_odds) > MAP.occupied)
    centres = np.asarray(log_map.origin) + (occupied + 0.5) * MAP.resolution
    # Every occupied voxel touches the wall (within a voxel's half diagonal).
    assert np.all(np.abs(centres[:, 0] - WALL_X) <= np.sqrt(3) * MAP.resolution / 2 + 1e-6)


def test_no_reading_is_a_free_ray_and_a_bad_pose_leaves_the_map() -> None:
    depth = _depth(0.0).copy()
    depth[::3] = 0.0
    holes = np.where(depth == 0.0, np.nan, depth)
    start, _ = fusion.empty(MAP, jnp.zeros(3))
    zero, _ = FUSE(MAP, start, depth, _pose(0.0), INTR)
    nan, _ = FUSE(MAP, start, holes, _pose(0.0), INTR)
    np.testing.assert_array_equal(zero.log_odds, nan.log_odds)
    fused, _ = FUSE(MAP, start, depth, _pose(0.0), INTR)
    lost = dataclasses.replace(_pose(0.0), position=jnp.array([jnp.nan, 0.0, 1.0]))
    kept, grid = FUSE(MAP, fused, depth, lost, INTR)
    np.testing.assert_array_equal(kept.log_odds, fused.log_odds)
    np.testing.assert_array_equal(kept.origin, fused.origin)
    np.testing.assert_array_equal(grid.occupied, occupancy.inflate(MAP, fused).occupied)


def test_jit_equals_eager_and_vmap_equals_a_loop() -> None:
    yaws = (-0.2, 0.0, 0.25)
    poses = [_pose(y, (0.1 * i, 0.0, 1.0)) for i, y in enumerate(yaws)]
    depths = np.stack([_depth(y) for y in yaws])
    start, _ = fusion.empty(MAP, jnp.zeros(3))
    eager, _ = fusion.fuse(MAP, start, depths[0], poses[0], INTR)
    jitted, _ = FUSE(MAP, start, depths[0], poses[0], INTR)
    np.testing.assert_array_equal(eager.log_odds, jitted.log_odds)
    stacked = jax.tree.map(lambda *x: jnp.stack(x), *poses)
    batch = jax.jit(jax.vmap(functools.partial(fusion.fuse, MAP), in_axes=(None, 0, 0, None)))
    maps, grids = batch(start, depths, stacked, INTR)
    for i in range(len(yaws)):
        one, grid = FUSE(MAP, start, depths[i], poses[i], INTR)
        np.testing.assert_array_equal(maps.log_odds[i], one.log_odds)
        np.testing.assert_array_equal(grids.occupied[i], grid.occupied)


def test_an_image_of_another_size_gets_the_camera_resized() -> None:
    assert fusion.matching_intrinsics(INTR, (48, 64)) is INTR
    assert fusion.matching_intrinsics(INTR, (24, 32)) == INTR.resized(32, 24)
    with pytest.raises(ValueError, match="aspect ratio"):
        fusion.matching_intrinsics(INTR, (48, 48))
    with pytest.raises(ValueError, match=r"\(H, W\)"):
        fusion.matching_intrinsics(INTR, (48, 64, 1))
