"""The batched VLN runner's pytrees: what an episode is, one episode's lane, the batch's state.

:class:`Spec` is fixed while an episode flies; :class:`Lane` is its state between camera
periods; :class:`BatchState` the whole batch between compiled segments (the lanes and the logs).
Each has a leading episode axis in the program (:mod:`jaxfly.sim.vln`).
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
from flax import struct

from jaxfly.dynamics import Airframe
from jaxfly.planner import LogOddsMap
from jaxfly.sim import vln_metrics
from jaxfly.stack import flight, supervisor_jax
from jaxfly.world import layouts


@struct.dataclass
class Spec:
    """What an episode is (fixed while it flies)."""

    layout: layouts.Layout
    referent: jax.Array  # instance of the referent, -1 when absent
    class_id: jax.Array
    policy_params: Any
    airframe: Airframe
    sup_params: supervisor_jax.SupervisorParams
    k_sense: jax.Array
    oracle_root: jax.Array
    faults: Any = None  # vln_faults.Faults when the config flies faults


@struct.dataclass
class Lane:
    """One episode's state between camera periods."""

    flight: flight.FlightCarry
    log_map: LogOddsMap
    sup: supervisor_jax.SupervisorCarry
    goal: jax.Array
    new_goal: jax.Array
    committed: jax.Array
    answer: supervisor_jax.SupervisorEvent  # the grounding answer in flight
    answer_due: jax.Array  # the period it arrives in, -1: none
    verdict: jax.Array  # the last period's planner verdict (Report; 0: none)
    verdict_t: jax.Array
    waited: jax.Array  # planning ticks this lane has waited for a plan
    hold: jax.Array
    done: jax.Array
    metrics: vln_metrics.VlnMetrics
    fault: Any = None  # vln_faults.FaultState when the config flies faults


@struct.dataclass
class BatchState:
    """The batch between compiled segments: the next camera period, the lanes, the logs."""

    k: jax.Array
    lanes: Lane
    log: dict  # vln_log: grounding frames
    trace: dict  # vln_trace: full traces of VlnConfig.trace_episodes


def select_lanes(mask: jax.Array, new: Any, old: Any) -> Any:
    """Per-lane ``where`` over a batched pytree (PRNG keys included)."""

    def one(a: jax.Array, b: jax.Array) -> jax.Array:
        is_key = jnp.issubdtype(a.dtype, jax.dtypes.prng_key)
        a_, b_ = (jax.random.key_data(a), jax.random.key_data(b)) if is_key else (a, b)
        m = mask.reshape(mask.shape + (1,) * (a_.ndim - 1))
        out = jnp.where(m, a_, b_)
        return jax.random.wrap_key_data(out, impl=jax.random.key_impl(a)) if is_key else out

    return jax.tree.map(one, new, old)
