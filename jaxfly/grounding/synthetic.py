"""Synthetic RGB-D frames with RealSense D435i-like depth defects, for tests and the ablation.

A scene is a floor (z = 0), a back wall (x = wall_x) and upright cylinders (the referent first),
all in the world ENU frame. Frames are ray cast in numpy with the same pinhole model and camera
pose conventions as the back-projection, returning planar depth (the RealSense z16 meaning), a
segmentation of the referent and a flat-shaded RGB image.

``d435_defects`` then removes depth the way a D435i loses it:

* *occlusion shadows*: the left imager is the depth reference, so background just left of a
  foreground edge is seen by one imager only and reads 0; the shadow is
  ``fx * baseline * (1/z_near - 1/z_far)`` pixels wide (Intel's stereo depth white paper);
* *the left invalid band*: the leftmost ``fx * baseline / z`` columns have no stereo match;
* *low-texture or reflective patches*: random blobs of invalid depth (scene choice: how many and
  how large are parameters, not sensor specs);
* *speckle*: isolated dropouts at a given rate (scene choice);
* *range noise*: zero-mean Gaussian with RMS ``noise_coeff * z**2`` (stereo error grows with the
  square of the distance; 0.01 gives Intel's "< 2 % at 2 m");
* *range limit*: readings beyond ``max_range_m`` (10 m) are 0.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from jaxfly.grounding.camera import CameraPose, Intrinsics

D435_BASELINE_M = 0.050  # stereo baseline of the D435/D435i


@dataclasses.dataclass(frozen=True)
class Cylinder:
    """An upright cylinder standing on the floor (a trash bin, a chair's bulk, a extinguisher)."""

    x: float
    y: float
    radius: float
    height: float
    colour: tuple[int, int, int] = (40, 140, 60)


@dataclasses.dataclass(frozen=True)
class Scene:
    """Floor, back wall and cylinders; ``objects[0]`` is the referent."""

    objects: tuple[Cylinder, ...]
    wall_x: float = 4.5


@dataclasses.dataclass(frozen=True)
class D435Defects:
    """How much depth the synthetic D435i loses (see the module docstring for each term)."""

    baseline_m: float = D435_BASELINE_M
    noise_coeff: float = 0.01
    max_range_m: float = 10.0
    patches_per_frame: float = 3.0
    patch_radius_px: tuple[float, float] = (6.0, 30.0)
    speckle_rate: float = 0.02
    occlusion_shadows: bool = True
    left_band: bool = True


def _rays_world(
    intrinsics: Intrinsics, pose: CameraPose, width: int, height: int
) -> tuple[np.ndarray, np.ndarray]:
    """Camera origin and per-pixel ray directions in the world (camera z component = 1)."""
    fx, fy, cx, cy = (
        float(intrinsics.fx),
        float(intrinsics.fy),
        float(intrinsics.cx),
        float(intrinsics.cy),
    )
    u, v = np.meshgrid(np.arange(width), np.arange(height))
    rays_cam = np.stack([(u - cx) / fx, (v - cy) / fy, np.ones_like(u, dtype=float)], axis=-1)
    q = np.asarray(pose.quaternion, dtype=np.float64)
    w, x, y, z = q / np.linalg.norm(q)
    r_wb = np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )
    r_wc = r_wb @ np.asarray(pose.cam_rotation, dtype=np.float64)
    origin = r_wb @ np.asarray(pose.cam_translation, np.float64) + np.asarray(pose.position)
    return origin, rays_cam @ r_wc.T


def _hit_cylinder(origin: np.ndarray, rays: np.ndarray, c: Cylinder) -> np.ndarray:
    """Ray parameter of the first hit on the cylinder's side or top (inf where missed)."""
    ox, oy = origin[0] - c.x, origin[1] - c.y
    dx, dy, dz = rays[..., 0], rays[..., 1], rays[..., 2]
    a = dx * dx + dy * dy
    b = 2 * (ox * dx + oy * dy)
    disc = b * b - 4 * a * (ox * ox + oy * oy - c.radius**2)
    with np.errstate(invalid="ignore", divide="ignore"):
        s_side = (-b - np.sqrt(disc)) / (2 * a)
        z_side = origin[2] + s_side * dz
        side = np.where(
            (disc >= 0) & (s_side > 0) & (z_side >= 0) & (z_side <= c.height), s_side, np.inf
        )
        s_top = (c.height - origin[2]) / dz
        top_xy = (ox + s_top * dx) ** 2 + (oy + s_top * dy) ** 2
        top = np.where((s_top > 0) & (top_xy <= c.radius**2), s_top, np.inf)
    return np.minimum(side, top)


def render(
    scene: Scene, intrinsics: Intrinsics, pose: CameraPose, width: int, height: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Ray casts one frame.

    Returns:
        (depth (H, W) float32 planar depth [m] (inf where nothing is hit),
         label (H, W) int: -2 floor/sky, -1 wall, i for ``scene.objects[i]``,
         rgb (H, W, 3) uint8).
    """
    origin, rays = _rays_world(intrinsics, pose, width, height)
    with np.errstate(invalid="ignore", divide="ignore"):
        floor = np.where(rays[..., 2] < 0, -origin[2] / rays[..., 2], np.inf)
        wall = np.where(rays[..., 0] > 0, (scene.wall_x - origin[0]) / rays[..., 0], np.inf)
    hits = [floor, np.where(wall > 0, wall, np.inf)]
    hits += [_hit_cylinder(origin, rays, c) for c in scene.objects]
    stack = np.stack(hits)
    first = np.argmin(stack, axis=0)
    depth = np.take_along_axis(stack, first[None], axis=0)[0]
    label = first - 2
    palette = np.array([(120, 120, 120), (200, 190, 160)] + [c.colour for c in scene.objects])
    shade = np.clip(1.2 - 0.1 * np.nan_to_num(depth, posinf=10.0), 0.4, 1.0)[..., None]
    rgb = (palette[first] * shade).astype(np.uint8)
    return depth.astype(np.float32), label, rgb


def d435_defects(
    rng: np.random.Generator, depth: np.ndarray, fx: float, defects: D435Defects = D435Defects()
) -> np.ndarray:
    """Applies the D435i's depth defects; returns metres with 0 = no data (the z16 convention)."""
    z = np.where(np.isfinite(depth), depth, 0.0).astype(np.float64)
    height, width = z.shape
    out = z + rng.normal(size=z.shape) * defects.noise_coeff * z**2
    if defects.occlusion_shadows:
        out[_occlusion_shadows(z, fx, defects.baseline_m)] = 0.0
    if defects.left_band:
        cols = np.arange(width)[None, :]
        with np.errstate(divide="ignore"):
            out[(z > 0) & (cols < fx * defects.baseline_m / np.maximum(z, 1e-3))] = 0.0
    v, u = np.mgrid[0:height, 0:width]
    for _ in range(rng.poisson(defects.patches_per_frame)):
        cu, cv = rng.uniform(0, width), rng.uniform(0, height)
        ru, rv = rng.uniform(*defects.patch_radius_px, size=2)
        out[((u - cu) / ru) ** 2 + ((v - cv) / rv) ** 2 <= 1.0] = 0.0
    out[rng.random(z.shape) < defects.speckle_rate] = 0.0
    out[(out > defects.max_range_m) | (out < 0)] = 0.0
    return out.astype(np.float32)


def _occlusion_shadows(z: np.ndarray, fx: float, baseline_m: float) -> np.ndarray:
    """Mask of background pixels just left of each near-to-far depth edge seen from the right."""
    mask = np.zeros(z.shape, dtype=bool)
    near, far = z[:, 1:], z[:, :-1]  # pixel u (near) and its left neighbour u-1 (far)
    rows, cols = np.nonzero((near > 0) & (far > near * 1.05))
    for r, c in zip(rows, cols + 1, strict=True):
        width = int(round(fx * baseline_m * (1.0 / z[r, c] - 1.0 / z[r, c - 1])))
        mask[r, max(0, c - width) : c] = True
    return mask


def referent_centroid(label: np.ndarray) -> tuple[float, float] | None:
    """Pixel (u, v) centroid of the referent (label 0), or None when it is not in view."""
    v, u = np.nonzero(label == 0)
    return (float(u.mean()), float(v.mean())) if u.size else None
