"""Policies trained with brax's PPO on jaxfly (``jaxfly train``), as jaxfly policies.

A trained policy is brax's PPO policy network (an MLP on the 18-element setpoint-relative
observation, tanh-squashed Gaussian actions, observations normalised by running statistics)
flown deterministically: the mode of its action distribution, four raw motor commands in
[-1, 1]. With ``history`` H > 0 the network also sees the last H observations and the motor
commands it answered them with (its carry, newest first; zeros at the start): from how the
vehicle answered its commands it can tell an airframe it was not told about, as RAPTOR's GRU
does from its hidden state. A training run's folder holds

* ``policy.json``: the network's shape (:class:`TrainedConfig`) and what the run did;
* ``params.msgpack``: the observation normaliser's and the policy network's parameters
  (``flax.serialization``).

:func:`load` turns such a folder into ``(Policy, params)``: ``jaxfly sweep --policy DIR``.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
from brax.training import types
from brax.training.acme import running_statistics, specs
from brax.training.agents.ppo import networks as ppo_networks
from flax import serialization

from jaxfly.dynamics import Airframe, QuadState, rotation_matrix
from jaxfly.dynamics.setpoint import Setpoint
from jaxfly.policy.registry import Policy

OBSERVATION_SIZE = 18  # position error (3), rotation matrix (9), velocity error (3), rates (3)
ACTION_SIZE = 4
STEP_SIZE = OBSERVATION_SIZE + ACTION_SIZE  # one past (observation, motor command) pair
CONFIG_FILE = "policy.json"
PARAMS_FILE = "params.msgpack"


@dataclasses.dataclass(frozen=True)
class TrainedConfig:
    """The network of a trained policy (hashable: a static argument of ``jax.jit``).

    Attributes:
        control_rate_hz: The rate it was trained at (the environment's 1 / dt).
        policy_hidden: Hidden layer sizes of the policy MLP.
        value_hidden: Hidden layer sizes of the value MLP (training only; kept to rebuild
            brax's networks as they were built).
        normalize_observations: Whether observations pass brax's running-statistics normaliser.
        action_offset: Added to the network's output before the clip to [-1, 1]: the hover
            action of the airframe it trained on, so that the untrained network (zero mean)
            already holds the vehicle up and learning starts from a hover, not a fall.
        history: Past (observation, motor command) pairs the network sees besides the
            current observation (0: feed-forward on the observation alone).
    """

    control_rate_hz: int = 100
    policy_hidden: tuple[int, ...] = (64, 64)
    value_hidden: tuple[int, ...] = (128, 128)
    normalize_observations: bool = True
    action_offset: float = 0.0
    history: int = 0

    def __post_init__(self) -> None:
        if self.history < 0:
            raise ValueError(f"history must be >= 0 steps, got {self.history}")

    @property
    def input_size(self) -> int:
        """Length of the network's input: the observation and ``history`` past pairs."""
        return OBSERVATION_SIZE + self.history * STEP_SIZE


def observation(state: QuadState, setpoint: Setpoint) -> jax.Array:
    """The setpoint-relative observation: position error, attitude, velocity error, rates."""
    rot = rotation_matrix(state.quaternion).reshape(-1)
    return jnp.concatenate(
        [
            state.position - setpoint.position,
            rot,
            state.velocity - setpoint.velocity,
            state.angular_velocity,
        ]
    )


def networks(config: TrainedConfig) -> ppo_networks.PPONetworks:
    """Brax's PPO networks of this shape (as ``jaxfly train`` builds them)."""
    preprocess = (
        running_statistics.normalize
        if config.normalize_observations
        else types.identity_observation_preprocessor
    )
    return ppo_networks.make_ppo_networks(
        config.input_size,
        ACTION_SIZE,
        preprocess_observations_fn=preprocess,
        policy_hidden_layer_sizes=config.policy_hidden,
        value_hidden_layer_sizes=config.value_hidden,
    )


def _bind(config: TrainedConfig, shared: Any, airframe: Airframe) -> Any:
    del config, airframe  # one network for every airframe, as RAPTOR
    return shared


def empty_history(config: TrainedConfig, dtype: Any = jnp.float32) -> jax.Array:
    """The history at the start of an episode: (H, 22) zeros."""
    return jnp.zeros((config.history, STEP_SIZE), dtype)


def network_input(obs: jax.Array, history: jax.Array) -> jax.Array:
    """What the network reads: the observation, then the past pairs (newest first)."""
    return jnp.concatenate([obs, history.reshape(-1)])


def remember(history: jax.Array, obs: jax.Array, command: jax.Array) -> jax.Array:
    """The history after answering ``obs`` with ``command``: the pair in front, the oldest out."""
    pair = jnp.concatenate([obs, command])[None]
    return jnp.concatenate([pair, history[:-1]], axis=0)[: history.shape[0]]


def _init(config: TrainedConfig, params: Any, airframe: Airframe, state: QuadState) -> jax.Array:
    del params, airframe
    # Feed-forward: no memory, a scalar carry (the sweep's batching takes no size-0 leaves).
    if not config.history:
        return jnp.zeros((), state.position.dtype)
    return empty_history(config, state.position.dtype)


def _step(
    config: TrainedConfig, params: Any, carry: jax.Array, state: QuadState, setpoint: Setpoint
) -> tuple[jax.Array, jax.Array]:
    infer = ppo_networks.make_inference_fn(networks(config))(params, deterministic=True)
    obs = jnp.nan_to_num(observation(state, setpoint))
    # The key is unused: the deterministic policy takes its distribution's mode.
    if not config.history:
        action, _ = infer(obs, jax.random.PRNGKey(0))
        return carry, jnp.clip(action + config.action_offset, -1.0, 1.0)
    action, _ = infer(network_input(obs, carry), jax.random.PRNGKey(0))
    command = jnp.clip(action + config.action_offset, -1.0, 1.0)
    return remember(carry, obs, command), command


def make_policy(config: TrainedConfig, name: str = "trained") -> Policy:
    """The jaxfly :class:`Policy` of a network of this shape (its params come separately)."""
    return Policy(name, config, _bind, _init, _step)


def template(config: TrainedConfig) -> tuple[Any, Any]:
    """``(normaliser state, policy params)`` of this shape, to read saved parameters into."""
    normaliser = running_statistics.init_state(specs.Array((config.input_size,), jnp.float32))
    policy = networks(config).policy_network.init(jax.random.PRNGKey(0))
    return normaliser, policy


def save(folder: Path, config: TrainedConfig, params: tuple[Any, Any], meta: dict) -> None:
    """Writes ``policy.json`` (the config and ``meta``) and ``params.msgpack`` into ``folder``."""
    folder.mkdir(parents=True, exist_ok=True)
    body = {"format": "jaxfly-trained-ppo", "config": dataclasses.asdict(config), **meta}
    (folder / CONFIG_FILE).write_text(json.dumps(body, indent=2) + "\n")
    (folder / PARAMS_FILE).write_bytes(serialization.to_bytes(jax.device_get(params)))


def load(folder: str | Path) -> tuple[Policy, tuple[Any, Any]]:
    """``(Policy, params)`` of a folder written by ``jaxfly train``.

    Raises:
        ValueError: If the folder lacks ``policy.json`` or ``params.msgpack``, or they do not
            describe a trained network (the message names the file).
    """
    folder = Path(folder)
    config_path, params_path = folder / CONFIG_FILE, folder / PARAMS_FILE
    if not config_path.is_file() or not params_path.is_file():
        raise ValueError(
            f"{folder} is not a folder written by jaxfly train (it needs {CONFIG_FILE} and "
            f"{PARAMS_FILE})"
        )
    try:
        body = json.loads(config_path.read_text())
        fields = body["config"]
        config = TrainedConfig(
            control_rate_hz=int(fields["control_rate_hz"]),
            policy_hidden=tuple(int(n) for n in fields["policy_hidden"]),
            value_hidden=tuple(int(n) for n in fields["value_hidden"]),
            normalize_observations=bool(fields["normalize_observations"]),
            action_offset=float(fields.get("action_offset", 0.0)),
            history=int(fields.get("history", 0)),
        )
    except (ValueError, KeyError, TypeError) as err:
        raise ValueError(f"{config_path} does not describe a trained policy: {err!r}") from err
    try:
        params = serialization.from_bytes(template(config), params_path.read_bytes())
    except (ValueError, KeyError, TypeError) as err:
        raise ValueError(f"{params_path} does not fit the network of {config_path}: {err}") from err
    return make_policy(config, name=folder.name or "trained"), params


__all__ = ["TrainedConfig", "load", "make_policy", "networks", "observation", "save", "template"]
