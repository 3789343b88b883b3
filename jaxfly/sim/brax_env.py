"""jaxfly's dynamics as a brax environment: train or evaluate policies with ``brax.training``.

:class:`HoverEnv` is the recovery task RAPTOR was trained on, reduced to its core: every episode
draws an airframe from the domain-randomisation ranges (``sample_airframes``) and a random
initial state around the setpoint (the origin); the policy sees the setpoint-relative state and
outputs the four raw motor actions in [-1, 1]; an episode ends early on a crash
(``jaxfly.dynamics.termination``). It is a plain brax ``Env``, so brax's wrappers
(``brax.envs.wrappers.training.wrap``: episode length, auto-reset, ``vmap``) and trainers
(``brax.training.agents.ppo``) take it as they take brax's own environments:

    env = HoverEnv()
    train_fn = functools.partial(ppo.train, num_timesteps=..., episode_length=500)
    make_policy, params, metrics = train_fn(environment=env)

The airframe travels in ``pipeline_state`` next to the quadrotor state, so a batch of
environments is a batch of different vehicles, as in ``jaxfly sweep``.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp
from brax.envs.base import Env, State

from jaxfly.dynamics import (
    RAPTOR_RANGES,
    Airframe,
    QuadState,
    RandomizationRanges,
    crazyflie,
    index_airframe,
    rotation_matrix,
    sample_airframes,
    step,
)
from jaxfly.dynamics.setpoint import hold
from jaxfly.dynamics.termination import CrashLimits, crashed
from jaxfly.policy import trained
from jaxfly.sim.initial_state import L2F_INIT, InitialStateDistribution, sample_initial_state

OBSERVATION_SIZE = trained.OBSERVATION_SIZE


@dataclasses.dataclass(frozen=True)
class HoverConfig:
    """Task settings (resolved once, when the environment is built).

    Attributes:
        dt: Control and integration step [s] (RAPTOR: 10 ms).
        ranges: Airframe distribution of each episode.
        initial: Initial states of an episode (default: l2f's, those the ``recover`` sweep
            flies from, so a policy trains on the states it is judged from).
        randomize_airframe: Draw each episode's airframe from ``ranges`` (False: always the
            nominal one, as l2f's "Learning to Fly in Seconds" trains a Crazyflie).
        action_offset: Added to the policy's action before the clip to [-1, 1] (a trained
            policy's ``TrainedConfig.action_offset``: the hover action it starts from).
        history: Past (observation, motor command) pairs appended to the observation
            (``TrainedConfig.history``: what a history-conditioned network reads).
        crash: Limits whose violation ends the episode.
        weights: Reward weights of (position^2, velocity^2, rates^2, tilt (1 - R_zz), action^2).
    """

    dt: float = 0.01
    ranges: RandomizationRanges = RAPTOR_RANGES
    initial: InitialStateDistribution = L2F_INIT
    randomize_airframe: bool = True
    action_offset: float = 0.0
    history: int = 0
    crash: CrashLimits = CrashLimits(
        max_tilt=2.0, max_speed=10.0, bounds_half_extent=(3.0, 3.0, 3.0)
    )
    weights: tuple[float, float, float, float, float] = (1.0, 0.1, 0.02, 0.5, 0.01)


class HoverPipeline(NamedTuple):
    """The simulated world of one environment: the vehicle, its state, the policy's history."""

    airframe: Airframe
    quad: QuadState
    history: jax.Array  # (H, 22) past (observation, motor command) pairs, newest first


def observe(quad: QuadState) -> jax.Array:
    """The setpoint-relative observation (the setpoint is the origin, at rest).

    As a trained policy sees it in flight (:func:`jaxfly.policy.trained.observation`).
    """
    return trained.observation(quad, hold(jnp.zeros(3, quad.position.dtype)))


def reward(cfg: HoverConfig, quad: QuadState, action: jax.Array) -> jax.Array:
    """A survival bonus of 1 minus weighted squared errors, in [0, 1].

    Never negative: an episode ends at a crash, so a step's reward below zero would make an
    early crash pay (PPO learns to crash at once).
    """
    w_pos, w_vel, w_rate, w_tilt, w_act = cfg.weights
    up = rotation_matrix(quad.quaternion)[2, 2]
    cost = (
        w_pos * jnp.sum(quad.position**2)
        + w_vel * jnp.sum(quad.velocity**2)
        + w_rate * jnp.sum(quad.angular_velocity**2)
        + w_tilt * (1.0 - up)
        + w_act * jnp.sum(action**2)
    )
    return 1.0 - jnp.minimum(cost, 1.0)


class HoverEnv(Env):
    """Recover to and hold the origin on a randomly drawn airframe (see the module docstring)."""

    def __init__(self, config: HoverConfig | None = None, nominal: Airframe | None = None) -> None:
        """Builds the task.

        Args:
            config: Task settings.
            nominal: Airframe the randomisation starts from (default: the Crazyflie, as l2f).
        """
        self.config = HoverConfig() if config is None else config
        # Built here, outside any trace: presets validate their values with NumPy.
        self.nominal = crazyflie() if nominal is None else nominal
        # The input layout of the network that flies it (jaxfly.policy.trained).
        self.network = trained.TrainedConfig(history=self.config.history)

    def reset(self, rng: jax.Array) -> State:
        """A new airframe and a random initial state."""
        cfg = self.config
        k_air, k_state = jax.random.split(rng)
        if cfg.randomize_airframe:
            airframe = index_airframe(sample_airframes(k_air, 1, cfg.ranges, self.nominal), 0)
        else:
            airframe = self.nominal
        quad = sample_initial_state(k_state, airframe, cfg.initial)
        history = trained.empty_history(self.network, quad.position.dtype)
        zero = jnp.zeros(())
        return State(
            pipeline_state=HoverPipeline(airframe, quad, history),
            obs=trained.network_input(observe(quad), history),
            reward=zero,
            done=zero,
            metrics={"position_error": jnp.linalg.norm(quad.position)},
        )

    def step(self, state: State, action: jax.Array) -> State:
        """One ``dt`` of the dynamics under the raw action; done (1.0) once crashed."""
        cfg = self.config
        airframe, quad, history = state.pipeline_state
        action = jnp.clip(action + cfg.action_offset, -1.0, 1.0)
        history = trained.remember(history, state.obs[:OBSERVATION_SIZE], action)
        quad = step(airframe, quad, action, cfg.dt)
        done = crashed(quad, cfg.crash)
        obs = jnp.nan_to_num(observe(quad))  # a NaN state is a crash; keep the learner finite
        return state.replace(
            pipeline_state=HoverPipeline(airframe, quad, history),
            obs=trained.network_input(obs, history),
            reward=jnp.where(done, -1.0, reward(cfg, quad, action)),
            done=done.astype(jnp.float32),
            # Keep the keys brax's wrappers added at reset (a scan carry keeps its structure).
            metrics={**state.metrics, "position_error": jnp.linalg.norm(quad.position)},
        )

    @property
    def observation_size(self) -> int:
        """Length of the observation vector (the history's pairs included)."""
        return self.network.input_size

    @property
    def action_size(self) -> int:
        """Four raw motor actions."""
        return 4

    @property
    def backend(self) -> str:
        """The name of the model: jaxfly's analytic (l2f-exact) one, not a brax pipeline."""
        return "jaxfly-analytic"
