"""From a grid cell and a depth image to a 3D goal in the world frame (paper, eq. 1).

For the selected cell, the median of its *valid* depth readings (> 0, finite, inside the sensor
range) is assigned to the cell's centre pixel (u, v), which is back-projected with the intrinsics::

    p_camera = d * [(u - cx) / fx, (v - cy) / fy, 1]

then carried camera -> body (the extrinsic) -> world (the vehicle pose). The goal altitude is
clamped to a band around the current altitude (or, with ``clamp_altitude=False``, rejected when
outside it). With ``clearance_m > 0`` the goal then backs off towards the camera until it is that
far from every valid reading of the frame (:mod:`jaxfly.grounding.clearance`), or fails. Every
rejection carries a reason code (``REASONS``).

Everything is jittable with fixed shapes: the grid and the image shape are static, the cell index
is traced, so one compiled function serves every cell. A cell is cut out with a fixed-size
``dynamic_slice`` (the largest cell of the grid) and masked to its true extent.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
from flax import struct

from jaxfly.dynamics.state import rotation_matrix
from jaxfly.grounding.cell_window import (
    CellWindow,
    traced_cell_window,
    traced_pixel_window,
    window_shape,
)
from jaxfly.grounding.clearance import back_off
from jaxfly.grounding.grid import GridSpec
from jaxfly.grounding.median import masked_median
from jaxfly.world.camera import (
    D435I_DEPTH_MAX_M,
    D435I_DEPTH_MIN_M,
    CameraPose,
    Intrinsics,
)

# Reason codes (index into REASONS). Kept as integers so they survive jit and vmap.
OK, NO_CELL, NO_VALID_DEPTH, TOO_FEW_VALID_DEPTH, OUTSIDE_ALTITUDE_BAND, BAD_POSE, NO_CLEARANCE = (
    range(7)
)
REASONS = (
    "ok",
    "no cell selected (not visible or invalid reply)",
    "no valid depth in the cell within the sensor range",
    "too few valid depth readings in the cell",
    "goal altitude outside the band around the current altitude",
    "camera pose is not finite or the quaternion is degenerate",
    "no goal clear of the observed surfaces within the standoff",
)


@struct.dataclass
class ProjectionParams:
    """Numbers of the back-projection (traced: changing them does not recompile).

    Attributes:
        depth_min_m: closest trusted depth [m] (D435i: 0.3).
        depth_max_m: farthest trusted depth [m] (D435i ideal range: 3.0).
        altitude_band_m: half-width of the altitude band around the current altitude [m].
        min_valid_fraction: fraction of the cell's pixels that must be valid (0: one is enough,
            the paper's rule).
        clearance_m: least distance of the goal from every valid reading of the frame [m] (0: no
            check, the paper's rule); a goal closer backs off towards the camera.
        max_standoff_m: farthest the goal may back off [m].
        clamp_altitude: static; True clamps the goal into the band (the paper's z-clamp), False
            rejects goals outside it.
    """

    depth_min_m: jnp.ndarray
    depth_max_m: jnp.ndarray
    altitude_band_m: jnp.ndarray
    min_valid_fraction: jnp.ndarray
    clearance_m: jnp.ndarray
    max_standoff_m: jnp.ndarray
    clamp_altitude: bool = struct.field(pytree_node=False, default=True)


def make_projection_params(
    depth_min_m: float = D435I_DEPTH_MIN_M,
    depth_max_m: float = D435I_DEPTH_MAX_M,
    altitude_band_m: float = 0.3,
    min_valid_fraction: float = 0.0,
    clamp_altitude: bool = True,
    clearance_m: float = 0.0,
    max_standoff_m: float = 1.0,
) -> ProjectionParams:
    """ProjectionParams with validation; defaults: the D435i range, a 0.3 m band, no clearance."""
    if not 0.0 <= depth_min_m < depth_max_m:
        raise ValueError(f"need 0 <= depth_min < depth_max, got {depth_min_m}, {depth_max_m}")
    if not altitude_band_m >= 0.0:
        raise ValueError(f"altitude band must be >= 0 m, got {altitude_band_m}")
    if not 0.0 <= min_valid_fraction <= 1.0:
        raise ValueError(f"min_valid_fraction must be in [0, 1], got {min_valid_fraction}")
    if not (clearance_m >= 0.0 and max_standoff_m >= 0.0):
        raise ValueError(
            f"clearance and standoff must be >= 0 m, got {clearance_m}, {max_standoff_m}"
        )
    return ProjectionParams(
        depth_min_m=jnp.float32(depth_min_m),
        depth_max_m=jnp.float32(depth_max_m),
        altitude_band_m=jnp.float32(altitude_band_m),
        min_valid_fraction=jnp.float32(min_valid_fraction),
        clearance_m=jnp.float32(clearance_m),
        max_standoff_m=jnp.float32(max_standoff_m),
        clamp_altitude=bool(clamp_altitude),
    )


@struct.dataclass
class Projection:
    """Result of one back-projection.

    Attributes:
        valid: True when ``goal`` may be used.
        reason: code into ``REASONS`` (``OK`` when valid; the first failed check otherwise).
        goal: (3,) goal in the world frame [m]; NaN unless ``valid``.
        point_camera: (3,) the back-projected point in the camera optical frame [m].
        depth_m: the cell's median valid depth (or the pixel's depth) [m]; NaN if none.
        valid_fraction: fraction of the cell's pixels with valid depth.
        pixel: (2,) the pixel (u, v) that was back-projected.
        altitude_clamped: True when the clamp moved the goal's altitude.
        standoff_m: how far the clearance check moved the goal towards the camera [m] (NaN
            unless ``valid``).
    """

    valid: jnp.ndarray
    reason: jnp.ndarray
    goal: jnp.ndarray
    point_camera: jnp.ndarray
    depth_m: jnp.ndarray
    valid_fraction: jnp.ndarray
    pixel: jnp.ndarray
    altitude_clamped: jnp.ndarray
    standoff_m: jnp.ndarray


def valid_depth_mask(params: ProjectionParams, depth: jnp.ndarray) -> jnp.ndarray:
    """True where a depth reading is usable: finite, > 0 and inside the sensor range."""
    finite = jnp.isfinite(depth)
    return finite & (depth > 0) & (depth >= params.depth_min_m) & (depth <= params.depth_max_m)


def camera_to_world(pose: CameraPose, point_camera: jnp.ndarray) -> jnp.ndarray:
    """Carries a camera-optical point through the extrinsic and the vehicle pose to the world."""
    quaternion = pose.quaternion / jnp.linalg.norm(pose.quaternion)
    point_body = pose.cam_rotation @ point_camera + pose.cam_translation
    return rotation_matrix(quaternion) @ point_body + pose.position


def back_project(intrinsics: Intrinsics, pixel: jnp.ndarray, depth_m: jnp.ndarray) -> jnp.ndarray:
    """Eq. 1 of the paper: the camera-frame point at planar depth ``depth_m`` behind ``pixel``."""
    x = (pixel[0] - intrinsics.cx) / intrinsics.fx
    y = (pixel[1] - intrinsics.cy) / intrinsics.fy
    return depth_m * jnp.stack([x, y, jnp.ones_like(x)])


def _pose_ok(pose: CameraPose) -> jnp.ndarray:
    leaves = jax.tree_util.tree_leaves(pose)
    finite = jnp.all(jnp.stack([jnp.all(jnp.isfinite(x)) for x in leaves]))
    return finite & (jnp.linalg.norm(pose.quaternion) > 1e-6)


def _finish(
    params: ProjectionParams,
    intrinsics: Intrinsics,
    pose: CameraPose,
    pixel: jnp.ndarray,
    depth_m: jnp.ndarray,
    count: jnp.ndarray,
    n_pixels: jnp.ndarray,
    cell_ok: jnp.ndarray,
) -> Projection:
    """Back-projects, transforms, applies the altitude band and picks the first failed check."""
    point_camera = back_project(intrinsics, pixel, depth_m)
    raw_goal = camera_to_world(pose, point_camera)
    altitude = pose.position[2]
    low, high = altitude - params.altitude_band_m, altitude + params.altitude_band_m
    in_band = (raw_goal[2] >= low) & (raw_goal[2] <= high)
    if params.clamp_altitude:
        goal = raw_goal.at[2].set(jnp.clip(raw_goal[2], low, high))
        band_ok = jnp.bool_(True)
    else:
        goal, band_ok = raw_goal, in_band
    fraction = count / jnp.maximum(n_pixels, 1)
    checks = jnp.stack(
        [
            cell_ok,
            count > 0,
            fraction >= params.min_valid_fraction,
            band_ok,
            _pose_ok(pose) & jnp.all(jnp.isfinite(goal)),
        ]
    )
    failed = jnp.argmin(checks)  # index of the first False check
    valid = jnp.all(checks)
    codes = jnp.array(
        [NO_CELL, NO_VALID_DEPTH, TOO_FEW_VALID_DEPTH, OUTSIDE_ALTITUDE_BAND, BAD_POSE]
    )
    reason = jnp.where(valid, OK, codes[failed])
    return Projection(
        valid=valid,
        reason=reason.astype(jnp.int32),
        goal=jnp.where(valid, goal, jnp.nan),  # fail closed: an invalid goal is not a number
        point_camera=point_camera,
        depth_m=depth_m,
        valid_fraction=fraction,
        pixel=pixel,
        altitude_clamped=cell_ok & (count > 0) & ~in_band & params.clamp_altitude,
        standoff_m=jnp.where(valid, 0.0, jnp.nan),
    )


def _project_window(
    params: ProjectionParams,
    intrinsics: Intrinsics,
    window: jnp.ndarray,
    where: CellWindow,
    pose: CameraPose,
) -> Projection:
    """Median valid depth of the cell's part of ``window``, then eq. 1 and the transforms."""
    rows = where.start[0] + jnp.arange(window.shape[0])[:, None]
    cols = where.start[1] + jnp.arange(window.shape[1])[None, :]
    inside = (rows >= where.lo[0]) & (rows < where.hi[0])
    inside = inside & (cols >= where.lo[1]) & (cols < where.hi[1])
    mask = inside & valid_depth_mask(params, window)
    depth_m, count = masked_median(window, mask)
    n_pixels = jnp.prod(where.hi - where.lo)
    return _finish(params, intrinsics, pose, where.centre, depth_m, count, n_pixels, where.cell_ok)


def _clear(
    params: ProjectionParams,
    intrinsics: Intrinsics,
    depth: jnp.ndarray,
    pose: CameraPose,
    p: Projection,
) -> Projection:
    """Applies the clearance check against every valid reading of the whole frame.

    The whole frame, not the cell: the goal sits at the flight altitude, which the cell's rows
    need not see (a tripod's mast above a cell that holds its legs). Skipped (a ``lax.cond``)
    when the check is off or the goal already failed: a 640 x 480 frame is 3.4 million distances.
    """

    def check() -> Projection:  # reached for a valid goal only: the clearance alone decides
        v, u = jnp.meshgrid(jnp.arange(depth.shape[0]), jnp.arange(depth.shape[1]), indexing="ij")
        pixels = jnp.stack([u.ravel(), v.ravel()], axis=1).astype(jnp.float32)
        to_world = lambda px, d: camera_to_world(pose, back_project(intrinsics, px, d))  # noqa: E731
        points = jax.vmap(to_world)(pixels, depth.ravel().astype(jnp.float32))
        valid_points = valid_depth_mask(params, depth).ravel()
        c = back_off(
            points, valid_points, p.goal, pose.position, params.clearance_m, params.max_standoff_m
        )
        reason = jnp.where(c.clear, p.reason, NO_CLEARANCE).astype(jnp.int32)
        return p.replace(valid=c.clear, reason=reason, goal=c.goal, standoff_m=c.standoff_m)

    return jax.lax.cond(p.valid & (params.clearance_m > 0), check, lambda: p)


@jax.jit
def clear_projection(
    params: ProjectionParams,
    intrinsics: Intrinsics,
    depth: jnp.ndarray,
    pose: CameraPose,
    projection: Projection,
) -> Projection:
    """The clearance check of ``project_cell`` on a projection made elsewhere (``host.py``).

    Args:
        params: its ``clearance_m`` and ``max_standoff_m`` are used.
        intrinsics: intrinsics of the full image.
        depth: (H, W) the whole depth frame.
        pose: the camera pose at the time of the frame.
        projection: the cell's projection (an invalid one passes through unchanged).

    Returns:
        The Projection with the goal backed off, or invalid with ``NO_CLEARANCE``.
    """
    return _clear(params, intrinsics, depth, pose, projection)


@jax.jit
def project_window(
    params: ProjectionParams,
    intrinsics: Intrinsics,
    window: jnp.ndarray,
    where: CellWindow,
    pose: CameraPose,
) -> Projection:
    """The jitted core on a window already cut from the depth image (see ``host.py``).

    Args:
        params: depth range, altitude band, validity fraction.
        intrinsics: intrinsics of the full image.
        window: (window_shape(...)) depth cut at ``where.start``.
        where: the cell's window geometry.
        pose: the camera pose at the time of the frame.

    Returns:
        A Projection.
    """
    return _project_window(params, intrinsics, window, where, pose)


@functools.partial(jax.jit, static_argnames=("grid",))
def project_cell(
    params: ProjectionParams,
    intrinsics: Intrinsics,
    depth: jnp.ndarray,
    cell: jnp.ndarray,
    pose: CameraPose,
    grid: GridSpec,
) -> Projection:
    """The 3D goal of grid cell ``cell`` (row-major; any index outside the grid is NO_CELL).

    Args:
        params: depth range, altitude band, validity fraction.
        intrinsics: pinhole intrinsics of the image the depth is aligned to.
        depth: (H, W) depth in metres, aligned to the colour image (0 or NaN = invalid).
        cell: int, the selected cell; -1 (not visible) gives reason NO_CELL.
        pose: the camera pose at the time of the frame.
        grid: static grid spec; readout ``"pixel"`` reads only the cell's centre pixel.

    Returns:
        A Projection.
    """
    height, width = depth.shape
    where = traced_cell_window(grid, height, width, cell)
    window = jax.lax.dynamic_slice(depth, tuple(where.start), window_shape(grid, height, width))
    return _clear(
        params, intrinsics, depth, pose, _project_window(params, intrinsics, window, where, pose)
    )


@jax.jit
def project_pixel(
    params: ProjectionParams,
    intrinsics: Intrinsics,
    depth: jnp.ndarray,
    pixel: jnp.ndarray,
    pose: CameraPose,
) -> Projection:
    """The 3D goal behind one pixel (u, v): the "single pixel" readout of a pixel grounder."""
    height, width = depth.shape
    where = traced_pixel_window(height, width, jnp.asarray(pixel, jnp.float32), True)
    window = jax.lax.dynamic_slice(depth, tuple(where.start), (1, 1))
    return _clear(
        params, intrinsics, depth, pose, _project_window(params, intrinsics, window, where, pose)
    )


def reason_text(code: int) -> str:
    """Human-readable text of a reason code."""
    return REASONS[int(code)] if 0 <= int(code) < len(REASONS) else f"unknown reason {code}"
