"""Goal clearance: a goal near an observed surface backs off towards the camera, or fails closed."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from jaxfly.grounding.grid import GRID_MODES
from jaxfly.grounding.host import project_cell_host
from jaxfly.grounding.project import (
    NO_CLEARANCE,
    OK,
    make_projection_params,
    project_cell,
    reason_text,
)
from jaxfly.world.camera import Intrinsics, camera_extrinsic, make_camera_pose

W, H = 64, 48
INTR = Intrinsics(W, H, 59.0, 31.5, 23.5)  # the centre cell looks straight ahead
GRID = GRID_MODES["3x3"]
CENTRE = 4
ALTITUDE = 1.2
# float32 points a few metres away: 1e-4 m is far below the 0.1 m spacing of the back-off points.
ATOL = 1e-4


def _params(clearance: float, standoff: float = 1.0):
    return make_projection_params(
        depth_min_m=0.3, depth_max_m=4.0, altitude_band_m=0.0, clearance_m=clearance,
        max_standoff_m=standoff,
    )  # fmt: skip


def _level_pose():
    return make_camera_pose((0.0, 0.0, ALTITUDE), (1.0, 0.0, 0.0, 0.0))


def _wall(distance: float = 2.0) -> np.ndarray:
    return np.full((H, W), distance, np.float32)  # a wall square to the optical axis


def test_goal_on_a_wall_backs_off_to_the_first_clear_point():
    pose = _level_pose()
    paper = project_cell(_params(0.0), INTR, _wall(), CENTRE, pose, GRID)
    assert int(paper.reason) == OK and float(paper.standoff_m) == 0.0
    np.testing.assert_allclose(paper.goal, [2.0, 0.0, ALTITUDE], atol=ATOL)  # on the wall
    cleared = project_cell(_params(0.25), INTR, _wall(), CENTRE, pose, GRID)
    assert bool(cleared.valid) and int(cleared.reason) == OK
    # Back-off points every 0.1 m: 0.3 m is the first at least 0.25 m from the wall plane.
    np.testing.assert_allclose(cleared.standoff_m, 0.3, atol=ATOL)
    np.testing.assert_allclose(cleared.goal, [1.7, 0.0, ALTITUDE], atol=ATOL)


def test_goal_above_a_low_surface_is_not_moved():
    # Pitched 40 degrees down at the floor: the goal (the floor point, lifted to the flight
    # altitude) is 1.2 m above every reading.
    r_cb, t_cb = camera_extrinsic((0.0, 0.0, 0.0), np.radians(40.0))
    pose = make_camera_pose((0.0, 0.0, ALTITUDE), (1.0, 0.0, 0.0, 0.0), r_cb, t_cb)
    v, u = np.mgrid[0:H, 0:W].astype(np.float64)
    rays = np.stack([(u - INTR.cx) / INTR.fx, (v - INTR.cy) / INTR.fy, np.ones_like(u)], -1)
    down = (rays @ np.asarray(r_cb).T)[..., 2]  # world z of each unit-depth ray (level body)
    depth = np.where(down < -1e-3, ALTITUDE / -np.minimum(down, -1e-3), 0.0).astype(np.float32)
    paper = project_cell(_params(0.0), INTR, depth, CENTRE, pose, GRID)
    cleared = project_cell(_params(0.25), INTR, depth, CENTRE, pose, GRID)
    assert bool(cleared.valid) and float(cleared.standoff_m) == 0.0
    np.testing.assert_allclose(cleared.goal, paper.goal, atol=ATOL)


def test_no_clear_point_within_the_standoff_fails_closed():
    cleared = project_cell(_params(0.25, standoff=0.1), INTR, _wall(), CENTRE, _level_pose(), GRID)
    assert not bool(cleared.valid) and int(cleared.reason) == NO_CLEARANCE
    assert np.all(np.isnan(cleared.goal)) and np.isnan(float(cleared.standoff_m))
    assert "clear" in reason_text(int(cleared.reason))


def _frame_points(depth, position, quat_wxyz, r_cb, t_cb, lo=0.3, hi=4.0):
    """Independent numpy + scipy: the frame's valid readings as world points."""
    ok = np.isfinite(depth) & (depth >= lo) & (depth <= hi)
    v, u = np.nonzero(ok)
    d = depth[ok].astype(np.float64)
    cam = np.stack([d * (u - INTR.cx) / INTR.fx, d * (v - INTR.cy) / INTR.fy, d], 1)
    w, x, y, z = quat_wxyz
    r_wb = Rotation.from_quat([x, y, z, w]).as_matrix()
    return (cam @ np.asarray(r_cb).T + t_cb) @ r_wb.T + position


@pytest.mark.parametrize("trial", range(3))
def test_random_frames_keep_the_clearance_from_every_reading_of_the_frame(trial):
    rng = np.random.default_rng(10 + trial)
    clearance, outcomes = 0.3, []
    for cell in range(GRID.n_cells):
        # Sparse readings (a few hundred points), so that some goals back off and find a clear
        # point and some do not.
        depth = rng.uniform(0.5, 3.5, size=(H, W)).astype(np.float32)
        depth[rng.random((H, W)) < 0.9] = 0.0
        position = rng.uniform(-2, 2, 3) + [0, 0, ALTITUDE]
        yaw = rng.uniform(-np.pi, np.pi)
        quat = (np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2))
        r_cb, t_cb = camera_extrinsic(rng.normal(size=3) * 0.05, rng.uniform(0.0, 0.5))
        pose = make_camera_pose(position, quat, r_cb, t_cb)
        paper = project_cell(_params(0.0), INTR, depth, cell, pose, GRID)
        out = project_cell(_params(clearance, standoff=2.0), INTR, depth, cell, pose, GRID)
        host = project_cell_host(_params(clearance, standoff=2.0), INTR, depth, cell, pose, GRID)
        assert int(host.reason) == int(out.reason)
        if not bool(out.valid):
            assert int(out.reason) == NO_CLEARANCE and bool(paper.valid)
            outcomes.append("none clear")
            continue
        np.testing.assert_allclose(host.goal, out.goal, atol=ATOL)
        points = _frame_points(depth, position, quat, r_cb, t_cb)
        gaps = np.linalg.norm(points - np.asarray(out.goal, np.float64), axis=1)
        assert gaps.min() >= clearance - ATOL
        # The goal moved horizontally, towards the camera, by the reported standoff.
        moved = np.asarray(out.goal, np.float64) - np.asarray(paper.goal, np.float64)
        assert abs(moved[2]) < ATOL
        np.testing.assert_allclose(np.linalg.norm(moved), out.standoff_m, atol=ATOL)
        towards = (np.asarray(pose.position) - np.asarray(paper.goal))[:2]
        assert moved[:2] @ towards >= -ATOL
        outcomes.append("moved" if float(out.standoff_m) > 0 else "clear")
    assert "moved" in outcomes, outcomes


def test_negative_clearance_is_refused():
    with pytest.raises(ValueError, match="clearance"):
        make_projection_params(clearance_m=-0.1)
