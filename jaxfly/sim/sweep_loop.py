"""The sweep's closed loop: three programs compiled from shapes, then flown on host batches.

:func:`compile_episodes` builds and compiles the batched ``start``, ``advance`` (one time segment)
and ``finish`` programs for a batch *shape*, so a caller can compile them while it is still
sampling the airframes (``jaxfly.sim.sweep`` does, on a first run the two compiles overlap);
:func:`fly_episodes` flies host airframes and initial states of that shape through them;
:func:`run_episodes` does both. Every per-drone array is sharded along its drone axis, laid out
where the backend steps fastest (batch-last for the analytic model on a CPU).
"""

from __future__ import annotations

import dataclasses
import functools
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from typing import Any

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from jaxfly import program_cache
from jaxfly.dynamics import Airframe
from jaxfly.dynamics.backends import Backend
from jaxfly.dynamics.geometry import EMPTY
from jaxfly.policy.registry import Policy
from jaxfly.sim import rollout, sharding
from jaxfly.sim.scenarios import Scenario

Progress = Callable[[int, int], None]  # (steps done, steps total)
# Closed-loop steps per loop trip and drone-axis layout on a GPU (measured: docs/benchmarks.md;
# one H200, 1,048,576 airframes: two steps per trip 9.90e8 policy steps/s, one 9.30e8, four 9.74e8).
GPU_UNROLL = 2
GPU_LAYOUT = "first"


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

    inputs = _input_shardings(mesh, args, world_axes, axis)[:3]
    drone = functools.partial(_layout_shardings, mesh, axis=axis)
    carry = jax.eval_shape(start_v, *args)
    metrics = jax.eval_shape(finish_v, carry)
    states = args[3]
    start_b = jax.jit(start_v, in_shardings=(*inputs, drone(states)), out_shardings=drone(carry))
    advance_b = jax.jit(
        advance_v,
        in_shardings=(*inputs, drone(carry)),
        out_shardings=drone(carry),
        donate_argnums=3,
    )
    finish_b = jax.jit(finish_v, in_shardings=(drone(carry),), out_shardings=drone(metrics))
    return start_b, advance_b, finish_b, (*inputs, drone(states))


def _input_shardings(mesh: Mesh, args: tuple, world_axes: Any, axis: int) -> tuple:
    """Shardings of ``(world params, airframes, shared, states)``.

    Explicit shardings: every per-drone array is split along its drone axis, shared weights
    are replicated, so the three programs agree on layouts (and donation works).
    """
    world, airframes, _, states = args
    replicated = sharding.replicated_sharding(mesh)
    world_s = jax.tree_util.tree_map(
        lambda a, x: replicated if a is None else _layout_shardings(mesh, x, axis),
        world_axes,
        world,
        is_leaf=lambda a: a is None,
    )
    drone = functools.partial(_layout_shardings, mesh, axis=axis)
    return world_s, drone(airframes), replicated, drone(states)


def _segment_length(n_steps: int, requested: int) -> int:
    """Largest divisor of ``n_steps`` not above ``requested`` (one compiled segment shape)."""
    return max(d for d in range(1, min(requested, n_steps) + 1) if n_steps % d == 0)


def _to_layout(tree: Any, axis: int) -> Any:
    """Host arrays with the drone axis first, moved to ``axis`` (contiguous NumPy)."""
    if axis == 0:
        return tree
    return jax.tree_util.tree_map(lambda x: np.ascontiguousarray(np.moveaxis(x, 0, axis)), tree)


@dataclasses.dataclass
class EpisodeRun:
    """Episode metrics (host NumPy, each (N, K)) and timings of :func:`run_episodes`.

    ``programs_loaded``: the compiled programs came from :mod:`jaxfly.program_cache`.
    """

    episodes: dict[str, np.ndarray]
    n_steps: int
    compile_s: float
    wall_s: float
    n_devices: int
    programs_loaded: bool = False


@dataclasses.dataclass
class EpisodePrograms:
    """The compiled closed loop for N airframes x K initial states (:func:`compile_episodes`).

    Attributes:
        policy: The policy the programs fly, ``shared`` its weights.
        shared: Shared policy parameters.
        backend: The dynamics backend.
        n: Airframes; ``k`` initial states per airframe.
        k: Initial states per airframe.
        n_steps: Closed-loop steps per episode; ``segment`` steps per ``advance`` call.
        segment: Steps per ``advance`` call.
        axis: The drone axis (0 or -1).
        mesh: The devices the drone axis is sharded over; ``drones`` the padded batch.
        drones: N K rounded up to the mesh size.
        world_axes: The backend parameters' vmap axes.
        start: Compiled ``start``; ``advance`` and ``finish`` likewise.
        advance: Compiled ``advance`` (one segment, donates the carry).
        finish: Compiled ``finish``.
        shardings: Shardings of ``(world params, airframes, shared, initial states)``.
        inputs: The input shapes the programs were compiled for (checked when flying).
        compile_s: Tracing and compile time [s] (loading time where ``loaded``).
        loaded: The programs came from :mod:`jaxfly.program_cache` (nothing was traced).
    """

    policy: Policy
    shared: Any
    backend: Backend
    n: int
    k: int
    n_steps: int
    segment: int
    axis: int
    mesh: Mesh
    drones: int
    world_axes: Any
    start: Any
    advance: Any
    finish: Any
    shardings: tuple
    inputs: Any
    compile_s: float
    loaded: bool = False


def _host_inputs(
    policy: Policy, shared: Any, backend: Backend, airframes: Airframe, states: Any,
    drones: int, axis: int,
) -> tuple[tuple, Any]:  # fmt: skip
    """The loop's inputs on the host and the world parameters' vmap axes.

    ``(world params, airframes, shared, states)`` in the loop's layout: each airframe repeated K
    times, everything padded to ``drones``.
    """
    k = int(np.shape(states.position)[1])
    n = int(np.shape(airframes.mass)[0])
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
    return host, world_axes


def _shapes(tree: Any) -> Any:
    """The tree's structure and each leaf's host shape and dtype (what a compile depends on)."""
    leaves, treedef = jax.tree_util.tree_flatten(tree)
    return treedef, [(np.shape(x), np.asarray(x).dtype) for x in leaves]


@dataclasses.dataclass
class _Batch:
    """A host batch laid out for the loop: its inputs and where they go."""

    host: tuple
    world_axes: Any
    mesh: Mesh
    axis: int
    n: int
    k: int
    drones: int


def _batch(
    policy: Policy, shared: Any, backend: Backend, airframes: Airframe, states: Any,
    devices: str, layout: str,
) -> _Batch:  # fmt: skip
    mesh = sharding.make_mesh(sharding.resolve_devices(devices))
    axis = batch_axis(backend, layout)
    n = int(np.shape(airframes.mass)[0])
    k = int(np.shape(states.position)[1])
    drones = sharding.padded_size(n * k, mesh)
    host, world_axes = _host_inputs(policy, shared, backend, airframes, states, drones, axis)
    return _Batch(host, world_axes, mesh, axis, n, k, drones)


def _avals(tree: Any, shardings: Any) -> Any:
    """What :func:`jaxfly.sim.sharding.place` makes of host ``tree``, as shapes only."""

    def aval(x: Any, s: NamedSharding) -> jax.ShapeDtypeStruct:
        dtype = jax.dtypes.canonicalize_dtype(np.asarray(x).dtype)
        return jax.ShapeDtypeStruct(np.shape(x), dtype, sharding=s)

    if isinstance(shardings, NamedSharding):  # one sharding for the whole tree, as place takes
        return jax.tree_util.tree_map(lambda x: aval(x, shardings), tree)
    return jax.tree_util.tree_map(aval, tree, shardings)


def _loop_key(
    batch: _Batch, policy: Policy, backend: Backend, scenario: Scenario, segment: int,
    unroll: int,
) -> str | None:  # fmt: skip
    """The closed loop's :mod:`jaxfly.program_cache` key: everything its three programs use.

    None (never kept) for a backend whose programs hold parameter values (MJX's model).
    """
    if not backend.shape_only_params:
        return None
    treedef, leaves = _shapes(batch.host)
    mesh = (batch.mesh.axis_names, [d.id for d in batch.mesh.devices.flat])
    return program_cache.key(
        "sweep-loop", policy, backend, scenario, segment, unroll, batch.axis, mesh,
        str(treedef), leaves, str(jax.tree_util.tree_structure(batch.world_axes)),
        jax.tree_util.tree_leaves(batch.world_axes, is_leaf=lambda a: a is None),
    )  # fmt: skip


def _compile(
    batch: _Batch, policy: Policy, shared: Any, backend: Backend, scenario: Scenario,
    segment_steps: int, unroll: int | None,
) -> EpisodePrograms:  # fmt: skip
    t0 = time.perf_counter()
    unroll = default_unroll() if unroll is None else unroll
    n_steps = scenario.n_steps(policy.control_rate_hz)
    segment = _segment_length(n_steps, segment_steps)
    entry = _loop_key(batch, policy, backend, scenario, segment, unroll)
    loaded = program_cache.load(entry, list(batch.mesh.devices.flat))
    if loaded is not None:
        (start_c, advance_c, finish_c), _ = loaded
        shardings = _input_shardings(batch.mesh, batch.host, batch.world_axes, batch.axis)
    else:
        start_c, advance_c, finish_c, shardings, arg_shapes = _compile_programs(
            batch, policy, backend, scenario, segment, unroll, entry
        )
        devices = list(batch.mesh.devices.flat)
        programs = [start_c, advance_c, finish_c]
        program_cache.store(entry, programs, arg_shapes=arg_shapes, devices=devices)
    return EpisodePrograms(
        policy=policy, shared=shared, backend=backend, n=batch.n, k=batch.k, n_steps=n_steps,
        segment=segment, axis=batch.axis, mesh=batch.mesh, drones=batch.drones,
        world_axes=batch.world_axes, start=start_c, advance=advance_c, finish=finish_c,
        shardings=shardings, inputs=_shapes(batch.host), compile_s=time.perf_counter() - t0,
        loaded=loaded is not None,
    )  # fmt: skip


def _compile_programs(
    batch: _Batch, policy: Policy, backend: Backend, scenario: Scenario, segment: int,
    unroll: int, entry: str | None = None,
) -> tuple[Any, Any, Any, tuple, list]:  # fmt: skip
    """Traces and compiles ``start``, ``advance`` and ``finish``.

    Returns the three, the inputs' shardings, and each program's argument shapes. ``entry``:
    their :mod:`jaxfly.program_cache` key (compiled afresh where they will be kept).
    """
    compile_ = functools.partial(program_cache.compile_for, entry)
    start_b, advance_b, finish_b, shardings = _build_fns(
        policy, backend, scenario, segment, unroll, batch.mesh, batch.host, batch.world_axes,
        batch.axis,
    )  # fmt: skip
    # Lowered on shapes: nothing is transferred to compile.
    args = tuple(_avals(x, s) for x, s in zip(batch.host, shardings, strict=True))
    carry = jax.eval_shape(start_b, *args)
    start_l = start_b.lower(*args)
    finish_l = finish_b.lower(carry)
    with ThreadPoolExecutor(max_workers=1) as pool:
        side = pool.submit(lambda: (compile_(start_l), compile_(finish_l)))
        advance_c = compile_(advance_b.lower(*args[:3], carry))
        start_c, finish_c = side.result()
    arg_shapes = [args, (*args[:3], carry), (carry,)]
    return start_c, advance_c, finish_c, shardings, arg_shapes


def compile_episodes(
    policy: Policy,
    shared: Any,
    backend: Backend,
    scenario: Scenario,
    airframes: Airframe,
    states: Any,
    devices: str = "1",
    segment_steps: int = 50,
    unroll: int | None = None,
    layout: str = "auto",
) -> EpisodePrograms:
    """Compiles the closed loop for batches shaped like ``airframes`` (N,) and ``states`` (N, K).

    Where the backend's parameters are shape-only (``Backend.shape_only_params``), only the
    shapes, dtypes and pytree structure of the two are used: stand-ins (e.g. a nominal airframe
    repeated N times, zero states) compile the programs the sampled batch flies. The
    ``start`` and ``finish`` programs compile in a worker thread beside ``advance`` (XLA
    releases the interpreter lock while it compiles).

    Args:
        policy: The policy (static) and ``shared`` its weights.
        shared: Shared policy parameters.
        backend: Dynamics backend.
        scenario: The scenario.
        airframes: Host airframes (or stand-ins), leading axis N.
        states: Host initial states (or stand-ins), leading axes (N, K).
        devices: ``"1"``, a count or ``"all"``: the drone axis is sharded over them.
        segment_steps: Steps per compiled segment (progress granularity).
        unroll: Closed-loop steps per loop trip (None: :func:`default_unroll`).
        layout: The drone axis's place (:func:`batch_axis`).
    """
    batch = _batch(policy, shared, backend, airframes, states, devices, layout)
    return _compile(batch, policy, shared, backend, scenario, segment_steps, unroll)


def fly_episodes(
    programs: EpisodePrograms, airframes: Airframe, states: Any, progress: Progress | None = None
) -> EpisodeRun:
    """Flies every (airframe, initial state) pair of a host batch through compiled programs.

    Args:
        programs: From :func:`compile_episodes`, for this batch's shapes.
        airframes: Host airframes, leading axis N.
        states: Host initial states, leading axes (N, K).
        progress: Called with (steps done, steps total) after every segment.

    Raises:
        ValueError: If the batch is not shaped like the one the programs were compiled for.
    """
    return _fly(programs, _checked_host(programs, airframes, states), progress)


def _checked_host(p: EpisodePrograms, airframes: Airframe, states: Any) -> tuple:
    n, k = np.shape(airframes.mass)[0], np.shape(states.position)[1]
    host = None
    if (n, k) == (p.n, p.k):
        host, _ = _host_inputs(p.policy, p.shared, p.backend, airframes, states, p.drones, p.axis)
    if host is None or _shapes(host) != p.inputs:
        raise ValueError(
            f"the batch ({n} airframes x {k} states, or its fields) is not the one the programs "
            f"were compiled for ({p.n} x {p.k}); compile_episodes for it first"
        )
    return host


def place_batch(programs: EpisodePrograms, airframes: Airframe, states: Any) -> tuple:
    """A host batch laid out and placed for the programs: ``(world, airframes, shared, states)``.

    The arguments of ``programs.start``; ``programs.advance`` takes the first three and the
    carry (for profiling a segment; :func:`fly_episodes` does this itself).

    Raises:
        ValueError: If the batch is not shaped like the one the programs were compiled for.
    """
    return _place(programs, _checked_host(programs, airframes, states))


def _place(p: EpisodePrograms, host: tuple) -> tuple:
    return tuple(sharding.place(x, s) for x, s in zip(host, p.shardings, strict=True))


def _fly(p: EpisodePrograms, host: tuple, progress: Progress | None) -> EpisodeRun:
    world, airframes_dev, shared_dev, states_dev = _place(p, host)
    t0 = time.perf_counter()
    carry = p.start(world, airframes_dev, shared_dev, states_dev)
    for done in range(p.segment, p.n_steps + 1, p.segment):
        carry = p.advance(world, airframes_dev, shared_dev, carry)
        if progress is not None:
            jax.block_until_ready(carry.step)
            progress(done, p.n_steps)
    metrics = jax.block_until_ready(p.finish(carry))
    wall_s = time.perf_counter() - t0
    host_metrics = sharding.to_host(metrics)
    episodes = {
        f.name: np.asarray(getattr(host_metrics, f.name))[: p.n * p.k].reshape(p.n, p.k)
        for f in dataclasses.fields(host_metrics)
    }
    return EpisodeRun(
        episodes=episodes, n_steps=p.n_steps, compile_s=p.compile_s, wall_s=wall_s,
        n_devices=p.mesh.size, programs_loaded=p.loaded,
    )  # fmt: skip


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

    The N x K episodes are flown as one batch of N K drones (each airframe repeated K times):
    laid out once, compiled (:func:`compile_episodes`) and flown (:func:`fly_episodes`).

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
    batch = _batch(policy, shared, backend, airframes, states, devices, layout)
    programs = _compile(batch, policy, shared, backend, scenario, segment_steps, unroll)
    return _fly(programs, batch.host, progress)
