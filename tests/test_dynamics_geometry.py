"""Obstacle layouts for the MJX backend: row validation, MuJoCo geom values, per-world batching."""

from __future__ import annotations

import math

import mujoco
import numpy as np
import pytest

from jaxfly.dynamics import crazyflie, stack_airframes
from jaxfly.dynamics.geometry import EMPTY, PARK_DEPTH, layout_from_rows, mujoco_geoms
from jaxfly.dynamics.mjx_backend import compile_model, make_params, params_in_axes


def test_rows_become_mujoco_geoms() -> None:
    layout = layout_from_rows(
        cylinders=[[1.0, 2.0, 0.3, 0.0, 2.0]],
        boxes=[[2.0, 0.0, 1.0, 0.5, 0.4, 1.0, math.pi / 2]],
        capsules=[[0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.1], [0.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.1]],
        capsule_mask=[True, False],
        floor_z=-0.5,
    )
    g = mujoco_geoms(layout)
    # Slots: floor, cylinder (a capsule around it), box, capsule, parked capsule.
    np.testing.assert_allclose(g["pos"][0], [0.0, 0.0, -0.5])
    np.testing.assert_allclose(g["pos"][1], [1.0, 2.0, 1.0])
    np.testing.assert_allclose(g["size"][1, :2], [0.3, 1.0])
    np.testing.assert_allclose(g["quat"][2], [math.cos(math.pi / 4), 0, 0, math.sin(math.pi / 4)])
    np.testing.assert_allclose(g["size"][2], [0.5, 0.4, 1.0])
    # The x-pointing capsule: +z turned onto +x, centred between its end points.
    np.testing.assert_allclose(g["pos"][3], [0.5, 0.0, 0.0])
    w, x, y, z = g["quat"][3]
    axis = [2 * (x * z + w * y), 2 * (y * z - w * x), 1 - 2 * (x * x + y * y)]
    np.testing.assert_allclose(axis, [1.0, 0.0, 0.0], atol=1e-6)
    np.testing.assert_allclose(g["size"][3, :2], [0.1, 0.5])
    assert g["pos"][4, 2] == -PARK_DEPTH and np.all(g["size"][4] < 0.01)
    np.testing.assert_allclose(g["rbound"][1:4], [1.3, np.linalg.norm([0.5, 0.4, 1.0]), 0.6])


def test_a_batched_layout_fills_per_world_model_fields() -> None:
    airframes = stack_airframes([crazyflie()] * 3)
    boxes = np.array([[[x, 0.0, 1.0, 0.2, 0.2, 0.2, 0.0]] for x in (1.0, 2.0, 3.0)])
    layout = layout_from_rows(boxes=boxes, box_mask=[[True], [False], [True]])
    assert layout.batch_shape == (3,) and layout.has_geometry and not EMPTY.has_geometry
    params = make_params(airframes, layout)
    box = mujoco.mj_name2id(compile_model(crazyflie(), layout), mujoco.mjtObj.mjOBJ_GEOM, "box0")
    pos = np.asarray(params.model.geom_pos)[:, box]
    np.testing.assert_allclose(pos[:, 0], [1.0, 0.0, 3.0])
    assert pos[1, 2] == -PARK_DEPTH
    assert params_in_axes(params).model.geom_pos == 0


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"cylinders": [[0.0, 0.0, 0.3, 0.0]]}, r"shape \(..., n, 5\)"),
        ({"boxes": [[0, 0, 0, 1, 1, 1, 0]], "box_mask": [True, True]}, "box_mask must have shape"),
        ({"cylinders": [[0.0, 0.0, -0.3, 0.0, 1.0]]}, "cylinder radius and height > 0"),
        ({"boxes": np.zeros((2, 1, 7)), "capsules": np.zeros((3, 1, 7))}, "same world axes"),
    ],
)
def test_bad_rows_are_refused_with_the_reason(kwargs: dict, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        layout_from_rows(**kwargs)


def test_a_layout_for_other_worlds_is_refused() -> None:
    layout = layout_from_rows(boxes=np.ones((2, 1, 7)))
    with pytest.raises(ValueError, match="one airframe per world"):
        make_params(stack_airframes([crazyflie()] * 3), layout)
