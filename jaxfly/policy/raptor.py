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
import numpy as np
from flax import struct

from jaxfly.dynamics import Airframe, QuadState
from jaxfly.dynamics.setpoint import Setpoint
from jaxfly.policy.raptor_checkpoint import (
    ACTION_DIM,
    HIDDEN_DIM,
    RaptorCheckpoint,
    load_checkpoint,
)

NATIVE_RATE_HZ = 100  # RAPTOR was trained at 100 Hz; its recurrent state must advance at 100 Hz.
NETWORKS = ("auto", "dense", "fused", "unrolled")
# What "auto" means on a GPU: the fastest measured there (one H200, 1,048,576 airframes: fused
# 9.30e8 policy steps/s, flax's dense layers 8.84e8; docs/benchmarks.md).
AUTO_GPU = "fused"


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

    def to_device(x: np.ndarray) -> jax.Array:
        # Converted on the host and transferred: jnp.asarray would compile a program per array.
        x = np.asarray(x)
        return jax.device_put(x.astype(jax.dtypes.canonicalize_dtype(x.dtype)))

    def dense(w: np.ndarray, b: np.ndarray | None) -> dict:
        out = {"kernel": to_device(w.T)}  # flax kernels are (in, out)
        if b is not None:
            out["bias"] = to_device(b)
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
            "initial_hidden_state": to_device(c.gru_h0),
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
        network: How the closed loop evaluates the network (same function): ``"dense"`` (flax's
            layers, eight matrix products: fastest to compile and run on a CPU), ``"fused"``
            (three products, the six GRU gate products as one), ``"unrolled"`` (on scalars,
            for XLA to fuse with the dynamics; XLA recomputes layers in every consumer, so it
            compiles and runs slowly: kept as the measured alternative), or ``"auto"``
            (:data:`AUTO_GPU` on a GPU, dense elsewhere).
    """

    control_rate_hz: int = NATIVE_RATE_HZ
    max_position_error: float = 0.5
    max_velocity_error: float = 1.0
    initial_previous_action: float | None = None
    network: str = "auto"

    def __post_init__(self) -> None:
        if self.control_rate_hz % NATIVE_RATE_HZ or self.control_rate_hz < NATIVE_RATE_HZ:
            raise ValueError(
                f"RAPTOR control rate must be a multiple of {NATIVE_RATE_HZ} Hz (e.g. 100 or "
                f"400), got {self.control_rate_hz}"
            )
        if not (self.max_position_error > 0 and self.max_velocity_error > 0):
            raise ValueError("RAPTOR observation clips must be > 0 (use math.inf to disable)")
        if self.network not in NETWORKS:
            raise ValueError(f"RAPTOR network must be one of {NETWORKS}, got {self.network!r}")

    def resolved_network(self) -> str:
        """The network evaluation ``"auto"`` stands for on the default backend."""
        if self.network == "auto":
            return AUTO_GPU if jax.default_backend() == "gpu" else "dense"
        return self.network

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


def _scalars(x: jax.Array) -> list:
    """The entries of a small array as 0-d arrays, nested like its shape.

    The network and the observation below are written on these scalars: under ``vmap`` over a
    batch-last layout every one of them is a contiguous batch vector, so XLA fuses the whole
    policy step (and the dynamics after it) into a few elementwise loops instead of launching a
    matrix product per layer and gate (``docs/benchmarks.md``, "where the time goes").
    """
    if x.ndim == 0:
        return x
    return [_scalars(x[i]) for i in range(x.shape[0])]


def _affine(kernel: list, bias: list | None, inputs: list) -> list:
    """``inputs @ kernel + bias`` on scalars (kernel nested ``[in][out]``, flax's layout)."""
    outputs = []
    for j in range(len(kernel[0])):
        total = kernel[0][j] * inputs[0]
        for i in range(1, len(inputs)):
            total = total + kernel[i][j] * inputs[i]
        outputs.append(total if bias is None else total + bias[j])
    return outputs


def _layer(variables: dict) -> tuple[list, list | None]:
    bias = variables.get("bias")
    return _scalars(variables["kernel"]), None if bias is None else _scalars(bias)


def _network(params: dict, hidden: list, obs: list) -> tuple[list, list]:
    """:class:`RaptorNetwork` on scalars: the same layers, gates and activations as flax's."""
    p = params["params"]
    features = [jax.nn.relu(x) for x in _affine(*_layer(p["input_layer"]), obs)]
    gru = {name: _layer(variables) for name, variables in p["gru"].items()}
    r = [
        jax.nn.sigmoid(a + b)
        for a, b in zip(_affine(*gru["ir"], features), _affine(*gru["hr"], hidden), strict=True)
    ]
    z = [
        jax.nn.sigmoid(a + b)
        for a, b in zip(_affine(*gru["iz"], features), _affine(*gru["hz"], hidden), strict=True)
    ]
    n = [
        jnp.tanh(a + g * b)
        for a, g, b in zip(
            _affine(*gru["in"], features), r, _affine(*gru["hn"], hidden), strict=True
        )
    ]
    hidden = [(1.0 - zi) * ni + zi * hi for zi, ni, hi in zip(z, n, hidden, strict=True)]
    return hidden, _affine(*_layer(p["output_layer"]), hidden)


def _network_fused(params: dict, hidden: jax.Array, obs: jax.Array) -> tuple[jax.Array, jax.Array]:
    """:class:`RaptorNetwork` as three matrix products: the GRU's six gate products in one.

    ``[features, hidden] @ W`` with ``W`` (32, 64) = ``[[K_ir, K_iz, K_in, 0], [K_hr, K_hz, 0,
    K_hn]]`` gives the r and z pre-activations, ``W_in x + b_in`` and ``W_hn h + b_hn`` at once.
    """
    p = params["params"]
    g = p["gru"]
    zeros = jnp.zeros_like(g["hn"]["kernel"])
    kernel = jnp.concatenate(
        [
            jnp.concatenate([g["ir"]["kernel"], g["iz"]["kernel"], g["in"]["kernel"], zeros], 1),
            jnp.concatenate([g["hr"]["kernel"], g["hz"]["kernel"], zeros, g["hn"]["kernel"]], 1),
        ],
        0,
    )
    bias = jnp.concatenate([g["ir"]["bias"], g["iz"]["bias"], g["in"]["bias"], g["hn"]["bias"]])
    h = HIDDEN_DIM
    with jax.default_matmul_precision("float32"):
        layer = p["input_layer"]
        features = jax.nn.relu(obs @ layer["kernel"] + layer["bias"])
        gates = jnp.concatenate([features, hidden]) @ kernel + bias
        r = jax.nn.sigmoid(gates[0:h])
        z = jax.nn.sigmoid(gates[h : 2 * h])
        n = jnp.tanh(gates[2 * h : 3 * h] + r * gates[3 * h :])
        hidden = (1.0 - z) * n + z * hidden
        out = p["output_layer"]
        return hidden, hidden @ out["kernel"] + out["bias"]


def policy_step_unrolled(
    params: dict, hidden: jax.Array, obs: jax.Array
) -> tuple[jax.Array, jax.Array]:
    """:func:`policy_step` written on scalars (what the closed loop runs; same outputs).

    Args:
        params: Variables from :func:`load_params`.
        hidden: GRU hidden state, shape (16,).
        obs: Observation, shape (22,).

    Returns:
        ``(next_hidden, raw_action)``.
    """
    hidden, action = _network(params, _scalars(hidden), _scalars(obs))
    return jnp.stack(hidden), jnp.stack(action)


def _rotation(w: jax.Array, x: jax.Array, y: jax.Array, z: jax.Array) -> list:
    """Row-major rotation matrix of a unit quaternion, on scalars (as ``rotation_matrix``)."""
    return [
        1 - 2 * (y * y + z * z),
        2 * (x * y - w * z),
        2 * (x * z + w * y),
        2 * (x * y + w * z),
        1 - 2 * (x * x + z * z),
        2 * (y * z - w * x),
        2 * (x * z - w * y),
        2 * (y * z + w * x),
        1 - 2 * (x * x + y * y),
    ]


def _observation(
    state: QuadState, setpoint: Setpoint, previous_action: list, config: RaptorConfig
) -> list:
    """:func:`observation` as 22 scalars."""
    half = 0.5 * setpoint.yaw
    cy, sy = jnp.cos(half), jnp.sin(half)
    # The yaw frame's rotation, entries as rotation_matrix(yaw_quaternion(yaw)) computes them.
    c, s = 1 - 2 * (sy * sy), 2 * (cy * sy)

    def to_yaw_frame(d: list, limit: float) -> list:
        local = [c * d[0] + s * d[1], c * d[1] - s * d[0], d[2]]
        return [jnp.clip(e, -limit, limit) for e in local]

    p, v = _scalars(state.position), _scalars(state.velocity)
    p_ref, v_ref = _scalars(setpoint.position), _scalars(setpoint.velocity)
    pos_err = to_yaw_frame([p[i] - p_ref[i] for i in range(3)], config.max_position_error)
    vel_err = to_yaw_frame([v[i] - v_ref[i] for i in range(3)], config.max_velocity_error)
    # q_yaw^-1 (x) q with q_yaw = (cy, 0, 0, sy).
    qw, qx, qy, qz = _scalars(state.quaternion)
    relative = _rotation(cy * qw + sy * qz, cy * qx + sy * qy, cy * qy - sy * qx, cy * qz - sy * qw)
    omega = _scalars(state.angular_velocity)
    return pos_err + relative + vel_err + omega + list(previous_action)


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
    return jnp.stack(_observation(state, setpoint, _scalars(previous_action), config))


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
    obs = _observation(state, setpoint, _scalars(carry.previous_action), config)
    network = config.resolved_network()
    if network == "unrolled":
        hidden, action = _network(params, _scalars(carry.hidden), obs)
        hidden, action = jnp.stack(hidden), jnp.stack(action)
    elif network == "fused":
        hidden, action = _network_fused(params, carry.hidden, jnp.stack(obs))
    else:
        hidden, action = policy_step(params, carry.hidden, jnp.stack(obs))
    if config.calls_per_commit == 1:  # 100 Hz: every call commits (static, no select)
        return RaptorCarry(hidden=hidden, previous_action=action, calls=carry.calls + 1), action
    commit = carry.calls % config.calls_per_commit == 0
    next_carry = RaptorCarry(
        hidden=jnp.where(commit, hidden, carry.hidden),
        previous_action=jnp.where(commit, action, carry.previous_action),
        calls=carry.calls + 1,
    )
    return next_carry, action
