"""Robustness sweeps: one policy, thousands of sampled airframes, one scenario.

:func:`run_sweep` samples ``airframes`` quadrotors from RAPTOR's domain-randomisation distribution
and ``initial_states`` initial states per airframe, then runs every episode in one vmapped
``lax.scan`` closed loop, in time segments so that a progress bar can follow. Compilation happens
ahead of time and is timed separately from the rollout (``wall_s``).
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable
from typing import Any

import jax
import numpy as np
from jax.sharding import Mesh

from jaxfly.dynamics import Airframe, sample_airframes, validate_airframe
from jaxfly.dynamics.backends import Backend, get_backend
from jaxfly.dynamics.scene import EMPTY_SCENE
from jaxfly.policy.registry import Policy, get_policy
from jaxfly.sim import rollout, sharding
from jaxfly.sim.metrics import success_mask, summarize
from jaxfly.sim.scenarios import Scenario, get_scenario

Progress = Callable[[int, int], None]  # (steps done, steps total)


@dataclasses.dataclass(frozen=True)
class SweepConfig:
    """What to sweep (the CLI's arguments).

    Attributes:
        policy: Policy registry key (``raptor``, ``cascade``).
        scenario: Scenario registry key (``recover``, ``step``, ``figure8``).
        backend: Dynamics backend registry key (``analytic``, ``mjx``).
        airframes: Number of sampled airframes.
        initial_states: Initial states (episodes) per airframe.
        seed: PRNG seed for airframes and initial states.
        checkpoint: RAPTOR checkpoint path (``None``: foundation-policy's).
        control_rate_hz: Closed-loop rate; RAPTOR supports 100 and 400.
        segment_steps: Steps per progress-bar segment (rounded to a divisor of the episode).
        devices: ``"1"``, a device count, or ``"all"`` to shard the airframe axis.
    """

    policy: str = "raptor"
    scenario: str = "recover"
    backend: str = "analytic"
    airframes: int = 4096
    initial_states: int = 1
    seed: int = 0
    checkpoint: str | None = None
    control_rate_hz: int = 100
    segment_steps: int = 50
    devices: str = "1"

    def __post_init__(self) -> None:
        if self.airframes < 1:
            raise ValueError(f"--airframes must be >= 1, got {self.airframes}")
        if self.initial_states < 1:
            raise ValueError(f"--initial-states must be >= 1, got {self.initial_states}")
        if self.segment_steps < 1:
            raise ValueError(f"segment_steps must be >= 1, got {self.segment_steps}")


@dataclasses.dataclass
class SweepResult:
    """Everything a sweep produced, on the host.

    Attributes:
        config: The sweep's configuration.
        scenario: The resolved scenario.
        summary: The ``summary.json`` dictionary.
        airframes: Host copy of the sampled airframes (leading axis N).
        episodes: Episode metrics, each of shape (N, K).
        success: Per-episode success, (N, K).
        n_steps: Closed-loop steps per episode.
        compile_s: Ahead-of-time compilation time [s].
        n_devices: Devices the airframe axis was sharded over.
    """

    config: SweepConfig
    scenario: Scenario
    summary: dict[str, Any]
    airframes: Airframe
    episodes: dict[str, np.ndarray]
    success: np.ndarray
    n_steps: int
    compile_s: float
    n_devices: int


def sample_problem(config: SweepConfig, scenario: Scenario) -> tuple[Airframe, Any]:
    """Airframes (N,) and initial states (N, K) for the config's seed, as host arrays."""
    key_airframes, key_states = jax.random.split(jax.random.key(config.seed))
    airframes = sample_airframes(key_airframes, config.airframes)
    validate_airframe(airframes)
    keys = jax.random.split(key_states, config.airframes * config.initial_states)
    keys = keys.reshape(config.airframes, config.initial_states)
    per_airframe = jax.vmap(rollout.initial_state, in_axes=(0, None, None))
    states = jax.jit(jax.vmap(per_airframe, in_axes=(0, None, 0)), static_argnums=1)(
        keys, scenario, airframes
    )
    return jax.tree_util.tree_map(np.asarray, (airframes, states))


def _build_fns(
    policy: Policy,
    backend: Backend,
    scenario: Scenario,
    world_params: Any,
    segment: int,
    mesh: Mesh,
) -> tuple[Callable, Callable, Callable]:
    """Jitted batched ``start``, ``advance`` (one segment) and ``finish``."""

    def start_one(wp: Any, airframe: Airframe, shared: Any, state: Any) -> rollout.LoopCarry:
        params = policy.bind(policy.config, shared, airframe)
        return rollout.start(policy, backend, params, wp, airframe, state)

    def advance_one(wp: Any, airframe: Airframe, shared: Any, carry: Any) -> rollout.LoopCarry:
        params = policy.bind(policy.config, shared, airframe)
        return rollout.advance(policy, backend, scenario, segment, params, wp, carry)

    def finish_one(wp: Any, airframe: Airframe, carry: Any) -> rollout.EpisodeMetrics:
        del wp, airframe
        return rollout.finish(policy, backend, scenario, carry)

    def batched(fn: Callable[..., Any], n_shared: int) -> Callable[..., Any]:
        axes = backend.in_axes(world_params)

        def per_airframe(wp: Any, airframe: Airframe, *rest: Any) -> Any:
            shared, per_episode = rest[:n_shared], rest[n_shared:]
            return jax.vmap(lambda *e: fn(wp, airframe, *shared, *e))(*per_episode)

        n_episode = 1
        in_axes = (axes, 0) + (None,) * n_shared + (0,) * n_episode
        return jax.vmap(per_airframe, in_axes=in_axes)

    # Explicit shardings: every per-drone array is split along the airframe axis, shared
    # weights are replicated, so the three programs agree on layouts (and donation works).
    batch, replicated = sharding.batch_sharding(mesh), sharding.replicated_sharding(mesh)
    world = sharding.world_shardings(mesh, backend.in_axes(world_params))
    start_b = jax.jit(
        batched(start_one, 1), in_shardings=(world, batch, replicated, batch), out_shardings=batch
    )
    advance_b = jax.jit(
        batched(advance_one, 1),
        in_shardings=(world, batch, replicated, batch),
        out_shardings=batch,
        donate_argnums=3,
    )
    finish_b = jax.jit(
        batched(finish_one, 0), in_shardings=(world, batch, batch), out_shardings=batch
    )
    return start_b, advance_b, finish_b


def _segment_length(n_steps: int, requested: int) -> int:
    """Largest divisor of ``n_steps`` not above ``requested`` (one compiled segment shape)."""
    return max(d for d in range(1, min(requested, n_steps) + 1) if n_steps % d == 0)


@dataclasses.dataclass
class EpisodeRun:
    """Episode metrics (host NumPy, each (N, K)) and timings of :func:`run_episodes`."""

    episodes: dict[str, np.ndarray]
    n_steps: int
    compile_s: float
    wall_s: float
    n_devices: int


def run_episodes(
    policy: Policy,
    shared: Any,
    backend: Backend,
    scenario: Scenario,
    airframes: Airframe,
    states: Any,
    devices: str = "1",
    segment_steps: int = 50,
    progress: Progress | None = None,
) -> EpisodeRun:
    """Flies every (airframe, initial state) pair of a host batch through the scenario.

    Args:
        policy: The policy (static) and ``shared`` its weights.
        shared: Shared policy parameters.
        backend: Dynamics backend.
        scenario: The scenario.
        airframes: Host airframes, leading axis N.
        states: Host initial states, leading axes (N, K).
        devices: ``"1"``, a count or ``"all"``: the airframe axis is sharded over them.
        segment_steps: Steps per compiled segment (progress granularity).
        progress: Called with (steps done, steps total) after every segment.

    Returns:
        Metrics for the N airframes (padding for the device count dropped) and timings.
    """
    mesh = sharding.make_mesh(sharding.resolve_devices(devices))
    n = int(np.shape(airframes.mass)[0])
    n_total = sharding.padded_size(n, mesh)
    batch = sharding.batch_sharding(mesh)
    airframes_pad = sharding.pad_leading(airframes, n_total)
    airframes_dev = sharding.place(airframes_pad, batch)
    states_dev = sharding.place(sharding.pad_leading(states, n_total), batch)
    shared_dev = sharding.place(shared, sharding.replicated_sharding(mesh))
    world_host = backend.make_params(airframes_pad, EMPTY_SCENE, 1.0 / policy.control_rate_hz)
    world_params = sharding.place(
        world_host, sharding.world_shardings(mesh, backend.in_axes(world_host))
    )
    n_steps = scenario.n_steps(policy.control_rate_hz)
    segment = _segment_length(n_steps, segment_steps)
    start_b, advance_b, finish_b = _build_fns(
        policy, backend, scenario, world_params, segment, mesh
    )

    t0 = time.perf_counter()
    start_c = start_b.lower(world_params, airframes_dev, shared_dev, states_dev).compile()
    carry_shape = jax.eval_shape(start_b, world_params, airframes_dev, shared_dev, states_dev)
    advance_c = advance_b.lower(world_params, airframes_dev, shared_dev, carry_shape).compile()
    finish_c = finish_b.lower(world_params, airframes_dev, carry_shape).compile()
    compile_s = time.perf_counter() - t0

    t0 = time.perf_counter()
    carry = start_c(world_params, airframes_dev, shared_dev, states_dev)
    for done in range(segment, n_steps + 1, segment):
        carry = advance_c(world_params, airframes_dev, shared_dev, carry)
        if progress is not None:
            jax.block_until_ready(carry.step)
            progress(done, n_steps)
    metrics = jax.block_until_ready(finish_c(world_params, airframes_dev, carry))
    wall_s = time.perf_counter() - t0
    host = sharding.to_host(metrics)
    episodes = {f.name: np.asarray(getattr(host, f.name))[:n] for f in dataclasses.fields(host)}
    return EpisodeRun(
        episodes=episodes, n_steps=n_steps, compile_s=compile_s, wall_s=wall_s, n_devices=mesh.size
    )


def run_sweep(config: SweepConfig, progress: Progress | None = None) -> SweepResult:
    """Runs the sweep; see the module docstring.

    Args:
        config: What to sweep.
        progress: Called with (steps done, steps total) after every segment.

    Raises:
        ValueError: For unknown policy, scenario, backend or device names (actionable message).
    """
    scenario = get_scenario(config.scenario)
    backend = get_backend(config.backend)
    sharding.resolve_devices(config.devices)  # fail on a bad --devices before loading anything
    policy, shared = get_policy(
        config.policy, checkpoint=config.checkpoint, control_rate_hz=config.control_rate_hz
    )
    airframes, states = sample_problem(config, scenario)
    run = run_episodes(
        policy,
        shared,
        backend,
        scenario,
        airframes,
        states,
        config.devices,
        config.segment_steps,
        progress,
    )
    n_episodes = config.airframes * config.initial_states
    summary = {
        "policy": config.policy,
        "scenario": config.scenario,
        "backend": config.backend,
        "airframes": config.airframes,
        "seed": config.seed,
        **summarize(run.episodes, scenario),
        "wall_s": run.wall_s,
        "env_steps_per_s": n_episodes * run.n_steps / run.wall_s,
    }
    return SweepResult(
        config=config,
        scenario=scenario,
        summary=summary,
        airframes=airframes,
        episodes=run.episodes,
        success=success_mask(run.episodes, scenario),
        n_steps=run.n_steps,
        compile_s=run.compile_s,
        n_devices=run.n_devices,
    )
