"""The closed loop: one ``lax.scan`` over policy then dynamics, for one drone (vmap at the edge).

The scan carries the metrics instead of the trajectory, so memory stays O(drones) however long the
episode. A state that violates the scenario's crash limits, or contains a NaN/inf, marks the
episode crashed; from then on the state is frozen at the last valid one and nothing more enters
the error accumulators. Crashed episodes report NaN errors and are excluded from error statistics
(:mod:`jaxfly.sim.metrics`), never averaged in.

The episode is split into :func:`start`, :func:`advance` (any number of steps, resumable: the
sweep runs it in segments to drive a progress bar) and :func:`finish`.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
from flax import struct

from jaxfly.dynamics import Airframe, QuadState, hover_state, sample_disturbance
from jaxfly.dynamics.backends import Backend
from jaxfly.dynamics.termination import crashed, is_nan
from jaxfly.policy.registry import Policy
from jaxfly.sim.initial_state import sample_initial_state
from jaxfly.sim.scenarios import Scenario


@struct.dataclass
class LoopCarry:
    """State of one episode between steps.

    Attributes:
        world: The backend's state.
        policy: The policy's carry.
        step: Steps taken (int32).
        crashed: Sticky crash flag.
        nonfinite: Whether the crash was a NaN/inf state.
        crash_step: Step at which the crash happened (-1: none).
        error_sum: Sum of position errors inside the tracking window (valid steps only) [m].
        error_count: Number of steps summed.
        max_error: Largest position error seen while not crashed [m].
    """

    world: Any
    policy: Any
    step: jax.Array
    crashed: jax.Array
    nonfinite: jax.Array
    crash_step: jax.Array
    error_sum: jax.Array
    error_count: jax.Array
    max_error: jax.Array


@struct.dataclass
class EpisodeMetrics:
    """Outcome of one episode (NaN errors when crashed).

    Attributes:
        crashed: Crashed (limits violated or NaN state).
        nonfinite: The crash was a NaN/inf state.
        crash_time_s: Time of the crash [s], NaN if none.
        final_error_m: Distance to the reference at the end [m].
        track_error_m: Mean distance to the reference over the tracking window [m].
        max_error_m: Largest distance to the reference before any crash [m].
    """

    crashed: jax.Array
    nonfinite: jax.Array
    crash_time_s: jax.Array
    final_error_m: jax.Array
    track_error_m: jax.Array
    max_error_m: jax.Array


def initial_state(key: jax.Array, scenario: Scenario, airframe: Airframe) -> QuadState:
    """The scenario's initial state for one airframe (random or hover at the reference start)."""
    start = scenario.reference(jnp.zeros((), airframe.mass.dtype)).position
    if scenario.initial is None:
        state = hover_state(airframe, start)
        return state.replace(disturbance_force=sample_disturbance(key, airframe))
    return sample_initial_state(key, airframe, scenario.initial, start)


def start(
    policy: Policy,
    backend: Backend,
    policy_params: Any,
    world_params: Any,
    airframe: Airframe,
    state: QuadState,
) -> LoopCarry:
    """The carry at t = 0 for one drone.

    Args:
        policy: The policy (static).
        backend: The dynamics backend (static).
        policy_params: Per-airframe policy parameters (from ``policy.bind``).
        world_params: The backend's parameters for this drone.
        airframe: This drone's airframe.
        state: Initial state.
    """
    dtype = state.position.dtype
    return LoopCarry(
        world=backend.init(world_params, state),
        policy=policy.init(policy.config, policy_params, airframe, state),
        step=jnp.zeros((), jnp.int32),
        crashed=jnp.zeros((), bool),
        nonfinite=jnp.zeros((), bool),
        crash_step=jnp.full((), -1, jnp.int32),
        error_sum=jnp.zeros((), dtype),
        error_count=jnp.zeros((), jnp.int32),
        max_error=jnp.zeros((), dtype),
    )


def _select(flag: jax.Array, a: Any, b: Any) -> Any:
    return jax.tree_util.tree_map(lambda x, y: jnp.where(flag, x, y), a, b)


def _distance(a: jax.Array, b: jax.Array) -> jax.Array:
    """``|a - b|`` of two 3-vectors, written on components (no reduction inside the fused step)."""
    d = [a[i] - b[i] for i in range(3)]
    return jnp.sqrt(d[0] * d[0] + d[1] * d[1] + d[2] * d[2])


def _loop_step(
    policy: Policy,
    backend: Backend,
    scenario: Scenario,
    dt: float,
    policy_params: Any,
    world_params: Any,
    carry: LoopCarry,
) -> LoopCarry:
    t = carry.step * dt
    quad = backend.observe(carry.world)
    policy_carry, action = policy.step(
        policy.config, policy_params, carry.policy, quad, scenario.reference(t)
    )
    world = backend.step(world_params, carry.world, action)
    quad = backend.observe(world)
    bad = crashed(quad, scenario.limits)
    newly = bad & ~carry.crashed
    now_crashed = carry.crashed | bad
    # Freeze at the last valid state so NaNs never propagate into later steps or metrics.
    world = _select(now_crashed, carry.world, world)
    policy_carry = _select(now_crashed, carry.policy, policy_carry)
    t_next = t + dt
    error = _distance(quad.position, scenario.reference(t_next).position)
    counted = ~now_crashed & (t_next >= scenario.track_from_s - 0.5 * dt)
    return LoopCarry(
        world=world,
        policy=policy_carry,
        step=carry.step + 1,
        crashed=now_crashed,
        nonfinite=carry.nonfinite | (newly & is_nan(quad)),
        crash_step=jnp.where(newly, carry.step + 1, carry.crash_step),
        error_sum=carry.error_sum + jnp.where(counted, error, 0.0),
        error_count=carry.error_count + counted.astype(jnp.int32),
        max_error=jnp.where(now_crashed, carry.max_error, jnp.maximum(carry.max_error, error)),
    )


def advance(
    policy: Policy,
    backend: Backend,
    scenario: Scenario,
    n_steps: int,
    policy_params: Any,
    world_params: Any,
    carry: LoopCarry,
    unroll: int = 1,
) -> LoopCarry:
    """Runs ``n_steps`` closed-loop steps (one ``lax.scan``, ``unroll`` steps per trip)."""
    dt = 1.0 / policy.control_rate_hz

    def body(c: LoopCarry, _: None) -> tuple[LoopCarry, None]:
        return _loop_step(policy, backend, scenario, dt, policy_params, world_params, c), None

    carry, _ = jax.lax.scan(body, carry, None, length=n_steps, unroll=unroll)
    return carry


def _rows(x: jax.Array) -> list[jax.Array]:
    """A batch-last array ``(*shape, N)`` as its ``prod(shape)`` rows of shape ``(N,)``."""
    flat = x.reshape(-1, x.shape[-1])
    return [flat[i] for i in range(flat.shape[0])]


def scan_rows(step: Callable[[Any], Any], carry: Any, n_steps: int, unroll: int = 1) -> Any:
    """``n_steps`` of ``carry = step(carry)`` for a *batched, batch-last* carry.

    The loop carries every component of every leaf as its own ``(N,)`` vector (a leaf
    ``(3, N)`` travels as three), so every value the fused step reads or writes has one shape:
    XLA can then emit the whole step, policy, dynamics and metrics, as one multi-output
    elementwise loop, with no per-leaf kernels and no stacking in between
    (``docs/benchmarks.md``, where the time goes). Same values as a plain ``lax.scan``.

    Args:
        step: The batched step ``carry -> carry`` (batch axis last on every leaf).
        carry: The batched carry.
        n_steps: Steps (static).
        unroll: Steps per loop trip (static): more lets XLA fuse consecutive steps.
    """
    leaves, treedef = jax.tree_util.tree_flatten(carry)
    shapes = [x.shape for x in leaves]
    if any(x.ndim == 0 for x in leaves):
        raise ValueError("scan_rows needs a batched carry (a batch axis on every leaf)")

    def split(tree: Any) -> list[jax.Array]:
        return [row for x in jax.tree_util.tree_leaves(tree) for row in _rows(x)]

    def join(rows: list[jax.Array]) -> Any:
        out, at = [], 0
        for shape in shapes:
            count = math.prod(shape[:-1])
            out.append(jnp.stack(rows[at : at + count]).reshape(shape))
            at += count
        return jax.tree_util.tree_unflatten(treedef, out)

    def body(rows: list[jax.Array], _: None) -> tuple[list[jax.Array], None]:
        return split(step(join(rows))), None

    rows, _ = jax.lax.scan(body, split(carry), None, length=n_steps, unroll=unroll)
    return join(rows)


def advance_batch_last(
    policy: Policy,
    backend: Backend,
    scenario: Scenario,
    n_steps: int,
    shared_params: Any,
    world_params: Any,
    world_axes: Any,
    airframes: Airframe,
    carry: LoopCarry,
    unroll: int = 1,
) -> LoopCarry:
    """:func:`advance` for a whole batch laid out batch-last (the sweep's fast path).

    Same closed loop as ``vmap(advance)``; the scan runs outside the vmapped step, over the rows
    of the carry (:func:`scan_rows`).

    Args:
        policy: The policy (static); its shared parameters are bound per drone inside the step.
        backend: The dynamics backend (static).
        scenario: The scenario (static).
        n_steps: Steps (static).
        shared_params: The policy's shared parameters (unbatched).
        world_params: The backend's batched parameters.
        world_axes: Their vmap axes (-1 batched, ``None`` shared).
        airframes: The batched airframes (batch axis last).
        carry: The batched carry (batch axis last).
        unroll: Steps per loop trip (static).
    """
    dt = 1.0 / policy.control_rate_hz

    def one(wp: Any, airframe: Airframe, c: LoopCarry) -> LoopCarry:
        params = policy.bind(policy.config, shared_params, airframe)
        return _loop_step(policy, backend, scenario, dt, params, wp, c)

    batched = jax.vmap(one, in_axes=(world_axes, -1, -1), out_axes=-1)
    return scan_rows(lambda c: batched(world_params, airframes, c), carry, n_steps, unroll)


def finish(
    policy: Policy, backend: Backend, scenario: Scenario, carry: LoopCarry
) -> EpisodeMetrics:
    """Episode metrics from the final carry."""
    dt = 1.0 / policy.control_rate_hz
    quad = backend.observe(carry.world)
    final = _distance(quad.position, scenario.reference(carry.step * dt).position)
    nan = jnp.full_like(final, jnp.nan)
    track = carry.error_sum / jnp.maximum(carry.error_count, 1)
    return EpisodeMetrics(
        crashed=carry.crashed,
        nonfinite=carry.nonfinite,
        crash_time_s=jnp.where(carry.crashed, carry.crash_step * dt, nan),
        final_error_m=jnp.where(carry.crashed, nan, final),
        track_error_m=jnp.where(carry.crashed, nan, track),
        max_error_m=carry.max_error,
    )


def episode(
    policy: Policy,
    backend: Backend,
    scenario: Scenario,
    shared_params: Any,
    world_params: Any,
    airframe: Airframe,
    state: QuadState,
) -> EpisodeMetrics:
    """A whole episode for one drone: bind, start, advance for the scenario's duration, finish."""
    policy_params = policy.bind(policy.config, shared_params, airframe)
    carry = start(policy, backend, policy_params, world_params, airframe, state)
    carry = advance(
        policy,
        backend,
        scenario,
        scenario.n_steps(policy.control_rate_hz),
        policy_params,
        world_params,
        carry,
    )
    return finish(policy, backend, scenario, carry)
