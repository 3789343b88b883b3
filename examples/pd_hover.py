"""A policy of your own in jaxfly's contract: a geometric PD controller (Lee et al., 2010).

The policy is four pure functions over pytrees and a frozen config (docs/policies.md):
``bind`` turns the shared weights and one airframe into per-airframe parameters (here: the mass,
the inertia and the inverse of the rotor allocation, since this controller knows its airframe,
as RAPTOR does not), ``init`` makes the carry, ``step`` maps the state and the setpoint to four
motor commands in [-1, 1] (motor order FR, BR, BL, FL). jaxfly vmaps it over the airframes.

Fly it beside RAPTOR on the same 4,096 airframes (this folder on ``PYTHONPATH``)::

    PYTHONPATH=examples jaxfly sweep --policy raptor,pd_hover:make_policy --out out/pd_vs_raptor
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from jaxfly.dynamics import Airframe, QuadState, Setpoint, rotation_matrix
from jaxfly.policy import Policy


@dataclasses.dataclass(frozen=True)
class PdConfig:
    """Gains (per unit mass and inertia, so they carry over airframes) and the call rate."""

    control_rate_hz: int = 100
    kp: float = 4.0  # position [1/s^2]
    kd: float = 3.0  # velocity [1/s]
    k_attitude: float = 60.0  # attitude [1/s^2]
    k_rate: float = 12.0  # body rates [1/s]
    max_tilt_accel: float = 8.0  # horizontal acceleration limit [m/s^2]


def bind(config: PdConfig, shared: dict, airframe: Airframe) -> dict:
    """Per-airframe parameters: mass, inertia, gravity, allocation inverse, thrust curves."""
    del config, shared  # no weights: the gains live in the config
    torque_per_thrust = (
        jnp.cross(airframe.rotor_positions, airframe.rotor_thrust_directions)
        + airframe.rotor_torque_directions * airframe.torque_constant[:, None]
    )
    # Rows: collective thrust, roll, pitch, yaw torque; columns: the four rotors' thrusts.
    allocation = jnp.concatenate(
        [airframe.rotor_thrust_directions[:, 2][None, :], torque_per_thrust.T], axis=0
    )
    return {
        "mass": airframe.mass,
        "inertia": airframe.inertia,
        "gravity": airframe.gravity,
        "allocation_inverse": jnp.linalg.inv(allocation),
        "thrust_coefficients": airframe.thrust_coefficients,
        "action_min": airframe.action_min,
        "action_max": airframe.action_max,
    }


def init(config: PdConfig, params: dict, airframe: Airframe, state: QuadState) -> jax.Array:
    """No memory: the carry is a placeholder scalar."""
    del config, params, airframe, state
    return jnp.zeros(())


def _vee(m: jax.Array) -> jax.Array:
    return jnp.stack([m[2, 1], m[0, 2], m[1, 0]])


def _desired_rotation(z_axis: jax.Array, yaw: jax.Array) -> jax.Array:
    heading = jnp.stack([jnp.cos(yaw), jnp.sin(yaw), jnp.zeros_like(yaw)])
    y_axis = jnp.cross(z_axis, heading)
    y_axis = y_axis / jnp.maximum(jnp.linalg.norm(y_axis), 1e-6)
    return jnp.stack([jnp.cross(y_axis, z_axis), y_axis, z_axis], axis=1)


def _thrust_to_action(params: dict, thrust: jax.Array) -> jax.Array:
    """Inverts f = c0 + c1 u + c2 u^2 per rotor, then maps u to [-1, 1]."""
    c0, c1, c2 = (params["thrust_coefficients"][:, i] for i in range(3))
    root = jnp.sqrt(jnp.maximum(c1 * c1 - 4.0 * c2 * (c0 - thrust), 0.0))
    u = jnp.where(c2 > 0, (-c1 + root) / (2.0 * jnp.where(c2 > 0, c2, 1.0)), (thrust - c0) / c1)
    lo, hi = params["action_min"], params["action_max"]
    return jnp.clip(2.0 * (u - lo) / (hi - lo) - 1.0, -1.0, 1.0)


def step(
    config: PdConfig, params: dict, carry: jax.Array, state: QuadState, setpoint: Setpoint
) -> tuple[jax.Array, jax.Array]:
    """One call: ``(carry, action in [-1, 1])``."""
    accel = (
        config.kp * (setpoint.position - state.position)
        + config.kd * (setpoint.velocity - state.velocity)
        + setpoint.acceleration
    )
    horizontal = jnp.linalg.norm(accel[:2])
    accel = accel.at[:2].multiply(jnp.minimum(1.0, config.max_tilt_accel / (horizontal + 1e-9)))
    force = params["mass"] * (accel - params["gravity"])
    rotation = rotation_matrix(state.quaternion)
    collective = jnp.maximum(jnp.dot(force, rotation[:, 2]), 0.0)
    desired = _desired_rotation(force / jnp.maximum(jnp.linalg.norm(force), 1e-6), setpoint.yaw)
    error = 0.5 * _vee(desired.T @ rotation - rotation.T @ desired)
    omega = state.angular_velocity
    inertia = params["inertia"]
    torque = inertia * (-config.k_attitude * error - config.k_rate * omega) + jnp.cross(
        omega, inertia * omega
    )
    return carry, _thrust_to_action(params, _desaturated(params, collective, torque))


def _desaturated(params: dict, collective: jax.Array, torque: jax.Array) -> jax.Array:
    """Rotor thrusts for the torque first: the collective moves so every rotor stays in range.

    Without this, a saturated rotor drops the torque, and a low thrust-to-weight airframe
    tumbling out of a 90 degree tilt never rights itself.
    """
    inverse = params["allocation_inverse"]
    c = params["thrust_coefficients"]
    u_max = params["action_max"]
    f_max = c[:, 0] + c[:, 1] * u_max + c[:, 2] * u_max * u_max
    per_collective, from_torque = inverse[:, 0], inverse[:, 1:] @ torque
    low = jnp.max((0.0 - from_torque) / per_collective)
    high = jnp.min((f_max - from_torque) / per_collective)
    collective = jnp.where(low <= high, jnp.clip(collective, low, high), 0.5 * (low + high))
    return jnp.clip(per_collective * collective + from_torque, 0.0, f_max)


def make_policy(config: PdConfig | None = None) -> tuple[Policy, dict]:
    """``(Policy, params)``: what ``--policy pd_hover:make_policy`` calls (no arguments)."""
    config = PdConfig() if config is None else config
    return Policy("pd_hover", config, bind, init, step), {}
