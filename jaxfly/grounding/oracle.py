"""The oracle grounder for simulation: the true cell from a segmentation mask, through noise.

The noise model reproduces the failure modes the paper measured on N = 1865 onboard frames
(Table IV): present referents are reported not visible 53 % (chair) and 44 % (trash bin) of the
time; when the model commits, it names the referent's (modal) region 86 % / 90 % of the time; an
absent referent is reported not visible 66 % of the time and, when it is hallucinated anyway, lands
on the centre cell 79 % of the time. Every rate is a parameter. The defaults for present referents
are the means of the two present referents (0.485 and 0.88). Wrong commitments are spread
uniformly over the other cells (the paper reports only the modal share). The paper reports no
confidences; the reported confidence is drawn uniformly from [confidence_low, confidence_high],
an assumption of this model, not a measurement.

Pure JAX: ``oracle_sample`` jits and vmaps (one key per query).
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from jaxfly.grounding.grid import GridSpec, axis_starts


@struct.dataclass
class OracleParams:
    """Rates of the oracle's noise model (defaults: the paper's Table IV).

    Attributes:
        p_not_visible_present: P(reply "not visible" | referent in view). Table IV: 0.53, 0.44.
        p_not_visible_absent: P(reply "not visible" | referent not in view). Table IV: 0.66.
        p_modal_region: P(true cell | committed, present). Table IV: 0.86, 0.90.
        p_hallucination_modal: P(hallucination cell | committed, absent). Table IV: 0.79.
        hallucination_cell: the cell an absent referent is hallucinated onto (Table IV: centre);
            -1 means the grid's centre cell.
        confidence_low: lower end of the reported confidence (an assumption, see module doc).
        confidence_high: upper end of the reported confidence.
        p_malformed: P(the reply text breaks the contract), for exercising the parser (0: the
            paper reports no rate).
    """

    p_not_visible_present: jnp.ndarray = 0.485
    p_not_visible_absent: jnp.ndarray = 0.66
    p_modal_region: jnp.ndarray = 0.88
    p_hallucination_modal: jnp.ndarray = 0.79
    hallucination_cell: jnp.ndarray = -1
    confidence_low: jnp.ndarray = 0.6
    confidence_high: jnp.ndarray = 0.95
    p_malformed: jnp.ndarray = 0.0


def validate_oracle_params(params: OracleParams) -> OracleParams:
    """Raises ValueError unless every rate is a probability and the confidence range is ordered."""
    for name in (
        "p_not_visible_present",
        "p_not_visible_absent",
        "p_modal_region",
        "p_hallucination_modal",
        "p_malformed",
        "confidence_low",
        "confidence_high",
    ):
        value = float(getattr(params, name))
        if not 0.0 <= value <= 1.0:
            raise ValueError(f"oracle {name} must be in [0, 1], got {value}")
    if float(params.confidence_low) > float(params.confidence_high):
        raise ValueError("oracle confidence_low must not exceed confidence_high")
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


def _uniform_other(key: jax.Array, exclude: jax.Array, n_cells: int) -> jax.Array:
    """A cell drawn uniformly from all cells except ``exclude``."""
    draw = jax.random.randint(key, (), 0, n_cells - 1)
    return draw + (draw >= exclude)


@functools.partial(jax.jit, static_argnames=("n_cells",))
def oracle_sample(
    params: OracleParams, key: jax.Array, cell: jax.Array, present: jax.Array, n_cells: int
) -> tuple[jax.Array, jax.Array, jax.Array]:
    """One noisy answer of the oracle.

    Args:
        params: the noise model.
        key: PRNG key (one per query).
        cell: the true cell of the referent (ignored when absent).
        present: whether the referent is in view.
        n_cells: number of cells of the grid (static).

    Returns:
        (answered cell, -1 for "not visible"; reported confidence; malformed flag).
    """
    k_visible, k_modal, k_other, k_conf, k_malformed = jax.random.split(key, 5)
    centre = (n_cells - 1) // 2
    hallucination = jnp.where(params.hallucination_cell < 0, centre, params.hallucination_cell)
    p_not_visible = jnp.where(present, params.p_not_visible_present, params.p_not_visible_absent)
    modal = jnp.where(present, cell, hallucination).astype(jnp.int32)
    if n_cells > 1:
        p_modal = jnp.where(present, params.p_modal_region, params.p_hallucination_modal)
        stays = jax.random.uniform(k_modal) < p_modal
        answer = jnp.where(stays, modal, _uniform_other(k_other, modal, n_cells))
    else:
        answer = modal
    not_visible = jax.random.uniform(k_visible) < p_not_visible
    confidence = jax.random.uniform(
        k_conf, minval=params.confidence_low, maxval=params.confidence_high
    )
    malformed = jax.random.uniform(k_malformed) < params.p_malformed
    return jnp.where(not_visible, -1, answer).astype(jnp.int32), confidence, malformed
