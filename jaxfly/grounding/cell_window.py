"""Where a grid cell's pixels lie: the fixed-size window cut from a depth image, and its mask.

The grid and the image size are static, the cell traced: :func:`cell_tables` holds every cell's
pixel ranges and centres, the window is the largest cell's size (its start clamped inside the
image), and :class:`CellWindow` says which of its pixels belong to the cell. The single-pixel
readout is a 1 x 1 window on the cell's centre pixel.
"""

from __future__ import annotations

import functools

import jax.numpy as jnp
import numpy as np
from flax import struct

from jaxfly.grounding.grid import GridSpec, axis_centres, axis_starts


@struct.dataclass
class CellWindow:
    """Where the selected pixels lie, for a window cut from the depth image.

    Attributes:
        start: (2,) int32 (row, col) of the window's top-left pixel in the image.
        lo: (2,) int32 first (row, col) that belongs to the cell.
        hi: (2,) int32 one past the last (row, col) that belongs to the cell.
        centre: (2,) float32 pixel (u, v) that is back-projected.
        cell_ok: bool, False when no cell was selected (the window then holds unused filler values).
    """

    start: jnp.ndarray
    lo: jnp.ndarray
    hi: jnp.ndarray
    centre: jnp.ndarray
    cell_ok: jnp.ndarray


@functools.lru_cache(maxsize=64)  # pure in hashable arguments; the host path calls it per query
def cell_tables(grid: GridSpec, height: int, width: int) -> tuple[np.ndarray, ...]:
    """Static per-cell pixel ranges and centres, and the largest cell's size (window shape).

    Returns:
        (row starts (rows + 1,), col starts (cols + 1,), row centres, col centres, cell height,
        cell width); the starts end with the image size.
    """
    v_starts, u_starts = axis_starts(height, grid.rows), axis_starts(width, grid.cols)
    return (
        np.asarray(v_starts, np.int32),
        np.asarray(u_starts, np.int32),
        np.asarray(axis_centres(height, grid.rows), np.float32),
        np.asarray(axis_centres(width, grid.cols), np.float32),
        int(np.max(np.diff(v_starts))),
        int(np.max(np.diff(u_starts))),
    )


def window_shape(grid: GridSpec, height: int, width: int) -> tuple[int, int]:
    """Shape of the window ``project_window`` expects for ``grid`` on an image of this size."""
    return (1, 1) if grid.readout == "pixel" else cell_tables(grid, height, width)[4:]


def traced_cell_window(grid: GridSpec, height: int, width: int, cell: jnp.ndarray) -> CellWindow:
    """The window of ``cell`` (traced) of ``grid`` on an image of this size; -1: none."""
    v_starts, u_starts, v_centres, u_centres, cell_h, cell_w = cell_tables(grid, height, width)
    cell = jnp.asarray(cell, jnp.int32)
    cell_ok = (cell >= 0) & (cell < grid.n_cells)
    safe = jnp.clip(cell, 0, grid.n_cells - 1)
    row, col = safe // grid.cols, safe % grid.cols
    centre = jnp.stack([jnp.asarray(u_centres)[col], jnp.asarray(v_centres)[row]])
    if grid.readout == "pixel":
        return traced_pixel_window(height, width, centre, cell_ok)
    lo = jnp.stack([jnp.asarray(v_starts)[row], jnp.asarray(u_starts)[col]])
    hi = jnp.stack([jnp.asarray(v_starts)[row + 1], jnp.asarray(u_starts)[col + 1]])
    # A fixed-size window must stay inside the image: clamp its start, mask by true indices.
    start = jnp.minimum(lo, jnp.array([height - cell_h, width - cell_w], jnp.int32))
    return CellWindow(start=start, lo=lo, hi=hi, centre=centre, cell_ok=cell_ok)


def traced_pixel_window(
    height: int, width: int, pixel: jnp.ndarray, cell_ok: jnp.ndarray
) -> CellWindow:
    """A 1 x 1 window on the pixel nearest to ``pixel`` (u, v), which is also back-projected."""
    u = jnp.clip(jnp.round(pixel[0]), 0, width - 1).astype(jnp.int32)
    v = jnp.clip(jnp.round(pixel[1]), 0, height - 1).astype(jnp.int32)
    lo = jnp.stack([v, u])
    centre = jnp.stack([u, v]).astype(jnp.float32)
    return CellWindow(start=lo, lo=lo, hi=lo + 1, centre=centre, cell_ok=jnp.asarray(cell_ok))
