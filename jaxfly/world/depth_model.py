"""The D435i depth model: how a stereo depth camera loses and corrupts ideal depth (JAX, seeded).

Each effect is switchable and vectorised (jit and vmap over frames, one key per frame):

* *valid range*: readings closer than the minimum Z or beyond the maximum range read 0;
* *range noise*: zero-mean Gaussian with RMS ``z**2 * subpixel / (depth_focal * baseline)``, the
  stereo error of one disparity step (Intel's D400 tuning white paper; with f = 424 px, B = 50 mm
  and 0.08 px it is 3.8 mm at 1 m and 34 mm at 3 m);
* *the left invalid band*: the left imager is the depth reference, so the leftmost
  ``focal * baseline / z`` columns have no match in the right imager and read 0;
* *occlusion shadows*: pixels the right imager cannot see (cast by the renderer with
  ``RenderConfig(stereo_shadow=True)``) read 0; they fall just left of near objects;
* *low-texture dropout*: per class, a share of the surface reads 0, in blocks of
  ``dropout_block_px`` (featureless, dark or specular surfaces drop out in patches, not pixels);
* *invalid patches*: a Poisson number of elliptic holes (glare, IR-absorbing materials);
* *speckle*: isolated dropouts at a given rate.

Values and their sources are in docs/world.md. The rates of the last three are scene choices, not
datasheet figures.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from jaxfly.world.camera import CameraPose, Intrinsics, check_pose
from jaxfly.world.rendering import D435_BASELINE_M, Frame, RenderConfig, render
from jaxfly.world.scene import CLASSES, Scene

# Share of a class's surface that reads 0 (low texture, dark or specular; a scene choice, see
# docs/world.md): painted walls and floors are featureless but the IR projector textures them
# indoors; the red glossy extinguisher and the black tripods drop out most.
DEFAULT_DROPOUT: dict[str, float] = {
    "floor": 0.10,
    "wall": 0.15,
    "ceiling": 0.30,
    "trash bin": 0.25,
    "chair": 0.30,
    "fire extinguisher": 0.45,
    "table": 0.20,
    "tool case": 0.35,
    "tripod": 0.50,
    "panel": 0.30,
    "pole": 0.05,
    "obstacle": 0.05,
}


@dataclasses.dataclass(frozen=True)
class DepthModel:
    """The D435i's depth defects (static configuration; each effect can be switched off).

    Attributes:
        min_z_m: Closest measurable depth [m] (MinZ at 640x480).
        max_range_m: Farthest reported depth [m].
        depth_focal_px: Focal length of the depth imagers in the mode the noise refers to [px].
        baseline_m: Stereo baseline [m].
        subpixel_px: RMS disparity error [px].
        noise: Add range noise.
        left_band: Drop the left invalid band.
        shadows: Drop the occlusion shadow (needs ``Frame.shadow`` from the renderer).
        dropout: Per-class dropout share, in :data:`CLASSES` order (``None``: no dropout).
        dropout_block_px: Edge of a dropout block [px] at 640 wide (scaled with the image).
        patches_per_frame: Mean number of invalid elliptic patches.
        max_patches: Patches drawn at most per frame (fixed shape).
        patch_radius_px: Patch semi-axes range [px] at 640 wide.
        speckle_rate: Share of pixels dropped at random.
    """

    min_z_m: float = 0.28
    max_range_m: float = 10.0
    depth_focal_px: float = 382.6
    baseline_m: float = D435_BASELINE_M
    subpixel_px: float = 0.08
    noise: bool = True
    left_band: bool = True
    shadows: bool = True
    dropout: tuple[float, ...] | None = tuple(DEFAULT_DROPOUT[c] for c in CLASSES)
    dropout_block_px: int = 6
    patches_per_frame: float = 1.5
    max_patches: int = 6
    patch_radius_px: tuple[float, float] = (6.0, 30.0)
    speckle_rate: float = 0.01

    def __post_init__(self) -> None:
        if self.dropout is not None and len(self.dropout) != len(CLASSES):
            raise ValueError(
                f"dropout needs one share per class ({len(CLASSES)}), got {len(self.dropout)}"
            )
        if self.dropout is not None and not all(0.0 <= p <= 1.0 for p in self.dropout):
            raise ValueError(f"dropout shares must be in [0, 1], got {self.dropout}")
        if not 0.0 <= self.min_z_m < self.max_range_m:
            raise ValueError(
                f"need 0 <= min_z_m < max_range_m, got {self.min_z_m}, {self.max_range_m}"
            )


IDEAL = DepthModel(
    noise=False,
    left_band=False,
    shadows=False,
    dropout=None,
    patches_per_frame=0.0,
    speckle_rate=0.0,
)


def noise_rms(model: DepthModel, z: jax.Array) -> jax.Array:
    """RMS range error at depth z [m]."""
    return z * z * model.subpixel_px / (model.depth_focal_px * model.baseline_m)


def _dropout_mask(
    key: jax.Array, model: DepthModel, scene: Scene, instance: jax.Array, scale: float
) -> jax.Array:
    """Low-texture dropout: True where the surface's class drops out (block-correlated)."""
    h, w = instance.shape
    block = max(1, int(round(model.dropout_block_px * scale)))
    coarse = jax.random.uniform(key, (-(-h // block), -(-w // block)))
    field = jnp.repeat(jnp.repeat(coarse, block, axis=0), block, axis=1)[:h, :w]
    shares = jnp.asarray(model.dropout, jnp.float32)
    cls = scene.instance_class[jnp.maximum(instance, 0)]
    return (instance >= 0) & (field < shares[cls])


def _patch_mask(
    key: jax.Array, model: DepthModel, shape: tuple[int, int], scale: float
) -> jax.Array:
    """Union of a Poisson number of random elliptic patches, True inside."""
    h, w = shape
    k_n, k_c, k_r = jax.random.split(key, 3)
    count = jax.random.poisson(k_n, model.patches_per_frame)
    centres = jax.random.uniform(k_c, (model.max_patches, 2)) * jnp.asarray([w, h], jnp.float32)
    lo, hi = model.patch_radius_px
    radii = jax.random.uniform(k_r, (model.max_patches, 2), minval=lo * scale, maxval=hi * scale)
    v, u = jnp.mgrid[0:h, 0:w]
    du = (u[None] - centres[:, 0, None, None]) / radii[:, 0, None, None]
    dv = (v[None] - centres[:, 1, None, None]) / radii[:, 1, None, None]
    live = (jnp.arange(model.max_patches) < count)[:, None, None]
    return jnp.any(live & (du * du + dv * dv <= 1.0), axis=0)


def sense_depth(
    key: jax.Array,
    frame: Frame,
    scene: Scene,
    intrinsics: Intrinsics,
    model: DepthModel = DepthModel(),
) -> jax.Array:
    """The depth the D435i reports for an ideal frame: metres, 0 = no data.

    Args:
        key: PRNG key of this frame.
        frame: The rendered frame (``shadow`` is used when ``model.shadows``).
        scene: The scene it was rendered from (for the instances' classes).
        intrinsics: The image's intrinsics (the left band and patch sizes scale with it).
        model: The defects.

    Returns:
        (H, W) float32 depth [m].
    """
    z = frame.depth
    k_noise, k_drop, k_patch, k_speckle = jax.random.split(key, 4)
    scale = intrinsics.width / 640.0
    out = z
    if model.noise:
        out = out + jax.random.normal(k_noise, z.shape) * noise_rms(model, z)
    invalid = (z <= 0.0) | (out < model.min_z_m) | (out > model.max_range_m)
    if model.left_band:
        cols = jnp.arange(z.shape[1], dtype=jnp.float32)[None, :]
        invalid |= cols < intrinsics.focal * model.baseline_m / jnp.maximum(z, 1e-3)
    if model.shadows:
        invalid |= frame.shadow
    if model.dropout is not None:
        invalid |= _dropout_mask(k_drop, model, scene, frame.instance, scale)
    if model.patches_per_frame > 0.0:
        invalid |= _patch_mask(k_patch, model, z.shape, scale)
    if model.speckle_rate > 0.0:
        invalid |= jax.random.uniform(k_speckle, z.shape) < model.speckle_rate
    return jnp.where(invalid, 0.0, out).astype(jnp.float32)


def sensed_frame(
    key: jax.Array,
    scene: Scene,
    pose: CameraPose,
    intrinsics: Intrinsics,
    model: DepthModel = DepthModel(),
    rgb: bool = True,
) -> tuple[Frame, jax.Array]:
    """Renders a frame (with the stereo shadow the model needs) and the depth the D435i reports."""
    frame = render(scene, pose, intrinsics, RenderConfig(rgb=rgb, stereo_shadow=model.shadows))
    return frame, sense_depth(key, frame, scene, intrinsics, model)


_sensed_jit = jax.jit(sensed_frame, static_argnums=(3, 4, 5))


def sensed_numpy(
    key: jax.Array,
    scene: Scene,
    pose: CameraPose,
    intrinsics: Intrinsics,
    model: DepthModel = DepthModel(),
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:func:`sensed_frame` jitted once per camera, as numpy: (sensed depth, instance, rgb)."""
    frame, depth = jax.device_get(
        _sensed_jit(key, scene, check_pose(pose), intrinsics, model, True)
    )
    return np.asarray(depth), np.asarray(frame.instance), np.asarray(frame.rgb)
