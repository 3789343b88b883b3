"""The JAX camera against MuJoCo's ray caster (mj_multiRay, C) on the exported MJCF.

Reference: MuJoCo casts the same pixel rays (origin and direction in the world) against the
exported scene; its distance is in units of the direction, so with unit optical z it is the
z-depth. Tolerance: depth within DEPTH_ATOL (float32 against float64 arithmetic on rays of a few
metres); the same instance. Silhouette rule: a pixel is an edge pixel, and left out, when any of
its 8 neighbours in the JAX frame shows another instance (a ray grazing an edge may fall either
way under rounding). Also: jit equals eager, vmap equals a loop, no recompilation for another
layout of the same capacity.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from jaxfly.world import camera, layouts, mj_render, mjcf, rendering
from jaxfly.world.camera import VLN_MOUNT, mounted_pose

DEPTH_ATOL = 2e-4  # [m]
# Batched and single programs fuse differently; float32 reassociation moves a hit by ~1e-5 m.
REASSOCIATION_ATOL = 1e-4  # [m]
INTR = camera.D435I_COLOUR_640X480.scaled(0.0625)  # 40 x 30 pixels
CFG = rendering.RenderConfig(rgb=True)
RENDER = jax.jit(rendering.render, static_argnums=(2, 3))


def _pose(rng: np.random.Generator):
    yaw = rng.uniform(-0.4, 0.4)
    quat = jnp.asarray([np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)], jnp.float32)
    position = jnp.asarray([rng.uniform(-0.3, 0.8), rng.uniform(-0.5, 0.5), rng.uniform(0.6, 1.8)])
    return mounted_pose(position, quat, VLN_MOUNT)


def _mujoco_frame(layout, pose, intr):
    export = mjcf.scene_mjcf(layout.scene)
    model = mujoco.MjModel.from_xml_string(export.xml)
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    origin, r_wc = (np.asarray(a, np.float64) for a in camera.camera_frame(pose))
    rays = np.asarray(camera.pixel_rays(intr), np.float64).reshape(-1, 3) @ r_wc.T
    geom = np.zeros(len(rays), np.int32)
    dist = np.zeros(len(rays))
    mujoco.mj_multiRay(
        model, data, origin, rays.reshape(-1), None, 1, -1, geom, dist, None, len(rays), 1e6
    )
    depth = np.where(geom >= 0, dist, 0.0).reshape(intr.height, intr.width)
    instance = np.where(geom >= 0, export.geom_instance[np.maximum(geom, 0)], -1)
    return depth, instance.reshape(intr.height, intr.width), (model, data, origin, rays)


def _edges(instance: np.ndarray) -> np.ndarray:
    padded = np.pad(instance, 1, mode="edge")
    edge = np.zeros(instance.shape, bool)
    h, w = instance.shape
    for dv in (-1, 0, 1):
        for du in (-1, 0, 1):
            edge |= padded[1 + dv : 1 + dv + h, 1 + du : 1 + du + w] != instance
    return edge


@pytest.mark.parametrize("name", ["lab", "lab_clutter"])
def test_depth_and_instances_equal_mj_multiray(name):
    rng = np.random.default_rng(7)
    for seed in range(3):
        layout = layouts.generate(name, jax.random.key(seed))
        pose = _pose(rng)
        frame = jax.device_get(RENDER(layout.scene, pose, INTR, CFG))
        depth, instance, _ = _mujoco_frame(layout, pose, INTR)
        interior = ~_edges(np.asarray(frame.instance))
        assert interior.mean() > 0.5
        np.testing.assert_array_equal(np.asarray(frame.instance)[interior], instance[interior])
        np.testing.assert_allclose(
            np.asarray(frame.depth)[interior], depth[interior], atol=DEPTH_ATOL
        )


def test_mj_multiray_distance_is_in_units_of_the_direction():
    layout = layouts.generate("lab", jax.random.key(0))
    pose = _pose(np.random.default_rng(0))
    _, _, (model, data, origin, rays) = _mujoco_frame(layout, pose, INTR)
    for ray in rays[::97]:
        d = mujoco.mj_ray(model, data, origin, ray * 2.0, None, 1, -1, np.zeros(1, np.int32))
        d1 = mujoco.mj_ray(model, data, origin, ray, None, 1, -1, np.zeros(1, np.int32))
        assert d == pytest.approx(0.5 * d1, rel=1e-9)


def test_jit_equals_eager_and_vmap_equals_a_loop():
    batch = layouts.generate("lab", jax.random.key(3), count=2)
    poses = jax.vmap(lambda p: mounted_pose(p, jnp.asarray([1.0, 0, 0, 0]), VLN_MOUNT))(
        jnp.asarray([[0.0, 0.0, 1.2], [0.3, -0.2, 1.0]])
    )
    batched = jax.jit(
        jax.vmap(rendering.render, in_axes=(0, 0, None, None)), static_argnums=(2, 3)
    )(batch.scene, poses, INTR, CFG)
    chunked = jax.jit(rendering.render_batch, static_argnums=(2, 3, 4))(
        batch.scene, poses, INTR, CFG, 1
    )
    np.testing.assert_array_equal(np.asarray(chunked.instance), np.asarray(batched.instance))
    np.testing.assert_allclose(
        np.asarray(chunked.depth), np.asarray(batched.depth), atol=REASSOCIATION_ATOL
    )
    for i in range(2):
        one = jax.tree.map(lambda x, i=i: x[i], (batch.scene, poses))
        jitted = RENDER(*one, INTR, CFG)
        with jax.disable_jit():
            eager = rendering.render(*one, INTR, rendering.RenderConfig(rgb=False))
        np.testing.assert_array_equal(np.asarray(jitted.instance), np.asarray(batched.instance[i]))
        np.testing.assert_allclose(
            np.asarray(jitted.depth), np.asarray(batched.depth[i]), atol=REASSOCIATION_ATOL
        )
        np.testing.assert_allclose(np.asarray(jitted.rgb), np.asarray(batched.rgb[i]), atol=1)
        np.testing.assert_array_equal(np.asarray(eager.instance), np.asarray(jitted.instance))
        np.testing.assert_allclose(
            np.asarray(eager.depth), np.asarray(jitted.depth), atol=REASSOCIATION_ATOL
        )


def test_another_layout_of_the_same_capacity_does_not_recompile():
    pose = _pose(np.random.default_rng(1))
    RENDER(layouts.generate("lab", jax.random.key(10)).scene, pose, INTR, CFG)
    before = RENDER._cache_size()
    RENDER(layouts.generate("lab", jax.random.key(11)).scene, pose, INTR, CFG)
    assert RENDER._cache_size() == before


def test_rgb_shows_each_instance_in_its_own_colour():
    layout = layouts.generate("lab", jax.random.key(2))
    pose = mounted_pose(jnp.asarray([0.0, 0.0, 1.2]), jnp.asarray([1.0, 0, 0, 0]), VLN_MOUNT)
    frame = jax.device_get(RENDER(layout.scene, pose, INTR, CFG))
    colours = np.asarray(layout.scene.instance_colour)
    for inst in np.unique(frame.instance[frame.instance >= 0]):
        pixels = frame.rgb[frame.instance == inst].astype(float) / 255.0
        pixels = pixels[pixels.max(axis=1) >= 40 / 255]  # bright enough that rounding is small
        if not len(pixels):
            continue
        base = colours[inst] / np.maximum(colours[inst].max(), 1e-6)
        shade = pixels / np.maximum(pixels.max(axis=1, keepdims=True), 1e-6)
        # Shading scales the colour; its hue (the channels' ratios) stays.
        np.testing.assert_allclose(shade.mean(axis=0), base, atol=0.08)


def test_mujoco_renderer_sees_what_the_jax_camera_sees():
    layout = layouts.generate("lab", jax.random.key(2))
    intr = camera.D435I_COLOUR_640X480.scaled(0.25)
    pose = mounted_pose(jnp.asarray([0.0, 0.0, 1.2]), jnp.asarray([1.0, 0, 0, 0]), VLN_MOUNT)
    mj_cam = mj_render.MujocoCamera(layout.scene, intr)
    try:
        seen = mj_cam.instances(pose)
        rgb = mj_cam.rgb(pose)
    finally:
        mj_cam.close()
    ours = np.asarray(RENDER(layout.scene, pose, intr, CFG).instance)
    interior = ~_edges(ours)
    # MuJoCo centres the principal point (a 0.6 px shift here), so agreement away from edges.
    assert np.mean(seen[interior] == ours[interior]) > 0.95
    assert rgb.shape == (intr.height, intr.width, 3) and rgb.std() > 5


def test_without_opengl_the_message_says_what_to_install(monkeypatch):
    def no_gl(*args, **kwargs):
        raise RuntimeError("no display")

    monkeypatch.setattr(mj_render.mujoco, "Renderer", no_gl)
    layout = layouts.generate("lab", jax.random.key(2))
    pose = mounted_pose(jnp.asarray([0.0, 0.0, 1.2]), jnp.asarray([1.0, 0, 0, 0]), VLN_MOUNT)
    with pytest.raises(mj_render.GLUnavailable, match="MUJOCO_GL=egl"):
        mj_render.MujocoCamera(layout.scene, INTR)
    with pytest.warns(UserWarning, match="libegl1"):
        image, which = mj_render.vlm_rgb(layout.scene, pose, INTR)
    assert which == "jax" and image.shape == (INTR.height, INTR.width, 3)


def test_a_strided_camera_sees_the_same_rays_as_the_pixels_it_keeps():
    full = camera.D435I_COLOUR_640X480.scaled(0.25)
    sub = full.strided(2, 1)
    assert (sub.width, sub.height) == (len(range(1, 159, 2)), len(range(1, 119, 2)))
    kept = np.asarray(camera.pixel_rays(full, jnp.float32))[1:119:2, 1:159:2]
    np.testing.assert_allclose(np.asarray(camera.pixel_rays(sub, jnp.float32)), kept, atol=1e-6)
    scene = layouts.generate("lab", jax.random.key(0), count=1).scene
    scene = jax.tree.map(lambda x: x[0], scene)
    pose = mounted_pose(jnp.asarray([0.0, 0.0, 1.2]), jnp.asarray([1.0, 0, 0, 0]), VLN_MOUNT)
    # Jitted: op by op, the two image sizes compile every operation of the caster twice.
    render_depth = jax.jit(rendering.render_depth, static_argnums=3)
    whole = render_depth(scene, *camera.camera_frame(pose), full)
    part = render_depth(scene, *camera.camera_frame(pose), sub)
    # float32 rays built two ways: depths agree to 1e-4 (relative).
    np.testing.assert_allclose(np.asarray(part), np.asarray(whole)[1:119:2, 1:159:2], rtol=1e-4)
    with pytest.raises(ValueError, match="no pixel"):
        full.strided(0)
