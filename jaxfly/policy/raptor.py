"""RAPTOR, the 2084-parameter quadrotor foundation policy, in flax with the official weights.

Architecture (verified from the checkpoint): Dense(16, ReLU)
-> GRU(16, learned initial hidden state) -> Dense(4, identity). The output is the raw normalised
motor command per rotor (order FR, BR, BL, FL); the dynamics clamp it to [-1, 1].

Three levels of API, each a pure function:

* :func:`policy_step` ``(params, hidden, obs) -> (hidden, action)``: the network, one 100 Hz step.
* :func:`observation`: the 22-vector from a dynamics state, a setpoint and the previous action.
* :func:`control_step` ``(config, params, carry, state, setpoint) -> (carry, action)``: the
  closed-loop policy, at 100 Hz (native) or 400 Hz (re-evaluate from the last committed GRU state
  and previous action, commit every 4th call, as the RLtools inference executor does on PX4).
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import flax.linen as nn
import jax
import jax.numpy as jnp
from flax import struct

from jaxfly.dynamics import (
    Airframe,
    QuadState,
    quaternion_multiply,
    rotation_matrix,
    yaw_quaternion,
)
from jaxfly.policy.raptor_checkpoint import (
    ACTION_DIM,
    HIDDEN_DIM,
    RaptorCheckpoint,
    load_checkpoint,
)
from jaxfly.policy.setpoint import Setpoint

NATIVE_RATE_HZ = 100  # RAPTOR was trained at 100 Hz; its recurrent state must advance at 100 Hz.


class RaptorNetwork(nn.Module):
    """Dense(16, ReLU) -> GRU(16) -> Dense(4); the GRU's initial hidden state is a parameter."""

    hidden_dim: int = HIDDEN_DIM
    action_dim: int = ACTION_DIM

    def setup(self) -> None:
        """Declares the three layers and the learned initial hidden state."""
        self.input_layer = nn.Dense(self.hidden_dim)
        self.gru = nn.GRUCell(features=self.hidden_dim)
        self.output_layer = nn.Dense(self.action_dim)
        self.initial_hidden_state = self.param(
            "initial_hidden_state", nn.initializers.zeros_init(), (self.hidden_dim,)
        )

    def __call__(self, hidden: jax.Array, obs: jax.Array) -> tuple[jax.Array, jax.Array]:
        """One step: ``(hidden, obs (22,)) -> (next hidden (16,), raw action (4,))``."""
        features = nn.relu(self.input_layer(obs))
        hidden, out = self.gru(hidden, features)
        return hidden, self.output_layer(out)

    def initial_hidden(self) -> jax.Array:
        """The learned initial hidden state (the GRU is reset to it at episode start)."""
        return self.initial_hidden_state


def params_from_checkpoint(checkpoint: RaptorCheckpoint) -> dict:
    """Converts RLtools weights to the flax variables of :class:`RaptorNetwork`.

    flax's ``GRUCell`` computes ``r = sigmoid(W_ir x + b_ir + W_hr h)`` (one bias per gate on the
    input side) and ``n = tanh(W_in x + b_in + r * (W_hn h + b_hn))``, RLtools/PyTorch keep a bias
    on both sides. The r and z gates only ever see the sum of the two biases, so we fold
    ``b_hr``/``b_hz`` into the input-side bias; ``b_hn`` stays inside ``r * (...)``.
    """
    h = HIDDEN_DIM
    c = checkpoint

    def dense(w: jax.Array, b: jax.Array | None) -> dict:
        out = {"kernel": jnp.asarray(w.T)}  # flax kernels are (in, out)
        if b is not None:
            out["bias"] = jnp.asarray(b)
        return out

    gates = {}
    for i, gate in enumerate("rzn"):
        rows = slice(i * h, (i + 1) * h)
        input_bias = c.gru_b_ih[rows] + (c.gru_b_hh[rows] if gate != "n" else 0.0)
        gates[f"i{gate}"] = dense(c.gru_w_ih[rows], input_bias)
        gates[f"h{gate}"] = dense(c.gru_w_hh[rows], c.gru_b_hh[rows] if gate == "n" else None)
    return {
        "params": {
            "input_layer": dense(c.dense0_w, c.dense0_b),
            "gru": gates,
            "output_layer": dense(c.dense2_w, c.dense2_b),
            "initial_hidden_state": jnp.asarray(c.gru_h0),
        }
    }


def load_params(path: str | Path | None = None) -> dict:
    """Loads RAPTOR's flax variables from a checkpoint (default: foundation-policy's).

    Raises:
        FileNotFoundError: If the checkpoint is missing (the message says how to get one).
        ValueError: If the file is not a RAPTOR checkpoint.
    """
    return params_from_checkpoint(load_checkpoint(path))


def policy_step(params: dict, hidden: jax.Array, obs: jax.Array) -> tuple[jax.Array, jax.Array]:
    """One native (100 Hz) step of the network.

    Args:
        params: Variables from :func:`load_params`.
        hidden: GRU hidden state, shape (16,).
        obs: Observation, shape (22,) (see :func:`observation`).

    Returns:
        ``(next_hidden, raw_action)``; the action is unclipped, motor order FR, BR, BL, FL.
    """
    # Full float32 matmuls on every platform (GPUs default to TF32, ~1e-3 relative error, which
    # would break the 1e-5 agreement with the official test vectors); the net is tiny anyway.
    with jax.default_matmul_precision("float32"):
        return RaptorNetwork().apply(params, hidden, obs)


def initial_hidden(params: dict) -> jax.Array:
    """The learned initial GRU state of the checkpoint (all zeros in the published one)."""
    return RaptorNetwork().apply(params, method=RaptorNetwork.initial_hidden)


@dataclasses.dataclass(frozen=True)
class RaptorConfig:
    """Static settings of the closed-loop RAPTOR controller (hashable: a static jit argument).

    Attributes:
        control_rate_hz: 100 (native) or 400 (PX4's rate: 3 intermediate re-evaluations per
            committed step).
        max_position_error: Per-axis clip of the position error [m] (PX4: 0.5; ``inf`` as in l2f).
        max_velocity_error: Per-axis clip of the velocity error [m/s] (PX4: 1.0; ``inf``: l2f).
        initial_previous_action: Previous action at reset. ``None`` reproduces l2f, whose action
            history starts at the initial motor state mapped to [-1, 1]; a number fills all four
            entries with it (the PX4 module resets to a constant).
    """

    control_rate_hz: int = NATIVE_RATE_HZ
    max_position_error: float = 0.5
    max_velocity_error: float = 1.0
    initial_previous_action: float | None = None

    def __post_init__(self) -> None:
        if self.control_rate_hz % NATIVE_RATE_HZ or self.control_rate_hz < NATIVE_RATE_HZ:
            raise ValueError(
                f"RAPTOR control rate must be a multiple of {NATIVE_RATE_HZ} Hz (e.g. 100 or "
                f"400), got {self.control_rate_hz}"
            )
        if not (self.max_position_error > 0 and self.max_velocity_error > 0):
            raise ValueError("RAPTOR observation clips must be > 0 (use math.inf to disable)")

    @property
    def calls_per_commit(self) -> int:
        """Controller calls per native (committed) step: 1 at 100 Hz, 4 at 400 Hz."""
        return self.control_rate_hz // NATIVE_RATE_HZ


PX4_CONFIG = RaptorConfig()
L2F_CONFIG = RaptorConfig(max_position_error=math.inf, max_velocity_error=math.inf)


@struct.dataclass
class RaptorCarry:
    """Recurrent state of the closed-loop controller.

    Attributes:
        hidden: GRU state as of the last committed (native) step, (16,).
        previous_action: Raw action of the last committed step, (4,) (ActionHistory(1)).
        calls: Number of controller calls so far (int32); a call commits when
            ``calls % calls_per_commit == 0``.
    """

    hidden: jax.Array
    previous_action: jax.Array
    calls: jax.Array


def observation(
    state: QuadState,
    setpoint: Setpoint,
    previous_action: jax.Array,
    config: RaptorConfig = PX4_CONFIG,
) -> jax.Array:
    """The 22-float RAPTOR observation, expressed in the target-yaw frame as PX4 does.

    ``[p - p_ref (3), R(q_yaw^-1 q) row-major (9), v - v_ref (3), omega_body (3), a_prev (4)]``:
    errors are rotated into the frame of the setpoint's yaw, then clipped per axis; the attitude is
    relative to that yaw. With yaw 0 and no clipping this is exactly l2f's observation.
    """
    q_yaw = yaw_quaternion(setpoint.yaw)
    yaw_to_world = rotation_matrix(q_yaw)
    pos_err = yaw_to_world.T @ (state.position - setpoint.position)
    vel_err = yaw_to_world.T @ (state.velocity - setpoint.velocity)
    pos_err = jnp.clip(pos_err, -config.max_position_error, config.max_position_error)
    vel_err = jnp.clip(vel_err, -config.max_velocity_error, config.max_velocity_error)
    q_yaw_inv = q_yaw * jnp.array([1.0, -1.0, -1.0, -1.0], q_yaw.dtype)
    relative = rotation_matrix(quaternion_multiply(q_yaw_inv, state.quaternion))
    return jnp.concatenate(
        [pos_err, relative.reshape(9), vel_err, state.angular_velocity, previous_action]
    )


def init_carry(
    config: RaptorConfig, params: dict, airframe: Airframe, state: QuadState
) -> RaptorCarry:
    """The carry at episode start: GRU at its learned initial state, l2f's previous action.

    Args:
        config: Controller settings.
        params: Network variables.
        airframe: The airframe (its action limits map the motor state to [-1, 1]).
        state: Initial dynamics state.
    """
    if config.initial_previous_action is None:
        span = airframe.action_max - airframe.action_min
        previous = 2.0 * (state.rotor_state - airframe.action_min) / span - 1.0
    else:
        previous = jnp.full((ACTION_DIM,), config.initial_previous_action, state.position.dtype)
    hidden = initial_hidden(params).astype(state.position.dtype)
    return RaptorCarry(
        hidden=hidden,
        previous_action=previous.astype(state.position.dtype),
        calls=jnp.zeros((), jnp.int32),
    )


def control_step(
    config: RaptorConfig,
    params: dict,
    carry: RaptorCarry,
    state: QuadState,
    setpoint: Setpoint,
) -> tuple[RaptorCarry, jax.Array]:
    """One controller call at ``config.control_rate_hz``.

    Every call evaluates the network from the last *committed* GRU state and previous action with
    the current observation. Every ``calls_per_commit``-th call (the first of each group, as the
    RLtools executor's forced native step) commits the new GRU state and the action; the calls in
    between only produce outputs. At 100 Hz every call commits.

    Returns:
        ``(next_carry, raw_action)``.
    """
    obs = observation(state, setpoint, carry.previous_action, config)
    hidden, action = policy_step(params, carry.hidden, obs)
    commit = carry.calls % config.calls_per_commit == 0
    next_carry = RaptorCarry(
        hidden=jnp.where(commit, hidden, carry.hidden),
        previous_action=jnp.where(commit, action, carry.previous_action),
        calls=carry.calls + 1,
    )
    return next_carry, action
