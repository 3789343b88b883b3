"""The D435i depth model's statistics against the figures it is built from.

References: Intel's D400 tuning white paper's stereo error, RMS ``z**2 * s / (f * B)``: with
f = 424 px (848 wide), B = 50 mm and s = 0.08 px it is 3.8 mm at 1 m and 34 mm at 3 m (NOISE_RTOL
for 9,600 samples); the left invalid band is ``f * B / z`` pixels wide; the occlusion shadow lies
left of a near object and is ``f * B * (1/z_near - 1/z_far)`` pixels wide (+-1 px); a class's
dropout share is its invalid fraction (DROPOUT_ATOL for 2,400 independent blocks).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxfly.world import camera, depth_model
from jaxfly.world.rooms import Upright, cylinder_room
from jaxfly.world.scene import CLASSES, class_id

INTR = camera.D435I_COLOUR_640X480.scaled(0.25)  # 160 x 120, f = 153.5 px
POSE = camera.make_camera_pose((0.0, 0.0, 1.0))  # forward camera, 1 m up, level
PITCHED = camera.mounted_pose(
    jnp.asarray([0.0, 0.0, 1.0]), jnp.asarray([1.0, 0, 0, 0]), camera.VLN_MOUNT
)
NOISE_RTOL = 0.06
DROPOUT_ATOL = 0.04
OFF = dataclasses.replace(depth_model.IDEAL)
SENSE = jax.jit(depth_model.sensed_frame, static_argnums=(3, 4, 5))


def _wall(distance: float):
    return cylinder_room([], wall_x=distance)


@pytest.mark.parametrize(("z", "rms_m"), [(1.0, 0.0038), (3.0, 0.034)])
def test_range_noise_grows_with_the_square_of_distance(z, rms_m):
    model = dataclasses.replace(OFF, noise=True, depth_focal_px=424.0)
    frame, depth = SENSE(jax.random.key(0), _wall(z), POSE, INTR, model, False)
    on_wall = np.asarray(frame.instance) == 1
    err = (np.asarray(depth) - np.asarray(frame.depth))[on_wall]
    assert on_wall.sum() > 5000
    assert np.std(err) == pytest.approx(rms_m, rel=NOISE_RTOL)
    assert abs(np.mean(err)) < 3 * rms_m / np.sqrt(on_wall.sum())


def test_left_band_is_focal_times_baseline_over_depth_wide():
    z = 1.0
    model = dataclasses.replace(OFF, left_band=True)
    frame, depth = SENSE(jax.random.key(0), _wall(z), POSE, INTR, model, False)
    rows = np.asarray(frame.instance)[:, 0] == 1  # rows that see the wall at the left edge
    band = INTR.focal * model.baseline_m / np.asarray(frame.depth)[rows, 0]
    cols = np.arange(INTR.width)
    depth = np.asarray(depth)[rows]
    np.testing.assert_array_equal(depth == 0, cols[None, :] < band[:, None])
    assert np.all(depth[:, : int(band.min())] == 0) and np.all(
        depth[:, int(np.ceil(band.max())) :] > 0
    )


def test_occlusion_shadow_lies_left_of_a_near_object_and_has_the_stereo_width():
    z_near, z_far = 1.2, 3.0
    scene = cylinder_room([Upright(z_near, 0.0, 0.05, 2.0, "pole", (0.5, 0.5, 0.5))], wall_x=z_far)
    model = dataclasses.replace(OFF, shadows=True)
    frame, depth = SENSE(jax.random.key(0), scene, POSE, INTR, model, False)
    row = INTR.height // 2
    inst = np.asarray(frame.instance)[row]
    pole = np.nonzero(inst == 2)[0]
    invalid = np.nonzero(np.asarray(depth)[row] == 0)[0]
    width = INTR.focal * model.baseline_m * (1.0 / (z_near - 0.05) - 1.0 / z_far)
    assert len(invalid) > 0 and invalid.max() < pole.min()  # all of it left of the pole
    assert abs(len(invalid) - width) <= 1.5
    assert np.all(inst[invalid] == 1)  # on the wall behind


def test_dropout_share_is_the_class_invalid_fraction():
    shares = [0.0] * len(CLASSES)
    shares[class_id("wall")] = 0.4
    model = dataclasses.replace(OFF, dropout=tuple(shares))
    frame, depth = SENSE(jax.random.key(3), _wall(2.5), PITCHED, INTR, model, False)
    inst = np.asarray(frame.instance)
    assert (inst == 0).sum() > 1000 and (inst == 1).sum() > 1000
    invalid = np.asarray(depth) == 0
    assert invalid[inst == 1].mean() == pytest.approx(0.4, abs=DROPOUT_ATOL)
    assert invalid[inst == 0].mean() == 0.0  # the floor's share is 0


def test_range_limits_and_seeding():
    model = dataclasses.replace(depth_model.DepthModel(), max_range_m=2.5)
    scene = _wall(3.0)
    f1, d1 = SENSE(jax.random.key(5), scene, PITCHED, INTR, model, False)
    _, d2 = SENSE(jax.random.key(5), scene, PITCHED, INTR, model, False)
    _, d3 = SENSE(jax.random.key(6), scene, PITCHED, INTR, model, False)
    np.testing.assert_array_equal(np.asarray(d1), np.asarray(d2))
    assert np.any(np.asarray(d1) != np.asarray(d3))
    assert np.all(np.asarray(d1)[np.asarray(f1.depth) > 2.6] == 0)
    assert np.asarray(d1).max() <= 2.5


def test_bad_model_values_are_refused():
    with pytest.raises(ValueError, match="dropout"):
        depth_model.DepthModel(dropout=(0.1, 0.2))
    with pytest.raises(ValueError, match="min_z_m"):
        depth_model.DepthModel(min_z_m=5.0, max_range_m=3.0)
