"""The state of one problem's optimiser rounds (:mod:`jaxfly.planner.rounds` runs them)."""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from jaxfly.planner import segments, wavefront
from jaxfly.planner.bspline import Spline
from jaxfly.planner.config import EgoConfig, Status
from jaxfly.planner.occupancy import OccupancyGrid

REBOUND, REFINE = 0, 1  # optimisation stages


class Problem(NamedTuple):
    """What stays fixed over one problem's rounds."""

    grid: OccupancyGrid
    n: jax.Array  # valid control points
    derivs: jax.Array  # boundary derivatives of the initial fit (4, 3)
    ends: jax.Array  # requested start and end states, rows p, v, a: (2, 3, 3)
    coarse: wavefront.CoarseMap  # the guide-path search cells of ``grid``, built once


def make_problem(
    cfg: EgoConfig,
    grid: OccupancyGrid,
    n: jax.Array,
    derivs: jax.Array,
    ends: jax.Array,
    coarse: wavefront.CoarseMap | None = None,
) -> Problem:
    """A :class:`Problem`; builds the search cells unless ``coarse`` gives them (shared maps)."""
    coarse = wavefront.coarse_map(cfg, grid) if coarse is None else coarse
    return Problem(grid, n, derivs, ends, coarse)


class Rounds(NamedTuple):
    """The state carried from round to round."""

    q: jax.Array  # control points
    dt: jax.Array  # knot interval (changes when time is reallocated)
    ref: jax.Array  # refinement reference points
    pairs: tuple  # {p, v} pairs: anchors, directions, valid, per-point count
    lam: jax.Array  # current collision weight (doubled on restarts)
    stage: jax.Array  # REBOUND or REFINE
    rebounds: jax.Array
    restarts: jax.Array
    pending: jax.Array  # segments whose pairs the next round adds
    pending_ok: jax.Array
    # The previous run did not end in a rebound: the pending segments come from
    # initControlPoints (EGO's one-index-segment corner case applies) and the memory is dropped.
    short: jax.Array
    iterations: jax.Array
    evaluations: jax.Array
    rounds: jax.Array
    refined: jax.Array
    refines: jax.Array  # refinement rounds so far
    done: jax.Array
    status: jax.Array


def empty_pairs(cfg: EgoConfig, dtype: jnp.dtype) -> tuple:
    """No {p, v} anchor pairs: (points, directions, valid, count per point), fixed shapes."""
    cap, k = cfg.capacities.control_points, cfg.capacities.pairs_per_point
    return (
        jnp.zeros((cap, k, 3), dtype),
        jnp.zeros((cap, k, 3), dtype),
        jnp.zeros((cap, k), bool),
        jnp.zeros((cap,), jnp.int32),
    )


def initial_rounds(cfg: EgoConfig, problem: Problem, spline: Spline) -> Rounds:
    """The state before the first round (pending: the initial polygon's colliding segments)."""
    seg0, ok0 = segments.polyline_segments(cfg, spline.ctrl, problem.n, problem.grid)
    i32 = jnp.int32
    dtype = spline.ctrl.dtype
    zero = jnp.asarray(0, i32)
    return Rounds(
        q=spline.ctrl,
        dt=spline.dt,
        ref=jnp.zeros((cfg.capacities.control_points - 2, 3), dtype),
        pairs=empty_pairs(cfg, dtype),
        lam=jnp.asarray(cfg.parameters.lambda_collision, dtype),
        stage=jnp.asarray(REBOUND, i32),
        rebounds=zero,
        restarts=zero,
        pending=seg0,
        pending_ok=ok0,
        short=jnp.asarray(True),
        iterations=zero,
        evaluations=zero,
        rounds=zero,
        refined=jnp.asarray(False),
        refines=zero,
        done=jnp.asarray(False),
        status=jnp.asarray(Status.FAILED, i32),
    )
