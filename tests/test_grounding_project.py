"""Back-projection of a grid cell to a world goal (paper eq. 1) against independent references."""

from __future__ import annotations

import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp
from scipy.spatial.transform import Rotation

from jaxfly.grounding.grid import GRID_MODES
from jaxfly.grounding.host import project_cell_host
from jaxfly.grounding.median import masked_median
from jaxfly.grounding.project import (
    BAD_POSE,
    NO_CELL,
    NO_VALID_DEPTH,
    OK,
    OUTSIDE_ALTITUDE_BAND,
    TOO_FEW_VALID_DEPTH,
    back_project,
    camera_to_world,
    make_projection_params,
    project_cell,
    project_pixel,
)
from jaxfly.world.camera import (
    FORWARD_CAMERA_ROTATION,
    Intrinsics,
    camera_extrinsic,
    d435i_colour,
    from_pinhole,
    make_camera_pose,
)
from jaxfly.world.rendering import render_numpy
from jaxfly.world.rooms import cylinder_room

W, H = 64, 48
INTR = Intrinsics(W, H, 59.0, 31.2, 24.7)
PARAMS = make_projection_params(depth_min_m=0.3, depth_max_m=3.0, altitude_band_m=50.0)
# float32 arithmetic on goals a few metres away: 1e-4 m is ~30 ulp, far below any real error.
ATOL = 1e-4


def _reference(depth, grid, intr, position, quat_wxyz, r_cb, t_cb, cell, lo=0.3, hi=3.0):
    """Plain numpy + scipy: per-pixel cell owner, np.median, eq. 1, scipy's rotation."""
    h, w = depth.shape
    row, col = divmod(cell, grid.cols)
    owner_v = np.floor((np.arange(h) + 0.5) * grid.rows / h).astype(int)
    owner_u = np.floor((np.arange(w) + 0.5) * grid.cols / w).astype(int)
    in_cell = (owner_v[:, None] == row) & (owner_u[None, :] == col)
    ok = in_cell & np.isfinite(depth) & (depth > 0) & (depth >= lo) & (depth <= hi)
    if not ok.any():
        return None
    d = np.median(depth[ok])
    u = (col + 0.5) * w / grid.cols - 0.5
    v = (row + 0.5) * h / grid.rows - 0.5
    p_cam = d * np.array([(u - intr[2]) / intr[0], (v - intr[3]) / intr[1], 1.0])
    w_, x, y, z = quat_wxyz
    r_wb = Rotation.from_quat([x, y, z, w_]).as_matrix()
    return r_wb @ (r_cb @ p_cam + t_cb) + position, d


def _random_depth(rng, invalid_fraction=0.3):
    depth = rng.uniform(0.1, 4.0, size=(H, W)).astype(np.float32)
    holes = rng.random((H, W)) < invalid_fraction
    depth[holes] = rng.choice([0.0, np.nan, np.inf], size=holes.sum())
    return depth


@pytest.mark.parametrize("grid_name", ["1x1", "3x3", "5x5"])
def test_matches_numpy_scipy_reference_on_random_frames_and_poses(grid_name):
    grid, rng = GRID_MODES[grid_name], np.random.default_rng(1)
    for trial in range(4):
        depth = _random_depth(rng)
        quat = Rotation.random(random_state=trial).as_quat()  # x, y, z, w
        quat_wxyz = np.roll(quat, 1)
        r_cb, t_cb = camera_extrinsic(rng.normal(size=3) * 0.1, rng.uniform(-0.5, 0.5))
        position = rng.normal(size=3)
        pose = make_camera_pose(position, quat_wxyz, r_cb, t_cb)
        for cell in range(grid.n_cells):
            out = project_cell(PARAMS, INTR, jnp.asarray(depth), cell, pose, grid=grid)
            goal, d = _reference(
                depth, grid, (59.0, 59.0, 31.2, 24.7), position, quat_wxyz, r_cb, t_cb, cell
            )
            assert bool(out.valid) and int(out.reason) == OK
            np.testing.assert_allclose(float(out.depth_m), d, rtol=1e-6)
            np.testing.assert_allclose(np.asarray(out.goal), goal, atol=ATOL)


_MEDIAN = jax.jit(masked_median)


@settings(max_examples=150, deadline=None)
@given(
    hnp.arrays(
        np.float32,
        33,
        elements=st.one_of(
            st.floats(0.0009765625, 50.0, width=32), st.sampled_from([0.5, 1.0, 2.0])
        ),
    ),
    hnp.arrays(np.bool_, 33),
)
def test_masked_median_is_numpys_median(values, mask):
    median, count = _MEDIAN(jnp.asarray(values), jnp.asarray(mask))
    assert int(count) == mask.sum()
    if mask.any():
        assert float(median) == pytest.approx(float(np.median(values[mask])), rel=1e-7)
    else:
        assert math.isnan(float(median))


def test_eq1_back_projection():
    point = back_project(INTR, jnp.array([31.2 + 59.0, 24.7 - 29.5]), jnp.float32(2.0))
    np.testing.assert_allclose(np.asarray(point), [2.0, -1.0, 2.0], atol=1e-6)


def _wall_frame(position=(0.0, 0.0, 1.0), quat=(1.0, 0.0, 0.0, 0.0), offset=(0.0, 0.0, 0.0)):
    r_cb, t_cb = camera_extrinsic(offset)
    pose = make_camera_pose(position, quat, r_cb, t_cb)
    intr = d435i_colour(W, H)
    depth, _, _ = render_numpy(cylinder_room([], wall_x=2.5), pose, intr)
    return jnp.asarray(depth), intr, pose


def test_goal_lies_on_a_rendered_wall_and_follows_yaw_and_extrinsic():
    depth, intr, pose = _wall_frame()
    grid = GRID_MODES["3x3"]
    out = project_cell(PARAMS, intr, depth, 4, pose, grid=grid)
    u, v = np.asarray(out.pixel)
    fx, fy, cx, cy = (float(x) for x in (intr.fx, intr.fy, intr.cx, intr.cy))
    # Camera right is world -y, camera down is world -z for a level forward camera.
    y_c, z_c = -(u - cx) / fx * 2.5, 1.0 - (v - cy) / fy * 2.5
    np.testing.assert_allclose(np.asarray(out.goal), [2.5, y_c, z_c], atol=ATOL)
    # The same depth seen by a body yawed 90 deg (facing +y) with the camera 0.1 m ahead.
    q_yaw = (math.cos(math.pi / 4), 0.0, 0.0, math.sin(math.pi / 4))
    r_cb, t_cb = camera_extrinsic((0.1, 0.0, 0.0))
    pose_yaw = make_camera_pose((0.0, 0.0, 1.0), q_yaw, r_cb, t_cb)
    out = project_cell(PARAMS, intr, depth, 4, pose_yaw, grid=grid)
    np.testing.assert_allclose(np.asarray(out.goal), [-y_c, 2.6, z_c], atol=ATOL)
    # The left cell's goal lies to the left (+y when facing +x) on the same wall.
    left = project_cell(PARAMS, intr, depth, 3, pose, grid=grid)
    assert float(left.goal[1]) > 0.3 and abs(float(left.goal[0]) - 2.5) < ATOL


def test_forward_camera_axes():
    # optical z (forward) -> body x, optical x (right) -> body -y, optical y (down) -> body -z
    np.testing.assert_array_equal(FORWARD_CAMERA_ROTATION @ [0, 0, 1], [1, 0, 0])
    np.testing.assert_array_equal(FORWARD_CAMERA_ROTATION @ [1, 0, 0], [0, -1, 0])
    np.testing.assert_array_equal(FORWARD_CAMERA_ROTATION @ [0, 1, 0], [0, 0, -1])
    rotation, _ = camera_extrinsic(pitch_down_rad=math.pi / 2)
    np.testing.assert_allclose(rotation @ [0, 0, 1], [0, 0, -1], atol=1e-12)  # looks down


def test_altitude_band_clamps_or_rejects():
    depth = jnp.full((H, W), 2.0, jnp.float32)
    pose = make_camera_pose((0.0, 0.0, 1.0))
    grid = GRID_MODES["3x3"]
    band = make_projection_params(altitude_band_m=0.2)
    top = project_cell(band, INTR, depth, 1, pose, grid=grid)  # top-centre: above the camera
    assert bool(top.valid) and bool(top.altitude_clamped)
    assert float(top.goal[2]) == pytest.approx(1.2)
    centre = project_cell(band, INTR, depth, 4, pose, grid=grid)
    assert bool(centre.valid) and not bool(centre.altitude_clamped)
    reject = make_projection_params(altitude_band_m=0.2, clamp_altitude=False)
    out = project_cell(reject, INTR, depth, 1, pose, grid=grid)
    assert not bool(out.valid) and int(out.reason) == OUTSIDE_ALTITUDE_BAND
    assert np.all(np.isnan(np.asarray(out.goal)))


@pytest.mark.parametrize(
    "case, reason",
    [
        ("zeros", NO_VALID_DEPTH),
        ("too_far", NO_VALID_DEPTH),
        ("too_near", NO_VALID_DEPTH),
        ("nan", NO_VALID_DEPTH),
        ("not_visible", NO_CELL),
        ("past_last", NO_CELL),
        ("sparse", TOO_FEW_VALID_DEPTH),
        ("nan_pose", BAD_POSE),
        ("zero_quat", BAD_POSE),
    ],
)
def test_every_rejection_has_its_reason(case, reason):
    depth = np.full((H, W), 2.0, np.float32)
    cell, params, pose = 4, PARAMS, make_camera_pose()
    if case == "zeros":
        depth[:] = 0.0
    elif case == "too_far":
        depth[:] = 3.5
    elif case == "too_near":
        depth[:] = 0.2
    elif case == "nan":
        depth[:] = np.nan
    elif case == "not_visible":
        cell = -1
    elif case == "past_last":
        cell = 9
    elif case == "sparse":
        depth[np.random.default_rng(0).random((H, W)) < 0.7] = 0.0
        params = make_projection_params(min_valid_fraction=0.5)
    elif case == "nan_pose":
        pose = make_camera_pose((0.0, np.nan, 0.0))
    elif case == "zero_quat":
        pose = make_camera_pose(quaternion=(0.0, 0.0, 0.0, 0.0))
    out = project_cell(params, INTR, jnp.asarray(depth), cell, pose, grid=GRID_MODES["3x3"])
    assert not bool(out.valid) and int(out.reason) == reason
    assert np.all(np.isnan(np.asarray(out.goal)))


def test_a_single_valid_pixel_is_enough_by_default():
    depth = np.zeros((H, W), np.float32)
    depth[24, 32] = 1.5
    out = project_cell(
        PARAMS, INTR, jnp.asarray(depth), 4, make_camera_pose(), grid=GRID_MODES["3x3"]
    )
    assert bool(out.valid) and float(out.depth_m) == 1.5
    assert float(out.valid_fraction) == pytest.approx(1 / (16 * 22))


def test_single_pixel_readout_reads_only_the_centre_pixel():
    depth = np.full((H, W), 2.0, np.float32)
    pixel_grid, pose = GRID_MODES["pixel"], make_camera_pose()
    u, v = round((1 + 0.5) * W / 3 - 0.5), round((1 + 0.5) * H / 3 - 0.5)
    depth[v, u] = 0.0
    out = project_cell(PARAMS, INTR, jnp.asarray(depth), 4, pose, grid=pixel_grid)
    assert int(out.reason) == NO_VALID_DEPTH
    median = project_cell(PARAMS, INTR, jnp.asarray(depth), 4, pose, grid=GRID_MODES["3x3"])
    assert bool(median.valid)
    depth[v, u] = 1.25
    out = project_cell(PARAMS, INTR, jnp.asarray(depth), 4, pose, grid=pixel_grid)
    assert bool(out.valid) and float(out.depth_m) == 1.25
    np.testing.assert_array_equal(np.asarray(out.pixel), [u, v])
    out = project_pixel(PARAMS, INTR, jnp.asarray(depth), jnp.array([u + 0.3, v - 0.4]), pose)
    assert float(out.depth_m) == 1.25


@pytest.fixture(scope="module")
def frames():
    rng = np.random.default_rng(7)
    return jnp.asarray(np.stack([_random_depth(rng) for _ in range(5)]))


def test_jit_equals_eager(frames):
    # The numerical pieces of project_cell, jitted and op by op (a whole eager project_cell would
    # spend ~15 s compiling single primitives on a loaded 2-core CI machine).
    pose = make_camera_pose((0.5, -0.2, 1.0), (0.9, 0.1, -0.2, 0.3))
    values = frames[0][:16, :22]
    mask = jnp.isfinite(values) & (values > 0)
    point = jnp.array([0.3, -0.2, 2.0])
    pixel = jnp.array([10.5, 30.25])
    jitted = (
        jax.jit(masked_median)(values, mask),
        jax.jit(camera_to_world)(pose, point),
        jax.jit(back_project)(INTR, pixel, jnp.float32(1.7)),
    )
    with jax.disable_jit():
        eager = (
            masked_median(values, mask),
            camera_to_world(pose, point),
            back_project(INTR, pixel, jnp.float32(1.7)),
        )
    leaves = zip(jax.tree_util.tree_leaves(jitted), jax.tree_util.tree_leaves(eager), strict=True)
    for a, b in leaves:
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), atol=ATOL)


def test_vmap_equals_loop_and_no_recompilation(frames):
    pose = make_camera_pose((0.5, -0.2, 1.0), (0.9, 0.1, -0.2, 0.3))
    grid = GRID_MODES["5x5"]
    cells = jnp.array([0, 6, 12, 19, 24])
    project = functools.partial(project_cell, grid=grid)
    batched = jax.vmap(project, in_axes=(None, None, 0, 0, None))(PARAMS, INTR, frames, cells, pose)
    for i in range(len(cells)):
        single = project(PARAMS, INTR, frames[i], cells[i], pose)
        np.testing.assert_allclose(np.asarray(batched.goal[i]), np.asarray(single.goal), atol=ATOL)
        assert int(batched.reason[i]) == int(single.reason)
    before = project_cell._cache_size()
    other = make_projection_params(depth_min_m=0.5, depth_max_m=2.5, altitude_band_m=0.1)
    for i in range(3):  # new depth values, cells, pose and thresholds: same compiled function
        project(other, INTR, frames[i] * 0.9, cells[i] + 1, make_camera_pose((i, 0.0, 1.0)))
    assert project_cell._cache_size() == before


@pytest.mark.parametrize("grid_name", ["1x1", "3x3", "5x5", "pixel"])
def test_host_path_equals_project_cell_on_every_cell(grid_name):
    # 47 x 61 splits unevenly, so windows get clamped at the image's edge.
    grid, rng = GRID_MODES[grid_name], np.random.default_rng(5)
    depth = rng.uniform(0.1, 4.0, size=(47, 61)).astype(np.float32)
    depth[rng.random(depth.shape) < 0.3] = 0.0
    pose = make_camera_pose((0.5, -0.2, 1.0), (0.9, 0.1, -0.2, 0.3))
    for cell in range(-1, grid.n_cells + 1):
        on_device = project_cell(PARAMS, INTR, jnp.asarray(depth), cell, pose, grid=grid)
        on_host = project_cell_host(PARAMS, INTR, depth, cell, pose, grid)
        for a, b in zip(
            jax.tree_util.tree_leaves(on_device), jax.tree_util.tree_leaves(on_host), strict=True
        ):
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_bad_parameters_are_refused():
    with pytest.raises(ValueError):
        make_projection_params(depth_min_m=2.0, depth_max_m=1.0)
    with pytest.raises(ValueError):
        make_projection_params(min_valid_fraction=1.5)
    with pytest.raises(ValueError):
        from_pinhole(W, H, -1.0, 1.0, 0.0, 0.0)
    with pytest.raises(ValueError, match="shape"):
        make_camera_pose(position=(0.0, 0.0))
