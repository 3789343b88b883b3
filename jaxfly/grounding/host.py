"""The onboard fast path: cut the selected cell on the host, send only its pixels to JAX.

``project_cell`` takes the whole depth image, which is what batched simulation wants. For one
query on a real frame (a numpy array from the camera), copying the whole 640 x 480 image to the
device costs more than the cell's median itself; ``project_cell_host`` computes the same window
in plain Python, slices it in numpy and calls the same jitted core (``project_window``), so the
result is identical to ``project_cell`` (a test checks every cell) with ~1/9 of the transfer.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from jaxfly.grounding.cell_window import CellWindow, cell_tables, window_shape
from jaxfly.grounding.grid import GridSpec
from jaxfly.grounding.project import Projection, ProjectionParams, clear_projection, project_window
from jaxfly.world.camera import CameraPose, Intrinsics


def host_cell_window(grid: GridSpec, height: int, width: int, cell: int) -> CellWindow:
    """The window of ``cell`` in numpy, with the same rules as the traced one in project.py."""
    v_starts, u_starts, v_centres, u_centres, cell_h, cell_w = cell_tables(grid, height, width)
    cell_ok = 0 <= cell < grid.n_cells
    row, col = divmod(min(max(int(cell), 0), grid.n_cells - 1), grid.cols)
    u_c, v_c = float(u_centres[col]), float(v_centres[row])
    if grid.readout == "pixel":
        # Round half to even, as jnp.round does, so both paths read the same pixel.
        u = min(max(int(np.round(np.float32(u_c))), 0), width - 1)
        v = min(max(int(np.round(np.float32(v_c))), 0), height - 1)
        lo = np.array([v, u], np.int32)
        centre = np.array([u, v], np.float32)
        return CellWindow(start=lo, lo=lo, hi=lo + 1, centre=centre, cell_ok=np.bool_(cell_ok))
    lo = np.array([v_starts[row], u_starts[col]], np.int32)
    hi = np.array([v_starts[row + 1], u_starts[col + 1]], np.int32)
    start = np.minimum(lo, np.array([height - cell_h, width - cell_w], np.int32))
    centre = np.array([u_c, v_c], np.float32)
    return CellWindow(start=start, lo=lo, hi=hi, centre=centre, cell_ok=np.bool_(cell_ok))


def project_cell_host(
    params: ProjectionParams,
    intrinsics: Intrinsics,
    depth: np.ndarray,
    cell: int,
    pose: CameraPose,
    grid: GridSpec,
) -> Projection:
    """``project_cell`` for a host (numpy) depth image, transferring only the cell's window.

    With a clearance (``params.clearance_m > 0``) and a valid goal, the whole frame follows for
    the clearance check (:func:`jaxfly.grounding.project.clear_projection`).

    Args:
        params: depth range, altitude band, validity fraction.
        intrinsics: intrinsics of the colour image the depth is aligned to.
        depth: (H, W) float depth in metres on the host (NaN/0 = invalid).
        cell: the selected cell (-1: none).
        pose: the camera pose at the time of the frame.
        grid: the grid spec.

    Returns:
        The same Projection as ``project_cell(params, intrinsics, depth, cell, pose, grid=grid)``.
    """
    height, width = (int(n) for n in np.shape(depth))
    where = host_cell_window(grid, height, width, cell)
    rows, cols = window_shape(grid, height, width)
    r0, c0 = int(where.start[0]), int(where.start[1])
    window = np.ascontiguousarray(depth[r0 : r0 + rows, c0 : c0 + cols], dtype=np.float32)
    projection = project_window(params, intrinsics, jnp.asarray(window), where, pose)
    if float(params.clearance_m) > 0.0 and bool(projection.valid):
        frame = jnp.asarray(np.asarray(depth, np.float32))
        projection = clear_projection(params, intrinsics, frame, pose, projection)
    return projection
