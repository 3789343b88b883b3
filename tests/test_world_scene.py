"""The semantic scene: signed distance against brute-force sampling, generators, bad input.

Reference for the signed distance: dense samples of each primitive's surface (numpy), whose
nearest sample bounds the true distance from above by at most the sampling step; the sign from an
independent inside test. Generators: jit equals eager, vmap equals a loop, referents in view.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxfly.world import camera, geometry, layouts
from jaxfly.world.mjcf import dynamics_geometry
from jaxfly.world.scene import REFERENTS, class_id, make_scene

STEP = 0.01  # surface sampling step [m]


def _cylinder_surface(x, y, r, z0, z1):
    a = np.arange(0.0, 2 * np.pi, STEP / r)
    z = np.arange(z0, z1 + 1e-9, STEP)
    side = np.stack(np.meshgrid(a, z), -1).reshape(-1, 2)
    pts = [np.stack([x + r * np.cos(side[:, 0]), y + r * np.sin(side[:, 0]), side[:, 1]], 1)]
    rr, aa = np.meshgrid(np.arange(0.0, r, STEP), a)
    for zc in (z0, z1):
        pts.append(
            np.stack(
                [
                    x + rr.ravel() * np.cos(aa.ravel()),
                    y + rr.ravel() * np.sin(aa.ravel()),
                    np.full(rr.size, zc),
                ],
                1,
            )
        )
    return np.concatenate(pts)


def _box_surface(cx, cy, cz, hx, hy, hz, yaw):
    pts = []
    half = (hx, hy, hz)
    for axis in range(3):
        others = [i for i in range(3) if i != axis]
        u = np.arange(-half[others[0]], half[others[0]] + 1e-9, STEP)
        v = np.arange(-half[others[1]], half[others[1]] + 1e-9, STEP)
        uu, vv = (g.ravel() for g in np.meshgrid(u, v))
        for sign in (-1.0, 1.0):
            p = np.zeros((uu.size, 3))
            p[:, axis], p[:, others[0]], p[:, others[1]] = sign * half[axis], uu, vv
            pts.append(p)
    local = np.concatenate(pts)
    c, s = np.cos(yaw), np.sin(yaw)
    world = np.stack(
        [c * local[:, 0] - s * local[:, 1], s * local[:, 0] + c * local[:, 1], local[:, 2]], 1
    )
    return world + [cx, cy, cz]


def _capsule_surface(x0, y0, z0, x1, y1, z1, r):
    a, b = np.asarray([x0, y0, z0]), np.asarray([x1, y1, z1])
    dirs = np.random.default_rng(0).normal(size=(int(4 * np.pi * r * r / STEP**2) * 4, 3))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    s = np.linspace(0.0, 1.0, max(int(np.linalg.norm(b - a) / STEP), 2))
    axis_pts = a + s[:, None] * (b - a)
    cloud = (axis_pts[:, None, :] + r * dirs[None, ::8, :]).reshape(-1, 3)
    return np.concatenate([cloud, a + r * dirs, b + r * dirs])


def _inside(p, cyl, box, cap):
    x, y, r, z0, z1 = cyl
    in_cyl = (np.hypot(p[:, 0] - x, p[:, 1] - y) < r) & (p[:, 2] > z0) & (p[:, 2] < z1)
    cx, cy, cz, hx, hy, hz, yaw = box
    c, s = np.cos(yaw), np.sin(yaw)
    dx, dy = p[:, 0] - cx, p[:, 1] - cy
    lx, ly = c * dx + s * dy, -s * dx + c * dy
    in_box = (np.abs(lx) < hx) & (np.abs(ly) < hy) & (np.abs(p[:, 2] - cz) < hz)
    a, b = np.asarray(cap[:3]), np.asarray(cap[3:6])
    t = np.clip((p - a) @ (b - a) / ((b - a) @ (b - a)), 0, 1)
    in_cap = np.linalg.norm(p - (a + t[:, None] * (b - a)), axis=1) < cap[6]
    return in_cyl | in_box | in_cap


def test_signed_distance_matches_brute_force_sampling():
    cyl = [0.5, 0.2, 0.3, 0.0, 0.8]
    box = [-0.4, -0.3, 0.5, 0.25, 0.1, 0.5, 0.6]
    cap = [0.2, -0.6, 0.1, 0.5, -0.2, 1.1, 0.06]
    scene = make_scene([cyl], [box], [cap])
    cloud = np.concatenate([_cylinder_surface(*cyl), _box_surface(*box), _capsule_surface(*cap)])
    queries = np.random.default_rng(1).uniform([-1.2, -1.2, -0.3], [1.3, 1.0, 1.5], (400, 3))
    sdf = np.asarray(jax.jit(geometry.distances)(scene, jnp.asarray(queries)))
    nearest = np.min(np.linalg.norm(queries[:, None, :] - cloud[None, ::3, :], axis=2), axis=1)
    # |sdf| <= distance to the nearest sample <= |sdf| + sampling slack
    assert np.all(np.abs(sdf) <= nearest + 1e-4)
    assert np.all(nearest <= np.abs(sdf) + 3 * STEP)
    np.testing.assert_array_equal(sdf < 0, _inside(queries, cyl, box, cap))


def test_collision_predicate_is_the_body_sphere_against_the_scene():
    scene = make_scene([[0.0, 0.0, 0.2, 0.0, 1.0]])
    assert bool(geometry.collides(scene, jnp.asarray([0.3, 0.0, 0.5]), 0.15))
    assert not bool(geometry.collides(scene, jnp.asarray([0.4, 0.0, 0.5]), 0.15))


def _support_reference(p, radius, cyl, box, cap):
    """Highest top under a densely sampled disc (numpy; primitives as vertical prisms)."""
    g = np.arange(-radius, radius + 1e-9, STEP / 2)
    xx, yy = (a.ravel() for a in np.meshgrid(g, g))
    keep = np.hypot(xx, yy) <= radius
    disc = np.stack([p[0] + xx[keep], p[1] + yy[keep]], 1)
    x, y, r, _, z1 = cyl
    cx, cy, cz, hx, hy, hz, yaw = box
    c, s = np.cos(yaw), np.sin(yaw)
    lx = c * (disc[:, 0] - cx) + s * (disc[:, 1] - cy)
    ly = -s * (disc[:, 0] - cx) + c * (disc[:, 1] - cy)
    a, b = np.asarray(cap[:2]), np.asarray(cap[3:5])
    t = np.clip((disc - a) @ (b - a) / ((b - a) @ (b - a)), 0, 1)
    under = {
        z1: np.any(np.hypot(disc[:, 0] - x, disc[:, 1] - y) <= r),
        cz + hz: np.any((np.abs(lx) <= hx) & (np.abs(ly) <= hy)),
        max(cap[2], cap[5]) + cap[6]: np.any(
            np.linalg.norm(disc - (a + t[:, None] * (b - a)), axis=1) <= cap[6]
        ),
    }
    tops = [top for top, hit in under.items() if hit and top <= p[2]]
    return max(tops, default=-geometry.FAR)


def test_support_height_is_the_highest_top_under_the_body_disc():
    cyl = [0.5, 0.2, 0.3, 0.0, 0.55]
    box = [-0.4, -0.3, 0.35, 0.25, 0.1, 0.35, 0.6]
    cap = [0.2, -0.6, 0.1, 0.5, -0.2, 0.8, 0.03]
    scene = make_scene([cyl], [box], [cap])
    radius = 0.1
    queries = np.random.default_rng(2).uniform([-1.0, -1.0, 0.2], [1.1, 0.8, 1.2], (300, 3))
    got = np.asarray(
        jax.jit(jax.vmap(geometry.support_height, (None, 0, None)))(
            scene, jnp.asarray(queries, jnp.float32), radius
        )
    )
    # The sampled disc finds a footprint within STEP of its edge: bracket the exact radius.
    for p, h in zip(queries, got, strict=True):
        assert _support_reference(p, radius - STEP, cyl, box, cap) <= h + 1e-6
        assert h <= _support_reference(p, radius + STEP, cyl, box, cap) + 1e-6
    assert np.sum(got > -geometry.FAR) > 30  # many queries are above something
    # Above the cylinder's rim edge (0.05 m outside it) a body of 0.1 m rests on the rim.
    rim = jnp.asarray([0.5 + 0.35, 0.2, 1.0])
    assert float(geometry.support_height(scene, rim, radius)) == pytest.approx(0.55)
    assert float(geometry.support_height(scene, rim, 0.04)) == -geometry.FAR
    assert float(geometry.support_height(scene, rim.at[2].set(0.5), radius)) == -geometry.FAR


@pytest.fixture(scope="module")
def lab_batch():
    """Eight lab layouts from one vmapped, jitted generator, and their keys."""
    keys = jax.random.split(jax.random.key(4), 8)
    return keys, jax.jit(jax.vmap(layouts.lab))(keys)


def test_generator_jit_equals_eager_and_vmap_equals_a_loop(lab_batch):
    keys, batched = lab_batch
    single = jax.jit(layouts.lab)
    for i in (0, 5):
        for a, b in zip(jax.tree.leaves(single(keys[i])), jax.tree.leaves(batched), strict=True):
            np.testing.assert_allclose(np.asarray(a), np.asarray(b)[i], atol=1e-6)
    with jax.disable_jit():
        eager = layouts.lab(keys[0])
    for a, b in zip(jax.tree.leaves(eager), jax.tree.leaves(batched), strict=True):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b)[0], atol=1e-5)


def test_lab_referents_are_within_view_of_the_takeoff_pose_and_apart(lab_batch):
    _, batch = lab_batch
    n = batch.takeoff.shape[0]
    half_fov = 0.5 * np.radians(camera.D435I_COLOUR_640X480.hfov_deg)
    scene = jax.device_get(batch.scene)
    classes = np.asarray(scene.instance_class)[np.arange(n)[:, None], scene.cylinder_instance]
    centres = []
    for name in REFERENTS:
        of = classes == class_id(name)
        xy = np.stack([np.where(of, scene.cylinders[..., k], np.nan) for k in (0, 1)], -1)
        centre = np.nanmean(xy, axis=1)
        bearing = np.arctan2(centre[:, 1], centre[:, 0])
        assert np.all(np.abs(bearing) < half_fov), name
        centres.append(centre)
    for i in range(3):
        for j in range(i + 1, 3):
            assert np.min(np.linalg.norm(centres[i] - centres[j], axis=1)) > 0.3
    assert np.all(np.asarray(batch.referent_instance) >= 0)


def test_absent_referent_is_masked_and_reported():
    spec = layouts.LabSpec(present=(True, True, False))
    layout = jax.jit(lambda k: layouts.lab(k, spec))(jax.random.key(0))
    assert int(layout.referent_instance[2]) == -1
    cls = np.asarray(layout.scene.instance_class)[np.asarray(layout.scene.instance_mask)]
    assert class_id("fire extinguisher") not in cls
    assert class_id("trash bin") in cls


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        ({"cylinders": [[0, 0, 0.3, 0, 1]] * 3, "capacity": (2, 1)}, "cylinders"),
        ({"cylinders": [[0, 0, 0.0, 0, 1]]}, "cylinders radius"),
        ({"boxes": [[0, 0, 0, 0.1, 0.0, 0.1, 0]]}, "boxes half extents"),
        ({"capsules": [[0, 0, 0, 0, 0, 1, -0.1]]}, "capsules radius"),
        ({"cylinders": [[0, 0, np.nan, 0, 1]]}, "cylinders"),
        ({"boxes": [[0, 0, 0, 1, 1]]}, "boxes"),
    ],
)
def test_bad_scene_input_names_the_field(kwargs, field):
    with pytest.raises(ValueError, match=field):
        make_scene(**kwargs)


def test_unknown_names_list_the_choices():
    with pytest.raises(ValueError, match="known classes: floor"):
        class_id("sofa")
    with pytest.raises(ValueError, match="choose from lab, lab_clutter, forest"):
        layouts.generator("kitchen")
    with pytest.raises(ValueError, match="pose position is not finite"):
        camera.check_pose(camera.make_camera_pose(position=(0.0, np.nan, 1.0)))
    with pytest.raises(ValueError, match="aspect ratio"):
        camera.D435I_COLOUR_640X480.resized(424, 240)


def test_a_batch_of_layouts_is_the_mjx_backends_per_world_geometry(lab_batch):
    _, batch = lab_batch
    geometry_ = dynamics_geometry(batch.scene)
    assert geometry_.batch_shape == (batch.takeoff.shape[0],)
    np.testing.assert_array_equal(geometry_.box_mask, np.asarray(batch.scene.box_mask))
    np.testing.assert_allclose(geometry_.cylinders, np.asarray(batch.scene.cylinders))
