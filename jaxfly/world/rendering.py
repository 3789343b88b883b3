"""The camera in JAX: depth, instance ids and RGB of a scene from a pose (jit and vmap).

``render(scene, pose, intrinsics)`` casts one ray per pixel centre against every primitive and
keeps the first hit: z-depth in metres (0 where nothing is hit, the RealSense z16 meaning), the
instance id (-1 where nothing is hit), an RGB (the instance's colour with Lambert and distance
shading: enough for logs, figures and a VLM's eye) and, when asked for, the stereo occlusion shadow
(pixels the D435i's right imager cannot see, so the depth model can drop them). Everything is pure
JAX with fixed shapes: ``vmap`` over cameras and layouts, one compile per image size.
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from jaxfly.world import geometry, ray_fan
from jaxfly.world.camera import CameraPose, Intrinsics, camera_frame, check_pose, pixel_rays
from jaxfly.world.scene import Scene

D435_BASELINE_M = 0.050  # stereo baseline of the D435/D435i (left imager to right imager)


@dataclasses.dataclass(frozen=True)
class RenderConfig:
    """What a frame holds (static: each choice is its own compiled program).

    Attributes:
        rgb: Shade an RGB image.
        stereo_shadow: Cast a second ray per pixel from the right imager and mark the pixels it
            cannot see (the D435i's occlusion shadow; doubles the cost).
        baseline_m: Stereo baseline; the right imager sits at +x (optical) of the camera.
        light_dir: Direction towards the light (world), for Lambert shading.
        ambient: Share of the colour lit by ambient light.
        fade_m: Distance over which shading fades by half (depth cue in the RGB).
    """

    rgb: bool = True
    stereo_shadow: bool = False
    baseline_m: float = D435_BASELINE_M
    light_dir: tuple[float, float, float] = (-0.35, 0.25, 0.9)
    ambient: float = 0.35
    fade_m: float = 12.0


@struct.dataclass
class Frame:
    """One rendered frame.

    Attributes:
        depth: (H, W) z-depth [m], 0 where nothing is hit.
        instance: (H, W) int32 instance id, -1 where nothing is hit.
        rgb: (H, W, 3) uint8 (zeros when not rendered).
        shadow: (H, W) bool, True where the right imager cannot see the hit point.
    """

    depth: jax.Array
    instance: jax.Array
    rgb: jax.Array
    shadow: jax.Array


def _shade(
    scene: Scene,
    cfg: RenderConfig,
    point: jax.Array,
    which: jax.Array,
    inst: jax.Array,
    t: jax.Array,
    view: jax.Array,
) -> jax.Array:
    """RGB in [0, 1] of one hit (black for a miss)."""
    n = geometry.normal_at(scene, point, which)
    n = jnp.where(jnp.dot(n, view) > 0.0, -n, n)  # the face towards the camera
    light = jnp.asarray(cfg.light_dir, point.dtype)
    light = light / jnp.linalg.norm(light)
    lambert = cfg.ambient + (1.0 - cfg.ambient) * jnp.maximum(jnp.dot(n, light), 0.0)
    fade = cfg.fade_m / (cfg.fade_m + t * jnp.linalg.norm(view))
    colour = scene.instance_colour[jnp.maximum(inst, 0)] * lambert * (0.5 + 0.5 * fade)
    return jnp.where(inst >= 0, jnp.clip(colour, 0.0, 1.0), 0.0)


def cast_pixels(
    scene: Scene,
    origin: jax.Array,
    r_world_optical: jax.Array,
    intrinsics: Intrinsics,
    cfg: RenderConfig,
) -> Frame:
    """Renders from a camera origin (3,) and rotation optical -> world (3, 3)."""
    rays = pixel_rays(intrinsics, origin.dtype).reshape(-1, 3) @ r_world_optical.T
    # All rays at once, rays on the minor axis (:mod:`jaxfly.world.ray_fan`): several times faster
    # on a CPU than the one-ray functions vmapped, whose minor axis is the primitives.
    t, which, inst = ray_fan.fan_first_hits(scene, origin, rays.T)
    hit = jnp.isfinite(t)
    t_safe = jnp.where(hit, t, 0.0)
    point = origin + t_safe[:, None] * rays
    if cfg.rgb:
        shade = functools.partial(_shade, scene, cfg)
        rgb = jax.vmap(shade)(point, which, inst, t_safe, rays)
    else:
        rgb = jnp.zeros(rays.shape, rays.dtype)
    if cfg.stereo_shadow:
        right = origin + cfg.baseline_m * r_world_optical[:, 0]
        # A hit point is seen by the right imager iff nothing lies on the segment to it.
        t_block = ray_fan.fan_nearest(scene, right, (point - right).T)
        shadow = hit & (t_block < 1.0 - 1e-4)
    else:
        shadow = jnp.zeros(t.shape, bool)
    depth = jnp.where(hit, t, 0.0)
    h, w = intrinsics.height, intrinsics.width
    return Frame(
        depth=depth.reshape(h, w),
        instance=inst.reshape(h, w).astype(jnp.int32),
        rgb=jnp.round(rgb.reshape(h, w, 3) * 255.0).astype(jnp.uint8),
        shadow=shadow.reshape(h, w),
    )


def render(
    scene: Scene, pose: CameraPose, intrinsics: Intrinsics, cfg: RenderConfig = RenderConfig()
) -> Frame:
    """Renders one frame of ``scene`` seen from ``pose`` (jit with ``intrinsics``/``cfg`` static).

    Args:
        scene: The scene.
        pose: The camera's pose (vehicle pose and mount).
        intrinsics: The pinhole model (sets the image size).
        cfg: What to render.

    Returns:
        The :class:`Frame`.
    """
    origin, r_wc = camera_frame(pose)
    return cast_pixels(scene, origin, r_wc, intrinsics, cfg)


def render_depth(
    scene: Scene, cam_pos: jax.Array, cam_rot: jax.Array, intrinsics: Intrinsics
) -> jax.Array:
    """Z-depth [m] (0 where nothing is hit) from a camera position and optical->world rotation."""
    cfg = RenderConfig(rgb=False)
    return cast_pixels(scene, cam_pos, cam_rot, intrinsics, cfg).depth


_render_jit = jax.jit(render, static_argnums=(2, 3))


def render_numpy(
    scene: Scene, pose: CameraPose, intrinsics: Intrinsics, cfg: RenderConfig = RenderConfig()
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:func:`render`, jitted once per image size, as numpy: (depth, instance, rgb)."""
    frame = jax.device_get(_render_jit(scene, check_pose(pose), intrinsics, cfg))
    return np.asarray(frame.depth), np.asarray(frame.instance), np.asarray(frame.rgb)


def render_batch(
    scenes: Scene,
    poses: CameraPose,
    intrinsics: Intrinsics,
    cfg: RenderConfig = RenderConfig(),
    chunk: int | None = None,
) -> Frame:
    """:func:`render` for a batch of cameras (leading axis), ``chunk`` cameras at a time.

    Without ``chunk`` the whole batch is one vectorised program; with it the batch runs as a
    sequential map over chunks of that many cameras (``lax.map``), which bounds the memory of the
    per-primitive hit parameters to one chunk's (large batches on a GPU).
    """

    def one(x: tuple[Scene, CameraPose]) -> Frame:
        return render(x[0], x[1], intrinsics, cfg)

    return jax.lax.map(one, (scenes, poses), batch_size=chunk)
