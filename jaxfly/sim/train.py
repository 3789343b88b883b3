"""``jaxfly train``: brax's PPO on :class:`jaxfly.sim.brax_env.HoverEnv`, saved as a jaxfly policy.

The run trains brax's PPO (``brax.training.agents.ppo``) on the hover-recovery task, on one
nominal Crazyflie (``airframes="nominal"``, l2f's "Learning to Fly in Seconds" setting) or on
airframes drawn from RAPTOR's randomisation ranges (``"raptor"``; there the MLP also reads the
last 8 observations and its own commands, the history that lets it tell the airframe, where
RAPTOR keeps a GRU state). The folder it writes
(:mod:`jaxfly.policy.trained`: ``policy.json``, ``params.msgpack``, ``curve.png``) is a policy
SPEC: ``jaxfly sweep --policy DIR`` flies it over thousands of airframes, beside RAPTOR.
Training is seeded: the same config on the same device gives the same parameters.
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import time
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from brax.training.agents.ppo import networks as ppo_networks
from brax.training.agents.ppo import train as ppo_train
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from jaxfly.dynamics import crazyflie
from jaxfly.policy import trained
from jaxfly.sim.brax_env import HoverConfig, HoverEnv

AIRFRAMES = ("nominal", "raptor")
# Steps of (observation, command) history on RAPTOR's ranges: 80 ms, about the slowest motor's
# time constant, so the response to its own commands shows the airframe within the window.
RAPTOR_HISTORY = 8
# Settings that differ from TrainConfig's defaults per airframe set (what `config_for` and the
# CLI start from). On RAPTOR's ranges the default 64x64 network, unclipped gradients and a
# position weight of 1 stall near 50 % success of the recover sweep (an H100, 4e8 steps);
# a 128x128 network, a gradient clip of 1 and a position weight of 4 (velocity 0.2) reach 93 %.
PRESETS: dict[str, dict[str, Any]] = {
    "nominal": {},
    "raptor": {
        "max_grad_norm": 1.0,
        "reward_weights": (4.0, 0.2, 0.02, 0.5, 0.01),
        "network": trained.TrainedConfig(policy_hidden=(128, 128)),
    },
}
Progress = Callable[[int, int], None]  # (environment steps done, steps asked for)
OnParams = Callable[[int, tuple[Any, Any]], None]  # (environment steps, (normaliser, policy))


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """A PPO run (brax's argument names where they are brax's).

    Attributes:
        airframes: ``nominal`` (one Crazyflie) or ``raptor`` (RAPTOR's randomisation ranges).
        timesteps: Environment steps to train for (brax rounds up to whole training steps).
        seed: PRNG seed of the run.
        num_envs: Environments stepped in parallel.
        episode_length: Steps per episode (100 Hz: 5 s).
        batch_size, num_minibatches, unroll_length, num_updates_per_batch: brax's PPO batch.
        learning_rate, entropy_cost, discounting: PPO's optimiser and objective.
        max_grad_norm: Clip of the gradient's global norm (None: no clip).
        reward_weights: ``HoverConfig.weights`` of the task (None: its defaults).
        num_evals: Evaluations (points of the training curve), the first before training.
        network: The policy network's shape.
        action_offset: The network's action offset (``TrainedConfig.action_offset``; None:
            the nominal Crazyflie's hover action, about 0.61).
        history: Past (observation, command) pairs the network reads
            (``TrainedConfig.history``; None: 0 on the nominal airframe, where there is
            nothing to adapt to, ``RAPTOR_HISTORY`` on RAPTOR's ranges).
    """

    airframes: str = "nominal"
    timesteps: int = 6_000_000
    seed: int = 0
    num_envs: int = 256
    episode_length: int = 500
    batch_size: int = 256
    num_minibatches: int = 8
    unroll_length: int = 20
    num_updates_per_batch: int = 4
    learning_rate: float = 3e-4
    entropy_cost: float = 1e-3
    discounting: float = 0.99
    max_grad_norm: float | None = None
    reward_weights: tuple[float, float, float, float, float] | None = None
    num_evals: int = 10
    network: trained.TrainedConfig = trained.TrainedConfig()
    action_offset: float | None = None
    history: int | None = None

    def __post_init__(self) -> None:
        if self.airframes not in AIRFRAMES:
            raise ValueError(
                f"unknown --airframes {self.airframes!r}; choose from {', '.join(AIRFRAMES)}"
            )
        if self.timesteps < 1:
            raise ValueError(f"--timesteps must be >= 1, got {self.timesteps}")
        if self.num_envs < 1 or (self.batch_size * self.num_minibatches) % self.num_envs:
            raise ValueError(
                f"batch_size x num_minibatches ({self.batch_size} x {self.num_minibatches}) must "
                f"be a multiple of --num-envs ({self.num_envs})"
            )
        if self.num_evals < 2:
            raise ValueError(f"num_evals must be >= 2 (a curve), got {self.num_evals}")

    @property
    def steps_per_update(self) -> int:
        """Environment steps of one PPO training step."""
        return self.batch_size * self.unroll_length * self.num_minibatches


@dataclasses.dataclass
class TrainResult:
    """What a run produced.

    Attributes:
        policy: The trained policy (:func:`jaxfly.policy.trained.make_policy`).
        params: Its ``(normaliser, policy network)`` parameters.
        curve: ``(environment steps, mean evaluation episode reward)`` at each evaluation.
        wall_s: The run's wall time, compilation included [s].
    """

    policy: Any
    params: tuple[Any, Any]
    curve: list[tuple[int, float]]
    wall_s: float


@contextlib.contextmanager
def _brax_on_this_jax() -> Iterator[None]:
    """``jax.device_put_replicated`` while brax's PPO runs, on JAX versions that removed it.

    brax 0.14's PPO replicates its training state with it (google/brax#671); the stand-in is
    JAX's documented replacement (a stack over the devices, sharded along them). The module
    attribute is set only for the call and removed after it.
    """
    if _has_device_put_replicated():
        yield
        return

    def device_put_replicated(x: Any, devices: Sequence[Any]) -> Any:
        sharding = NamedSharding(Mesh(np.array(devices), ("d",)), PartitionSpec("d"))
        return jax.tree.map(lambda y: jax.device_put(jnp.stack([y] * len(devices)), sharding), x)

    jax.device_put_replicated = device_put_replicated
    try:
        yield
    finally:
        del jax.device_put_replicated


def _has_device_put_replicated() -> bool:
    try:
        return callable(jax.device_put_replicated)
    except AttributeError:
        return False


def config_for(
    airframes: str, policy_hidden: tuple[int, ...] | None = None, **overrides: Any
) -> TrainConfig:
    """The run on ``airframes`` from its preset (:data:`PRESETS`), ``overrides`` on top.

    Args:
        airframes: One of :data:`AIRFRAMES`.
        policy_hidden: The policy MLP's hidden sizes (None: the preset's network).
        **overrides: Other :class:`TrainConfig` fields.

    Raises:
        ValueError: For unknown ``airframes`` or settings (TrainConfig's checks).
    """
    if airframes not in PRESETS:
        raise ValueError(f"unknown --airframes {airframes!r}; choose from {', '.join(AIRFRAMES)}")
    settings = {**PRESETS[airframes], **overrides}
    if policy_hidden is not None:
        network = settings.get("network", trained.TrainedConfig())
        settings["network"] = dataclasses.replace(network, policy_hidden=tuple(policy_hidden))
    return TrainConfig(airframes=airframes, **settings)


def network(cfg: TrainConfig) -> trained.TrainedConfig:
    """The network of the run, its action offset resolved."""
    offset = cfg.action_offset
    if offset is None:
        offset = float(np.asarray(crazyflie().hover_action())[0])
    history = cfg.history
    if history is None:
        history = RAPTOR_HISTORY if cfg.airframes == "raptor" else 0
    return dataclasses.replace(cfg.network, action_offset=offset, history=history)


def environment(cfg: TrainConfig) -> HoverEnv:
    """The task of the run (airframes per ``cfg.airframes``, the network's action offset)."""
    net = network(cfg)
    task = HoverConfig(
        randomize_airframe=cfg.airframes == "raptor",
        action_offset=net.action_offset,
        history=net.history,
    )
    if cfg.reward_weights is not None:
        task = dataclasses.replace(task, weights=tuple(cfg.reward_weights))
    return HoverEnv(task)


def train(
    cfg: TrainConfig, progress: Progress | None = None, on_params: OnParams | None = None
) -> TrainResult:
    """Runs PPO; returns the policy, its parameters and the training curve.

    Args:
        cfg: The run.
        progress: Called with (steps done, steps asked for) at each evaluation.
        on_params: Called with the environment steps and the ``(normaliser, policy)``
            parameters at each evaluation point, the untrained ones first (brax's
            ``policy_params_fn``): how ``jaxfly bench train`` flies the policy as it learns.
    """
    net = network(cfg)
    curve: list[tuple[int, float]] = []

    def on_eval(steps: int, metrics: dict) -> None:
        curve.append((int(steps), float(metrics["eval/episode_reward"])))
        if progress is not None:
            progress(min(int(steps), cfg.timesteps), cfg.timesteps)

    # brax builds the networks through this factory, trained.networks rebuilds them to fly.
    factory = functools.partial(
        ppo_networks.make_ppo_networks,
        policy_hidden_layer_sizes=net.policy_hidden,
        value_hidden_layer_sizes=net.value_hidden,
    )
    t0 = time.perf_counter()

    def on_brax_params(steps: int, make_policy: Any, params: tuple) -> None:
        del make_policy  # jaxfly flies the parameters with its own policy (trained.make_policy)
        if on_params is not None:
            on_params(int(steps), (params[0], params[1]))

    with _brax_on_this_jax():
        _, params, _ = _ppo(cfg, factory, on_eval, on_brax_params)
    wall_s = time.perf_counter() - t0
    return TrainResult(trained.make_policy(net), (params[0], params[1]), curve, wall_s)


def _ppo(
    cfg: TrainConfig,
    factory: Any,
    on_eval: Callable[[int, dict], None],
    on_params: Callable[[int, Any, tuple], None],
) -> tuple:
    net = network(cfg)
    return ppo_train.train(
        environment=environment(cfg),
        num_timesteps=cfg.timesteps,
        num_envs=cfg.num_envs,
        episode_length=cfg.episode_length,
        batch_size=cfg.batch_size,
        num_minibatches=cfg.num_minibatches,
        unroll_length=cfg.unroll_length,
        num_updates_per_batch=cfg.num_updates_per_batch,
        learning_rate=cfg.learning_rate,
        entropy_cost=cfg.entropy_cost,
        discounting=cfg.discounting,
        max_grad_norm=cfg.max_grad_norm,
        normalize_observations=net.normalize_observations,
        network_factory=factory,
        num_evals=cfg.num_evals,
        num_eval_envs=min(128, cfg.num_envs),
        deterministic_eval=True,
        seed=cfg.seed,
        progress_fn=on_eval,
        policy_params_fn=on_params,
    )


def write(result: TrainResult, cfg: TrainConfig, out: Path) -> list[Path]:
    """Writes the policy folder (``policy.json``, ``params.msgpack``) and ``curve.png``."""
    meta = {
        "trainer": "brax.training.agents.ppo",
        "airframes": cfg.airframes,
        "timesteps": cfg.timesteps,
        "env_steps": result.curve[-1][0] if result.curve else 0,
        "seed": cfg.seed,
        "wall_s": result.wall_s,
        "curve": result.curve,
        "train_config": {
            f.name: getattr(cfg, f.name) for f in dataclasses.fields(cfg) if f.name != "network"
        },
    }
    trained.save(out, result.policy.config, result.params, meta)
    return [out / trained.CONFIG_FILE, out / trained.PARAMS_FILE, _curve_png(result, cfg, out)]


def _curve_png(result: TrainResult, cfg: TrainConfig, out: Path) -> Path:
    import matplotlib  # the file backend is chosen only when a curve is written

    matplotlib.use("Agg")  # file output only; never open a window
    import matplotlib.pyplot as plt

    steps, rewards = zip(*result.curve, strict=True) if result.curve else ((), ())
    fig, ax = plt.subplots(figsize=(6, 4))
    ax.plot(steps, rewards, marker="o", ms=3)
    ax.set_xlabel("environment steps")
    ax.set_ylabel("evaluation episode reward")
    ax.set_title(f"PPO on HoverEnv ({cfg.airframes} airframes, seed {cfg.seed})")
    fig.tight_layout()
    path = out / "curve.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
