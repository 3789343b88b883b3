"""Image grids for coarse grounding: cell names, cell pixel ranges and grid modes.

The VLM answers with a *cell name* (never pixel coordinates, section III-A of the paper); this
module is the single place that maps names to cell indices and cells to pixel rectangles, so the
prompt, the parser and the back-projection can never disagree about what "top-left" means.

Cells are indexed row-major from the top-left: ``index = row * cols + col``. Pixel ``i`` of an
axis of length ``L`` split into ``n`` cells belongs to cell ``floor((i + 0.5) * n / L)`` (pixel
centres at integer coordinates, the OpenCV/RealSense convention), so the cells of a 640-wide image
in 3 columns span [0, 213), [213, 427), [427, 640) and are mirror-symmetric about the centre.
"""

from __future__ import annotations

import dataclasses

NOT_VISIBLE = "not_visible"

# Row and column words per grid size. The centre cell of every odd grid is plainly "center".
_ROW_WORDS: dict[int, tuple[str, ...]] = {
    1: ("middle",),
    3: ("top", "middle", "bottom"),
    5: ("top", "upper", "middle", "lower", "bottom"),
}
_COL_WORDS: dict[int, tuple[str, ...]] = {
    1: ("center",),
    3: ("left", "center", "right"),
    5: ("far-left", "left", "center", "right", "far-right"),
}
READOUTS = ("median", "pixel")


@dataclasses.dataclass(frozen=True)
class GridSpec:
    """How the image is split and how a cell's depth is read.

    Attributes:
        rows: number of cell rows (1, 3 or 5).
        cols: number of cell columns (1, 3 or 5).
        readout: ``"median"`` (median valid depth over the whole cell, the paper's choice) or
            ``"pixel"`` (the depth of the single selected pixel: the cell centre, or an explicit
            pixel from a pixel-level grounder; the "single pixel" row of Table III).
    """

    rows: int = 3
    cols: int = 3
    readout: str = "median"

    def __post_init__(self) -> None:
        if self.rows not in _ROW_WORDS or self.cols not in _COL_WORDS:
            raise ValueError(
                f"grid {self.rows}x{self.cols} has no cell names; rows and cols must be 1, 3 or 5"
            )
        if self.readout not in READOUTS:
            raise ValueError(f"readout {self.readout!r} unknown; choose one of {READOUTS}")

    @property
    def n_cells(self) -> int:
        """Number of cells."""
        return self.rows * self.cols


# One registry of the grid modes of the paper's Table III ablation.
GRID_MODES: dict[str, GridSpec] = {
    "1x1": GridSpec(1, 1),
    "3x3": GridSpec(3, 3),
    "5x5": GridSpec(5, 5),
    "pixel": GridSpec(3, 3, readout="pixel"),
}


def get_grid_mode(name: str) -> GridSpec:
    """Returns the registered grid mode ``name`` or raises a ValueError listing the choices."""
    try:
        return GRID_MODES[name]
    except KeyError:
        choices = sorted(GRID_MODES)
        raise ValueError(f"unknown grid mode {name!r}; choose one of {choices}") from None


def cell_name(grid: GridSpec, index: int) -> str:
    """Name of cell ``index`` (row-major), e.g. ``"top-left"`` or ``"center"``."""
    if not 0 <= index < grid.n_cells:
        raise ValueError(f"cell index {index} outside 0..{grid.n_cells - 1}")
    row, col = divmod(index, grid.cols)
    row_word, col_word = _ROW_WORDS[grid.rows][row], _COL_WORDS[grid.cols][col]
    if row_word == "middle" and col_word == "center":
        return "center"
    return f"{row_word}-{col_word}"


def cell_names(grid: GridSpec) -> tuple[str, ...]:
    """All cell names of the grid, row-major from the top-left."""
    return tuple(cell_name(grid, i) for i in range(grid.n_cells))


def row_words(grid: GridSpec) -> tuple[str, ...]:
    """Row words from top to bottom."""
    return _ROW_WORDS[grid.rows]


def col_words(grid: GridSpec) -> tuple[str, ...]:
    """Column words from left to right."""
    return _COL_WORDS[grid.cols]


def axis_starts(length: int, n: int) -> tuple[int, ...]:
    """First pixel of each of ``n`` cells along an axis of ``length`` pixels, plus ``length``.

    Cell ``c`` holds the pixels ``i`` with ``floor((2 i + 1) n / (2 L)) == c``; its first pixel is
    ``ceil(c L / n - 1/2)``, computed in integers so no rounding error can move a boundary.
    """
    if length < n:
        raise ValueError(f"an axis of {length} px cannot hold {n} cells")
    starts = [-((n - 2 * c * length) // (2 * n)) for c in range(n)]
    return (*starts, length)


def axis_centres(length: int, n: int) -> tuple[float, ...]:
    """Geometric centre of each cell in continuous pixel coordinates (pixel centres at integers)."""
    return tuple((c + 0.5) * length / n - 0.5 for c in range(n))


def cell_of_pixel(grid: GridSpec, width: int, height: int, u: float, v: float) -> int:
    """Index of the cell that contains pixel (u, v) (u to the right, v down)."""
    col = min(max(int((u + 0.5) * grid.cols // width), 0), grid.cols - 1)
    row = min(max(int((v + 0.5) * grid.rows // height), 0), grid.rows - 1)
    return row * grid.cols + col
