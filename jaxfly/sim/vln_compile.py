"""The VLN batch program's three compiled programs: loaded from the program cache or compiled.

Tracing the batched VLN loop is tens of seconds of Python (a 4-episode lab batch on a 2-core
CPU: ~40 s with JAX's compile cache filled); :mod:`jaxfly.program_cache` keeps the compiled
``start``, ``advance`` and ``finish`` under the config, the policy weights the program holds
and the input shapes, so a warm start only loads them.
"""

from __future__ import annotations

import concurrent.futures
import dataclasses
import functools
from typing import TYPE_CHECKING

import jax
import jax.numpy as jnp

from jaxfly import program_cache
from jaxfly.grounding.oracle import OracleParams
from jaxfly.sim.vln_config import Episodes

if TYPE_CHECKING:
    from jaxfly.sim.vln_program import VlnProgram


def programs(program: VlnProgram, episodes: Episodes, oracle: OracleParams) -> tuple:
    """``((start, advance, finish), loaded)`` for these shapes: loaded if kept, else compiled."""
    inputs = program_cache.shapes_of((episodes, oracle))
    config = dataclasses.asdict(program.cfg)
    if not program.cfg.trace_episodes:
        # Then no program depends on the timeout (the host ends the loop there; checked in
        # tests/test_sim_vln.py): configs that differ only in it share their entry.
        config.pop("duration_s")
    entry = program_cache.key("vln", config, program.shared, inputs)
    devices = jax.devices()[:1]
    loaded = program_cache.load(entry, devices)
    if loaded is not None:
        return tuple(loaded[0]), True
    compile_ = functools.partial(program_cache.compile_for, entry)
    # XLA releases the GIL while it compiles: the small start and finish programs compile in
    # threads beside the loop's tracing and compile, not before and after.
    with concurrent.futures.ThreadPoolExecutor(max_workers=2) as pool:
        start = pool.submit(compile_, jax.jit(program._start).lower(episodes))
        spec, state = jax.eval_shape(program._start, episodes)
        finish = pool.submit(compile_, jax.jit(program._finish).lower(spec, state))
        k = jax.ShapeDtypeStruct((), jnp.int32)
        lowered = jax.jit(program._advance, donate_argnums=2).lower(oracle, spec, state, k)
        compiled = (start.result(), compile_(lowered), finish.result())
    checks = [(inputs[0],), (inputs[1], spec, state, k), (spec, state)]  # k_end 0: no period
    program_cache.store(entry, list(compiled), arg_shapes=checks, devices=devices)
    return compiled, False
