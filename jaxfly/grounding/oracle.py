"""The oracle grounder for simulation: the true cell from a segmentation mask, through noise.

The noise model reproduces the failure modes the paper measured on N = 1865 onboard frames
(Table IV): present referents are reported not visible 53 % (chair) and 44 % (trash bin) of the
time; when the model commits, it names the referent's (modal) region 86 % / 90 % of the time; an
absent referent is reported not visible 66 % of the time and, when it is hallucinated anyway, lands
on the centre cell 79 % of the time. Every rate is a parameter. The defaults for present referents
are the means of the two present referents (0.485 and 0.88).

Two parts of the model are assumptions, because the paper reports neither:

- *Where wrong commitments land.* A commitment that misses the modal cell (the true cell, or the
  hallucination cell of an absent referent) lands on a grid neighbour of it (the up to 8 cells
  sharing an edge or a corner) with probability ``p_neighbour`` (default 0.8), uniformly among
  the neighbours, and otherwise uniformly on the remaining cells; where there are none (the centre
  of a 3x3 grid), every wrong commitment is a neighbour.
- *The reported confidence.* A Beta distribution of mean ``confidence_mean_right`` (0.8) for a
  right answer (the modal cell of a present referent, or "not visible" for an absent one) and
  ``confidence_mean_wrong`` (0.5) for a wrong one, of concentration ``confidence_concentration``
  (10): Beta(8, 2) and Beta(5, 5). Below the supervisor's default threshold of 0.5 fall 1.95 % of
  right answers (exactly 10/512) and 50 % of wrong ones, so with the defaults the threshold
  rejects 7.7 % of a present referent's commitments (0.88 x 0.0195 + 0.12 x 0.5) and half of the
  hallucinations.

Pure JAX: :func:`oracle_sample` and :func:`oracle_query` jit and vmap (one key per query).
"""

from __future__ import annotations

import functools
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from jaxfly.grounding.grid import GridSpec, axis_starts


@struct.dataclass
class OracleParams:
    """Rates of the oracle's noise model (defaults: the paper's Table IV; see the module doc).

    Attributes:
        p_not_visible_present: P(reply "not visible" | referent in view). Table IV: 0.53, 0.44.
        p_not_visible_absent: P(reply "not visible" | referent not in view). Table IV: 0.66.
        p_modal_region: P(true cell | committed, present). Table IV: 0.86, 0.90.
        p_hallucination_modal: P(hallucination cell | committed, absent). Table IV: 0.79.
        hallucination_cell: the cell an absent referent is hallucinated onto (Table IV: centre);
            -1 means the grid's centre cell.
        p_neighbour: P(a grid neighbour of the modal cell | a wrong commitment), an assumption.
        confidence_mean_right: mean reported confidence of a right answer (an assumption).
        confidence_mean_wrong: mean reported confidence of a wrong answer (an assumption).
        confidence_concentration: a + b of both Beta distributions (higher: narrower).
        p_malformed: P(the reply text breaks the contract), for exercising the parser (0: the
            paper reports no rate).
    """

    p_not_visible_present: jnp.ndarray = 0.485
    p_not_visible_absent: jnp.ndarray = 0.66
    p_modal_region: jnp.ndarray = 0.88
    p_hallucination_modal: jnp.ndarray = 0.79
    hallucination_cell: jnp.ndarray = -1
    p_neighbour: jnp.ndarray = 0.8
    confidence_mean_right: jnp.ndarray = 0.8
    confidence_mean_wrong: jnp.ndarray = 0.5
    confidence_concentration: jnp.ndarray = 10.0
    p_malformed: jnp.ndarray = 0.0


_PROBABILITIES = (
    "p_not_visible_present",
    "p_not_visible_absent",
    "p_modal_region",
    "p_hallucination_modal",
    "p_neighbour",
    "p_malformed",
)


def validate_oracle_params(params: OracleParams) -> OracleParams:
    """Returns ``params`` if every setting is in range (host-side, on scalar settings).

    Raises:
        ValueError: Naming the first setting out of range: a rate outside [0, 1], a mean
            confidence outside (0, 1), a concentration that is not a finite positive number, or a
            hallucination cell below -1 or not an integer.
    """
    for name in _PROBABILITIES:
        value = float(getattr(params, name))
        if not 0.0 <= value <= 1.0:
            raise ValueError(f"oracle {name} must be in [0, 1], got {value}")
    for name in ("confidence_mean_right", "confidence_mean_wrong"):
        value = float(getattr(params, name))
        if not 0.0 < value < 1.0:
            raise ValueError(f"oracle {name} must be in (0, 1) (a Beta mean), got {value}")
    concentration = float(params.confidence_concentration)
    if not (math.isfinite(concentration) and concentration > 0.0):
        raise ValueError(f"oracle confidence_concentration must be > 0, got {concentration}")
    cell = float(params.hallucination_cell)
    if not (cell.is_integer() and cell >= -1):
        raise ValueError(f"oracle hallucination_cell must be -1 (centre) or a cell, got {cell}")
    return params


def _one_hot_axis(length: int, n: int) -> np.ndarray:
    """(length, n) matrix with a 1 at [pixel, cell of that pixel]."""
    starts = axis_starts(length, n)
    cells = np.searchsorted(np.asarray(starts[1:]), np.arange(length), side="right")
    return np.eye(n, dtype=np.float32)[cells]


@functools.partial(jax.jit, static_argnames=("grid",))
def cell_pixel_counts(mask: jnp.ndarray, grid: GridSpec) -> jnp.ndarray:
    """(n_cells,) number of mask pixels in each cell, row-major."""
    height, width = mask.shape
    rows, cols = _one_hot_axis(height, grid.rows), _one_hot_axis(width, grid.cols)
    counts = rows.T @ mask.astype(jnp.float32) @ cols
    return counts.ravel()


def true_cell(mask: jnp.ndarray, grid: GridSpec, min_pixels: int = 20) -> tuple[jax.Array, ...]:
    """The cell holding most of the referent's pixels, and whether the referent is in view.

    Args:
        mask: (H, W) boolean segmentation of the referent.
        grid: the grid.
        min_pixels: fewer referent pixels than this count as "not in view".

    Returns:
        (cell index int32, present bool).
    """
    counts = cell_pixel_counts(mask, grid)
    return jnp.argmax(counts).astype(jnp.int32), jnp.sum(counts) >= min_pixels


@functools.cache
def neighbour_table(n_cells: int, cols: int | None = None) -> np.ndarray:
    """(n_cells, n_cells) bool: ``[a, b]`` when cells a != b share an edge or a corner.

    Args:
        n_cells: cells of the grid, row-major.
        cols: columns of the grid; None for a square grid.

    Raises:
        ValueError: If ``n_cells`` is not a square and ``cols`` is not given, or ``cols`` does
            not divide it.
    """
    if cols is None:
        cols = math.isqrt(n_cells)
        if cols * cols != n_cells:
            raise ValueError(f"{n_cells} cells is not a square grid: pass cols")
    if cols < 1 or n_cells % cols:
        raise ValueError(f"{cols} columns do not divide {n_cells} cells")
    row, col = np.divmod(np.arange(n_cells), cols)
    near = (np.abs(row[:, None] - row[None, :]) <= 1) & (np.abs(col[:, None] - col[None, :]) <= 1)
    return near & ~np.eye(n_cells, dtype=bool)


def _wrong_cell(
    key: jax.Array, modal: jax.Array, p_neighbour: jax.Array, table: np.ndarray
) -> jax.Array:
    """A cell other than ``modal``: a neighbour with ``p_neighbour``, else one of the rest."""
    k_which, k_cell = jax.random.split(key)
    neighbours = jnp.asarray(table)[modal]
    rest = ~neighbours & (jnp.arange(table.shape[0]) != modal)
    to_neighbour = (jax.random.uniform(k_which) < p_neighbour) | ~jnp.any(rest)
    allowed = jnp.where(to_neighbour, neighbours, rest)
    return jax.random.categorical(k_cell, jnp.where(allowed, 0.0, -jnp.inf)).astype(jnp.int32)


@functools.partial(jax.jit, static_argnames=("n_cells", "cols"))
def oracle_sample(
    params: OracleParams,
    key: jax.Array,
    cell: jax.Array,
    present: jax.Array,
    n_cells: int,
    cols: int | None = None,
) -> tuple[jax.Array, jax.Array, jax.Array]:
    """One noisy answer of the oracle.

    Args:
        params: the noise model.
        key: PRNG key (one per query).
        cell: the true cell of the referent (ignored when absent).
        present: whether the referent is in view.
        n_cells: number of cells of the grid (static).
        cols: columns of the grid (static); None for a square grid.

    Returns:
        (answered cell, -1 for "not visible"; reported confidence; malformed flag).
    """
    k_visible, k_modal, k_wrong, k_conf, k_malformed = jax.random.split(key, 5)
    centre = (n_cells - 1) // 2
    hallucination = jnp.where(params.hallucination_cell < 0, centre, params.hallucination_cell)
    p_not_visible = jnp.where(present, params.p_not_visible_present, params.p_not_visible_absent)
    modal = jnp.where(present, cell, hallucination).astype(jnp.int32)
    if n_cells > 1:
        p_modal = jnp.where(present, params.p_modal_region, params.p_hallucination_modal)
        stays = jax.random.uniform(k_modal) < p_modal
        wrong = _wrong_cell(k_wrong, modal, params.p_neighbour, neighbour_table(n_cells, cols))
        answer = jnp.where(stays, modal, wrong)
    else:
        answer = modal
    not_visible = jax.random.uniform(k_visible) < p_not_visible
    right = jnp.where(present, ~not_visible & (answer == cell), not_visible)
    mean = jnp.where(right, params.confidence_mean_right, params.confidence_mean_wrong)
    k = params.confidence_concentration
    confidence = jax.random.beta(k_conf, mean * k, (1.0 - mean) * k)
    malformed = jax.random.uniform(k_malformed) < params.p_malformed
    return jnp.where(not_visible, -1, answer).astype(jnp.int32), confidence, malformed


class OracleAnswer(NamedTuple):
    """One query of the oracle (arrays; a leading axis each under ``vmap``).

    Attributes:
        cell: the answered cell, -1 for "not visible" (int32).
        confidence: the reported confidence.
        malformed: the reply breaks the output contract (the parser must reject it).
        true_cell: the cell holding most of the referent's pixels (int32).
        present: whether the referent is in view (at least ``min_pixels`` pixels).
    """

    cell: jax.Array
    confidence: jax.Array
    malformed: jax.Array
    true_cell: jax.Array
    present: jax.Array


def oracle_query(
    params: OracleParams, key: jax.Array, mask: jax.Array, grid: GridSpec, min_pixels: int = 20
) -> OracleAnswer:
    """The oracle's answer for a referent's segmentation mask (e.g. ``world.scene.class_mask``).

    Args:
        params: the noise model.
        key: PRNG key (one per query).
        mask: (H, W) boolean segmentation of the referent.
        grid: the grid (static).
        min_pixels: fewer referent pixels than this count as "not in view" (static).

    Returns:
        The answer, with the truth it was drawn from.
    """
    cell, present = true_cell(mask, grid, min_pixels)
    answer, confidence, malformed = oracle_sample(
        params, key, cell, present, grid.n_cells, grid.cols
    )
    return OracleAnswer(answer, confidence, malformed, cell, present)
