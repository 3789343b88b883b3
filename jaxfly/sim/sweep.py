"""Robustness sweeps: one or more policies, thousands of sampled airframes, one scenario.

:func:`run_sweep` samples ``airframes`` quadrotors from RAPTOR's domain-randomisation distribution
and ``initial_states`` initial states per airframe, then runs every episode in one vmapped
``lax.scan`` closed loop, in time segments so that a progress bar can follow. Compilation happens
ahead of time and is timed separately from the rollout (``wall_s``). With several policies
(:mod:`jaxfly.policy.spec`) each flies the same airframes from the same initial states.
"""

from __future__ import annotations

import dataclasses
from concurrent.futures import ThreadPoolExecutor
from typing import Any

import jax
import numpy as np

from jaxfly import program_cache
from jaxfly.dynamics import Airframe, crazyflie, sample_airframes, validate_airframe
from jaxfly.dynamics.backends import get_backend
from jaxfly.policy.spec import load_policies
from jaxfly.sim import rollout, sharding
from jaxfly.sim.metrics import success_mask, summarize
from jaxfly.sim.scenarios import Scenario, get_scenario
from jaxfly.sim.sweep_loop import (  # noqa: F401 (re-exported: the sweep's public closed loop)
    GPU_LAYOUT,
    GPU_UNROLL,
    EpisodeRun,
    Progress,
    batch_axis,
    compile_episodes,
    default_unroll,
    fly_episodes,
    run_episodes,
)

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
    seed: jax.Array, nominal: Airframe, scenario: Scenario, n: int, k: int
) -> tuple[Airframe, Any]:
    # The key is made inside the program: made eagerly it would be one more compile.
    key_airframes, key_states = jax.random.split(jax.random.key(seed))
    airframes = sample_airframes(key_airframes, n, nominal=nominal)
    keys = jax.random.split(key_states, n * k).reshape(n, k)
    per_airframe = jax.vmap(rollout.initial_state, in_axes=(0, None, None))
    return airframes, jax.vmap(per_airframe, in_axes=(0, None, 0))(keys, scenario, airframes)


def _seed_array(seed: int) -> np.ndarray:
    """``seed`` as the integer array ``jax.random.key`` turns it into (int32 unless x64 is on).

    Raises:
        ValueError: If the seed does not fit that type.
    """
    dtype = jax.dtypes.canonicalize_dtype(np.int64)
    info = np.iinfo(dtype)
    if not info.min <= seed <= info.max:
        raise ValueError(f"seed must be an integer in [{info.min}, {info.max}], got {seed}")
    return np.asarray(seed, dtype)


@dataclasses.dataclass
class _Sampler:
    """The sampling program, traced (``lowered``) or loaded (``compiled``), with its arguments.

    Attributes:
        args: The seed and the nominal airframe (array arguments).
        out_info: The samples' shapes.
        entry: Its :mod:`jaxfly.program_cache` key (None: not kept).
        lowered: The traced program (None when loaded).
        compiled: The loaded program (None until compiled).
    """

    args: tuple
    out_info: Any
    entry: str | None
    lowered: Any = None
    compiled: Any = None

    def stand_ins(self) -> tuple[Airframe, Any]:
        """Host arrays shaped like the samples: the nominal airframe repeated, zero states.

        What the closed loop is compiled on while the sampler itself compiles and runs.
        """
        airframes_shape, states_shape = self.out_info
        n = airframes_shape.mass.shape[0]
        nominal = self.args[1]
        airframes = jax.tree_util.tree_map(
            lambda x: np.repeat(np.asarray(x)[None], n, axis=0), nominal
        )
        states = jax.tree_util.tree_map(lambda s: np.zeros(s.shape, s.dtype), states_shape)
        return airframes, states

    def run(self) -> tuple[Airframe, Any]:
        """Compiles (without LLVM's optimisations on a CPU) and runs it: host samples."""
        if self.compiled is None:
            on_cpu = jax.devices()[0].platform == "cpu"
            options = _SAMPLER_OPTIONS if on_cpu else None
            self.compiled = program_cache.compile_for(self.entry, self.lowered, options)
            shapes = [program_cache.shapes_of(self.args)]
            program_cache.store(self.entry, [self.compiled], self.out_info, shapes)
        airframes, states = jax.tree_util.tree_map(np.asarray, self.compiled(*self.args))
        validate_airframe(airframes)
        return airframes, states


def _sampler(config: SweepConfig, scenario: Scenario) -> _Sampler:
    args = (_seed_array(config.seed), crazyflie())
    static = (scenario, config.airframes, config.initial_states)
    shapes = program_cache.shapes_of(args)
    entry = program_cache.key("sweep-sampler", _sample, static, shapes, _SAMPLER_OPTIONS)
    loaded = program_cache.load(entry, jax.devices()[:1])
    if loaded is not None:
        (compiled,), out_info = loaded
        return _Sampler(args, out_info, entry, compiled=compiled)
    lowered = jax.jit(_sample, static_argnums=(2, 3, 4)).lower(*args, *static)
    out_info = jax.tree_util.tree_map(
        lambda o: jax.ShapeDtypeStruct(o.shape, o.dtype), lowered.out_info
    )
    return _Sampler(args, out_info, entry, lowered=lowered)


def sample_problem(config: SweepConfig, scenario: Scenario) -> tuple[Airframe, Any]:
    """Airframes (N,) and initial states (N, K) for the config's seed, as host arrays.

    One program (airframes and states), compiled without LLVM's optimisations on a CPU.
    """
    return _sampler(config, scenario).run()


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
    sampler = _sampler(config, scenario)
    runs = {}
    for i, (label, policy, shared) in enumerate(policies):
        options = (config.devices, config.segment_steps, config.unroll, config.layout)
        if i == 0 and backend.shape_only_params:
            # The first closed loop compiles on stand-ins while the sampler compiles and runs
            # in a worker: on a first run the two compiles overlap (XLA releases the GIL).
            with ThreadPoolExecutor(max_workers=1) as pool:
                sampled = pool.submit(sampler.run)
                stand_ins = sampler.stand_ins()
                programs = compile_episodes(policy, shared, backend, scenario, *stand_ins, *options)
                airframes, states = sampled.result()
        else:
            if i == 0:
                airframes, states = sampler.run()
            programs = compile_episodes(
                policy, shared, backend, scenario, airframes, states, *options
            )
        run = fly_episodes(programs, airframes, states, _offset(progress, i, len(policies)))
        n_episodes = config.airframes * config.initial_states
        summary = {
            **summarize(run.episodes, scenario),
            "wall_s": run.wall_s,
            "env_steps_per_s": n_episodes * run.n_steps / run.wall_s,
            # Nothing traced: every program of this run came from jaxfly.program_cache.
            "programs_loaded": run.programs_loaded and (i > 0 or sampler.lowered is None),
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
