"""Robustness sweeps: one or more policies, thousands of sampled airframes, one scenario.

:func:`run_sweep` samples ``airframes`` quadrotors from RAPTOR's domain-randomisation distribution
and ``initial_states`` initial states per airframe, then runs every episode in one vmapped
``lax.scan`` closed loop, in time segments so that a progress bar can follow. Compilation happens
ahead of time and is timed separately from the rollout (``wall_s``). With several policies
(:mod:`jaxfly.policy.spec`) each flies the same airframes from the same initial states.
"""

from __future__ import annotations

import dataclasses
import functools
import time
from collections.abc import Callable
from typing import Any

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from jaxfly.dynamics import Airframe, crazyflie, sample_airframes, validate_airframe
from jaxfly.dynamics.backends import Backend, get_backend
from jaxfly.dynamics.geometry import EMPTY
from jaxfly.policy.registry import Policy
from jaxfly.policy.spec import load_policies
from jaxfly.sim import rollout, sharding
from jaxfly.sim.metrics import success_mask, summarize
from jaxfly.sim.scenarios import Scenario, get_scenario

Progress = Callable[[int, int], None]  # (steps done, steps total)
# Closed-loop steps per loop trip and drone-axis layout on a GPU (measured: docs/benchmarks.md;
# one H200, 1,048,576 airframes: two steps per trip 9.90e8 policy steps/s, one 9.30e8, four 9.74e8).
GPU_UNROLL = 2
GPU_LAYOUT = "first"
LAYOUTS = ("auto", "first", "last")


@dataclasses.dataclass(frozen=True)
class SweepConfig:
    """What to sweep (the CLI's arguments).

    Attributes:
        policy: The policy or policies (:func:`jaxfly.policy.spec.load_policies`): a SPEC, a
            comma-separated list of SPECs (``raptor,cascade``, a ``.h5`` checkpoint,
            ``module:function``), a ``Policy`` or ``(Policy, params)``, or a list of these.
        scenario: Scenario registry key (``recover``, ``step``, ``figure8``).
        backend: Dynamics backend registry key (``analytic``, ``mjx``).
        airframes: Number of sampled airframes.
        initial_states: Initial states (episodes) per airframe.
        seed: PRNG seed for airframes and initial states.
        checkpoint: RAPTOR checkpoint path (``None``: foundation-policy's).
        control_rate_hz: Closed-loop rate; RAPTOR supports 100 and 400.
        segment_steps: Steps per progress-bar segment (rounded to a divisor of the episode).
        devices: ``"1"``, a device count, or ``"all"`` to shard the airframe axis.
        network: RAPTOR's network evaluation (``auto``, ``dense``, ``unrolled``; same outputs,
            see :class:`jaxfly.policy.raptor.RaptorConfig`).
        unroll: Closed-loop steps per loop trip (None: the platform's default).
        layout: Where the drone axis sits in the closed loop: ``first``, ``last`` (batch-last:
            the analytic model's fastest layout on a CPU) or ``auto`` (the platform's best).
    """

    policy: Any = "raptor"
    scenario: str = "recover"
    backend: str = "analytic"
    airframes: int = 4096
    initial_states: int = 1
    seed: int = 0
    checkpoint: str | None = None
    control_rate_hz: int = 100
    segment_steps: int = 50
    devices: str = "1"
    network: str = "auto"
    unroll: int | None = None
    layout: str = "auto"

    def __post_init__(self) -> None:
        if self.airframes < 1:
            raise ValueError(f"--airframes must be >= 1, got {self.airframes}")
        if self.initial_states < 1:
            raise ValueError(f"--initial-states must be >= 1, got {self.initial_states}")
        if self.segment_steps < 1:
            raise ValueError(f"segment_steps must be >= 1, got {self.segment_steps}")
        if self.layout not in LAYOUTS:
            raise ValueError(f"layout must be one of {LAYOUTS}, got {self.layout!r}")
        if self.unroll is not None and self.unroll < 1:
            raise ValueError(f"unroll must be >= 1, got {self.unroll}")


@dataclasses.dataclass
class PolicyRun:
    """One policy's episodes in a sweep.

    Attributes:
        summary: Its metrics (:func:`jaxfly.sim.metrics.summarize`), ``wall_s`` and
            ``env_steps_per_s``.
        episodes: Episode metrics, each of shape (N, K).
        success: Per-episode success, (N, K).
        compile_s: Ahead-of-time compilation time [s].
    """

    summary: dict[str, Any]
    episodes: dict[str, np.ndarray]
    success: np.ndarray
    compile_s: float


@dataclasses.dataclass
class SweepResult:
    """Everything a sweep produced, on the host.

    Attributes:
        config: The sweep's configuration.
        scenario: The resolved scenario.
        summary: The ``summary.json`` dictionary: the first policy's metrics at the top level
            and every policy's under ``policies`` (by label).
        airframes: Host copy of the sampled airframes (leading axis N).
        episodes: The first policy's episode metrics, each of shape (N, K).
        success: The first policy's per-episode success, (N, K).
        n_steps: Closed-loop steps per episode.
        compile_s: The first policy's ahead-of-time compilation time [s].
        n_devices: Devices the airframe axis was sharded over.
        runs: Every policy's run, by label, in the order given.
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
    runs: dict[str, PolicyRun] = dataclasses.field(default_factory=dict)


# The sampling program runs once per sweep: LLVM's optimisations would cost more time than they
# save (the 4096-airframe sampler compiles ~5x faster at level 0; the samples are the same draws).
_SAMPLER_OPTIONS = {"xla_backend_optimization_level": 0}


def _sample(
    key: jax.Array, nominal: Airframe, scenario: Scenario, n: int, k: int
) -> tuple[Airframe, Any]:
    key_airframes, key_states = jax.random.split(key)
    airframes = sample_airframes(key_airframes, n, nominal=nominal)
    keys = jax.random.split(key_states, n * k).reshape(n, k)
    per_airframe = jax.vmap(rollout.initial_state, in_axes=(0, None, None))
    return airframes, jax.vmap(per_airframe, in_axes=(0, None, 0))(keys, scenario, airframes)


def sample_problem(config: SweepConfig, scenario: Scenario) -> tuple[Airframe, Any]:
    """Airframes (N,) and initial states (N, K) for the config's seed, as host arrays.

    One program (airframes and states), compiled without LLVM's optimisations on a CPU.
    """
    sampler = jax.jit(_sample, static_argnums=(2, 3, 4))
    args = (jax.random.key(config.seed), crazyflie(), scenario, config.airframes)
    lowered = sampler.lower(*args, config.initial_states)
    on_cpu = jax.devices()[0].platform == "cpu"
    compiled = lowered.compile(_SAMPLER_OPTIONS if on_cpu else None)
    airframes, states = jax.tree_util.tree_map(np.asarray, compiled(args[0], args[1]))
    validate_airframe(airframes)
    return airframes, states


def _layout_shardings(mesh: Mesh, tree: Any, axis: int) -> Any:
    """Per-leaf shardings that split each leaf's drone axis (``axis``: 0 or -1) over the mesh."""

    def one(x: Any) -> NamedSharding:
        spec: list[str | None] = [None] * len(x.shape)
        spec[axis] = sharding.AXIS
        return NamedSharding(mesh, PartitionSpec(*spec))

    return jax.tree_util.tree_map(one, tree)


def _build_fns(
    policy: Policy,
    backend: Backend,
    scenario: Scenario,
    segment: int,
    unroll: int,
    mesh: Mesh,
    args: tuple[Any, Any, Any, Any],
    world_axes: Any,
    axis: int,
) -> tuple[Callable, Callable, Callable, tuple]:
    """Jitted batched ``start``, ``advance`` (one segment), ``finish``, and the inputs' shardings.

    ``args`` are ``(world params, airframes, shared policy params, initial states)`` (arrays or
    shapes), every per-drone leaf with its drone axis at ``axis`` (-1 for batch-last backends).
    """

    def start_one(wp: Any, airframe: Airframe, shared: Any, state: Any) -> rollout.LoopCarry:
        params = policy.bind(policy.config, shared, airframe)
        return rollout.start(policy, backend, params, wp, airframe, state)

    def advance_first(wp: Any, airframe: Airframe, shared: Any, carry: Any) -> rollout.LoopCarry:
        params = policy.bind(policy.config, shared, airframe)
        return rollout.advance(policy, backend, scenario, segment, params, wp, carry, unroll)

    def advance_last(wp: Any, airframes: Airframe, shared: Any, carry: Any) -> rollout.LoopCarry:
        return rollout.advance_batch_last(
            policy, backend, scenario, segment, shared, wp, world_axes, airframes, carry, unroll
        )

    def finish_one(carry: Any) -> rollout.EpisodeMetrics:
        return rollout.finish(policy, backend, scenario, carry)

    per_drone = (world_axes, axis, None, axis)
    start_v = jax.vmap(start_one, in_axes=per_drone, out_axes=axis)
    advance_v = advance_last if axis == -1 else jax.vmap(advance_first, in_axes=per_drone)
    finish_v = jax.vmap(finish_one, in_axes=axis, out_axes=axis)

    # Explicit shardings: every per-drone array is split along its drone axis, shared weights
    # are replicated, so the three programs agree on layouts (and donation works).
    world, airframes, shared, states = args
    replicated = sharding.replicated_sharding(mesh)
    world_s = jax.tree_util.tree_map(
        lambda a, x: replicated if a is None else _layout_shardings(mesh, x, axis),
        world_axes,
        world,
        is_leaf=lambda a: a is None,
    )
    drone = functools.partial(_layout_shardings, mesh, axis=axis)
    carry = jax.eval_shape(start_v, *args)
    metrics = jax.eval_shape(finish_v, carry)
    inputs = (world_s, drone(airframes), replicated)
    start_b = jax.jit(start_v, in_shardings=(*inputs, drone(states)), out_shardings=drone(carry))
    advance_b = jax.jit(
        advance_v,
        in_shardings=(*inputs, drone(carry)),
        out_shardings=drone(carry),
        donate_argnums=3,
    )
    finish_b = jax.jit(finish_v, in_shardings=(drone(carry),), out_shardings=drone(metrics))
    return start_b, advance_b, finish_b, (*inputs, drone(states))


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


def _to_layout(tree: Any, axis: int) -> Any:
    """Host arrays with the drone axis first, moved to ``axis`` (contiguous NumPy)."""
    if axis == 0:
        return tree
    return jax.tree_util.tree_map(lambda x: np.ascontiguousarray(np.moveaxis(x, 0, axis)), tree)


def default_unroll() -> int:
    """Closed-loop steps per loop trip for this platform (see ``docs/benchmarks.md``)."""
    return GPU_UNROLL if jax.devices()[0].platform == "gpu" else 1


def batch_axis(backend: Backend, layout: str = "auto") -> int:
    """The drone axis of the closed loop: 0 (first) or -1 (last) for ``layout``.

    ``auto``: :data:`GPU_LAYOUT` on a GPU; elsewhere the backend's preference (batch-last for
    the analytic model, whose scalar step runs fastest so on a CPU).
    """
    if layout == "auto":
        if jax.devices()[0].platform == "gpu" and backend.batch_axis == -1:
            layout = GPU_LAYOUT
        else:
            return backend.batch_axis
    return -1 if layout == "last" else 0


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
    unroll: int | None = None,
    layout: str = "auto",
) -> EpisodeRun:
    """Flies every (airframe, initial state) pair of a host batch through the scenario.

    The N x K episodes are flown as one batch of N K drones (each airframe repeated K times),
    laid out the way the backend steps fastest (batch-last for the analytic model).

    Args:
        policy: The policy (static) and ``shared`` its weights.
        shared: Shared policy parameters.
        backend: Dynamics backend.
        scenario: The scenario.
        airframes: Host airframes, leading axis N.
        states: Host initial states, leading axes (N, K).
        devices: ``"1"``, a count or ``"all"``: the drone axis is sharded over them.
        segment_steps: Steps per compiled segment (progress granularity).
        progress: Called with (steps done, steps total) after every segment.
        unroll: Closed-loop steps per loop trip (None: :func:`default_unroll`).
        layout: The drone axis's place (:func:`batch_axis`; ``last`` needs a backend that
            steps in either layout, as the analytic one does).

    Returns:
        Metrics for the N airframes (padding for the device count dropped) and timings.
    """
    mesh = sharding.make_mesh(sharding.resolve_devices(devices))
    axis = batch_axis(backend, layout)
    unroll = default_unroll() if unroll is None else unroll
    n = int(np.shape(airframes.mass)[0])
    k = int(np.shape(states.position)[1])
    drones = sharding.padded_size(n * k, mesh)
    per_episode = jax.tree_util.tree_map(lambda x: np.repeat(np.asarray(x), k, axis=0), airframes)
    per_episode = sharding.pad_leading(per_episode, drones)
    flat_states = jax.tree_util.tree_map(
        lambda x: np.asarray(x).reshape(n * k, *np.shape(x)[2:]), states
    )
    flat_states = sharding.pad_leading(flat_states, drones)
    world_host = backend.make_params(per_episode, EMPTY, 1.0 / policy.control_rate_hz)
    world_axes = jax.tree_util.tree_map(
        lambda a: None if a is None else axis,
        backend.in_axes(world_host),
        is_leaf=lambda a: a is None,
    )
    world_host = jax.tree_util.tree_map(
        lambda a, x: x if a is None else _to_layout(np.asarray(x), axis),
        world_axes,
        world_host,
        is_leaf=lambda a: a is None,
    )
    host = (world_host, _to_layout(per_episode, axis), shared, _to_layout(flat_states, axis))
    n_steps = scenario.n_steps(policy.control_rate_hz)
    segment = _segment_length(n_steps, segment_steps)
    start_b, advance_b, finish_b, shardings = _build_fns(
        policy, backend, scenario, segment, unroll, mesh, host, world_axes, axis
    )
    world_params, airframes_dev, shared_dev, states_dev = (
        sharding.place(x, s) for x, s in zip(host, shardings, strict=True)
    )

    t0 = time.perf_counter()
    start_c = start_b.lower(world_params, airframes_dev, shared_dev, states_dev).compile()
    carry_shape = jax.eval_shape(start_b, world_params, airframes_dev, shared_dev, states_dev)
    advance_c = advance_b.lower(world_params, airframes_dev, shared_dev, carry_shape).compile()
    finish_c = finish_b.lower(carry_shape).compile()
    compile_s = time.perf_counter() - t0

    t0 = time.perf_counter()
    carry = start_c(world_params, airframes_dev, shared_dev, states_dev)
    for done in range(segment, n_steps + 1, segment):
        carry = advance_c(world_params, airframes_dev, shared_dev, carry)
        if progress is not None:
            jax.block_until_ready(carry.step)
            progress(done, n_steps)
    metrics = jax.block_until_ready(finish_c(carry))
    wall_s = time.perf_counter() - t0
    host_metrics = sharding.to_host(metrics)
    episodes = {
        f.name: np.asarray(getattr(host_metrics, f.name))[: n * k].reshape(n, k)
        for f in dataclasses.fields(host_metrics)
    }
    return EpisodeRun(
        episodes=episodes, n_steps=n_steps, compile_s=compile_s, wall_s=wall_s, n_devices=mesh.size
    )


def _offset(progress: Progress | None, i: int, count: int) -> Progress | None:
    """The i-th of ``count`` runs' progress as a share of all of them (one bar for the sweep)."""
    if progress is None:
        return None
    return lambda done, total: progress(i * total + done, count * total)


def _with_network(policies: list, network: str) -> list:
    """RAPTOR-style policies with their network evaluation set (``auto`` leaves them)."""
    if network == "auto":
        return policies
    if not any(hasattr(p.config, "network") for _, p, _ in policies):
        raise ValueError(f"--network applies to raptor only, not {[n for n, _, _ in policies]}")
    return [
        (label, dataclasses.replace(p, config=dataclasses.replace(p.config, network=network)), w)
        if hasattr(p.config, "network")
        else (label, p, w)
        for label, p, w in policies
    ]


def run_sweep(config: SweepConfig, progress: Progress | None = None) -> SweepResult:
    """Runs the sweep; see the module docstring.

    Args:
        config: What to sweep.
        progress: Called with (steps done, steps total) after every segment (of every policy's
            run, in turn).

    Raises:
        ValueError: For unknown policy, scenario, backend or device names (actionable message).
    """
    scenario = get_scenario(config.scenario)
    backend = get_backend(config.backend)
    sharding.resolve_devices(config.devices)  # fail on a bad --devices before loading anything
    policies = load_policies(
        config.policy, checkpoint=config.checkpoint, control_rate_hz=config.control_rate_hz
    )
    policies = _with_network(policies, config.network)
    airframes, states = sample_problem(config, scenario)
    runs = {}
    for i, (label, policy, shared) in enumerate(policies):
        run = run_episodes(
            policy, shared, backend, scenario, airframes, states, config.devices,
            config.segment_steps, _offset(progress, i, len(policies)), config.unroll,
            config.layout,
        )  # fmt: skip
        n_episodes = config.airframes * config.initial_states
        summary = {
            **summarize(run.episodes, scenario),
            "wall_s": run.wall_s,
            "env_steps_per_s": n_episodes * run.n_steps / run.wall_s,
        }
        success = success_mask(run.episodes, scenario)
        runs[label] = PolicyRun(summary, run.episodes, success, run.compile_s)
    first = runs[policies[0][0]]
    summary = {
        "policy": ",".join(runs),
        "scenario": config.scenario,
        "backend": config.backend,
        "airframes": config.airframes,
        "seed": config.seed,
        **first.summary,
        "policies": {label: r.summary for label, r in runs.items()},
    }
    return SweepResult(
        config=config,
        scenario=scenario,
        summary=summary,
        airframes=airframes,
        episodes=first.episodes,
        success=first.success,
        n_steps=run.n_steps,
        compile_s=first.compile_s,
        n_devices=run.n_devices,
        runs=runs,
    )
