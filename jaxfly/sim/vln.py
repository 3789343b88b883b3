"""Batched closed-loop VLN episodes: thousands of airframe x layout x instruction x seed at once.

:func:`run_vln` flies a batch in one jitted program (:class:`jaxfly.sim.vln_program.VlnProgram`:
camera, fusion, grounding, supervisor, planner, bridge, RAPTOR and dynamics, multi-rate, with
the metrics in the carry), compiled ahead of time once per config and batch shape;
:func:`compile_program` compiles it without flying, so several programs can compile side by side.
"""

from __future__ import annotations

import functools
import threading
import time
from collections.abc import Callable

import jax
import jax.numpy as jnp

from jaxfly.grounding.oracle import OracleParams, validate_oracle_params
from jaxfly.sim.vln_config import Episodes, VlnConfig, make_episodes
from jaxfly.sim.vln_metrics import records
from jaxfly.sim.vln_program import VlnProgram


@functools.lru_cache(maxsize=8)
def _cached_program(cfg: VlnConfig) -> VlnProgram:
    return VlnProgram(cfg)


_PROGRAM_LOCK = threading.Lock()  # threads compiling side by side share one program per config


def _program(cfg: VlnConfig) -> VlnProgram:
    with _PROGRAM_LOCK:
        return _cached_program(cfg)


def _normalised(oracle: OracleParams | None) -> OracleParams:
    oracle = validate_oracle_params(OracleParams() if oracle is None else oracle)
    return jax.tree.map(lambda x: jnp.asarray(x, jnp.result_type(x)), oracle)


def compile_program(
    cfg: VlnConfig, episodes: Episodes, oracle: OracleParams | None = None
) -> float:
    """Compiles the batch program for these shapes ahead of time, for :func:`run_vln` to find.

    Threads may compile the programs of different configs side by side (XLA releases the GIL
    while it compiles). Returns the compile time [s]; 0 when compiled before.
    """
    return _program(cfg).compiled(episodes, _normalised(oracle))[3]


def run_vln(
    cfg: VlnConfig,
    episodes: Episodes,
    oracle: OracleParams | None = None,
    *,
    progress: Callable[[int, int], None] | None = None,
    segment_periods: int = 10,
) -> dict:
    """Flies a batch of episodes in one jitted program; returns per-episode metric arrays.

    The program is compiled ahead of time once per config and batch shape, then runs in
    segments of ``segment_periods`` camera periods (one compiled loop; the segment's end is an
    argument), so a progress bar can follow; it stops early once every episode has ended.

    Args:
        cfg: The batch's settings.
        episodes: The episodes (:func:`make_episodes`).
        oracle: The oracle's noise model (default: the paper's Table IV rates).
        progress: Called with (camera periods done, periods of a timed-out batch) after every
            segment.
        segment_periods: Camera periods per segment.

    Returns:
        numpy arrays with a leading axis N (names of :func:`jaxfly.sim.vln_metrics.finish`,
        plus ``ended``); ``periods``, the camera periods the batch ran; ``compile_s`` (0 when
        the programs were compiled by an earlier call) and ``run_s``, wall times [s];
        ``programs_loaded``, whether the programs came from :mod:`jaxfly.program_cache`; with
        ``cfg.log_queries``, ``frames`` (see :class:`VlnConfig`).

    Raises:
        ValueError: If ``segment_periods`` < 1, or for a bad oracle model.
    """
    if segment_periods < 1:
        raise ValueError(f"segment_periods must be >= 1, got {segment_periods}")
    oracle = _normalised(oracle)
    program = _program(cfg)
    start, advance, finish, compile_s = program.compiled(episodes, oracle)
    t0 = time.perf_counter()
    spec, state = start(episodes)
    total = cfg.periods
    while True:
        k_end = min(int(state.k) + segment_periods, total)
        state = advance(oracle, spec, state, jnp.asarray(k_end, jnp.int32))
        k = int(state.k)
        if progress is not None:
            progress(k, total)
        if k < k_end or k >= total:  # every episode ended early, or the timeout
            break
    out = jax.device_get(finish(spec, state))
    run_s = time.perf_counter() - t0
    loaded = program.loaded(episodes, oracle)
    return {**out, "compile_s": compile_s, "run_s": run_s, "programs_loaded": loaded}


__all__ = ["Episodes", "VlnConfig", "compile_program", "make_episodes", "records", "run_vln"]
