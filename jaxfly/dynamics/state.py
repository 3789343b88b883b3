"""The quadrotor state pytree and its constructors."""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

from jaxfly.dynamics.airframe import N_ROTORS, Airframe


@struct.dataclass
class QuadState:
    """Kinematic and actuator state of one quadrotor (world ENU/FLU, z up).

    Attributes:
        position: Position of the centre of mass in the world frame [m], shape (3,).
        quaternion: Attitude quaternion (w, x, y, z), body to world, shape (4,).
        velocity: Linear velocity in the world frame [m/s], shape (3,).
        angular_velocity: Body rates in the body frame (FLU) [rad/s], shape (3,).
        rotor_state: Normalised motor state ``u`` per rotor, in [action_min, action_max], (4,).
        disturbance_force: Constant external force in the world frame [N], shape (3,).
        disturbance_torque: Constant external torque in the body frame [N m], shape (3,).
    """

    position: jax.Array
    quaternion: jax.Array
    velocity: jax.Array
    angular_velocity: jax.Array
    rotor_state: jax.Array
    disturbance_force: jax.Array
    disturbance_torque: jax.Array


def hover_state(airframe: Airframe, position: jax.Array | None = None) -> QuadState:
    """A state at rest, level, with the rotors spinning at the hover command.

    Args:
        airframe: A single (unbatched) airframe.
        position: Initial position (default: origin).

    Returns:
        The state.
    """
    dtype = airframe.mass.dtype
    zeros = jnp.zeros(3, dtype)
    pos = zeros if position is None else jnp.asarray(position, dtype)
    return QuadState(
        position=pos,
        quaternion=jnp.array([1.0, 0.0, 0.0, 0.0], dtype),
        velocity=zeros,
        angular_velocity=zeros,
        rotor_state=jnp.full((N_ROTORS,), airframe.hover_command(), dtype),
        disturbance_force=zeros,
        disturbance_torque=zeros,
    )


def rotation_matrix(q: jax.Array) -> jax.Array:
    """Rotation matrix (body to world) of a unit quaternion (w, x, y, z)."""
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    rows = [
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ]
    return jnp.stack([jnp.stack(r, axis=-1) for r in rows], axis=-2)


def quaternion_multiply(a: jax.Array, b: jax.Array) -> jax.Array:
    """Hamilton product a * b of quaternions (w, x, y, z)."""
    aw, ax, ay, az = a[..., 0], a[..., 1], a[..., 2], a[..., 3]
    bw, bx, by, bz = b[..., 0], b[..., 1], b[..., 2], b[..., 3]
    return jnp.stack(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ],
        axis=-1,
    )


def yaw_quaternion(yaw: jax.Array) -> jax.Array:
    """Quaternion of a pure rotation about world z by ``yaw`` [rad]."""
    half = 0.5 * jnp.asarray(yaw)
    zero = jnp.zeros_like(half)
    return jnp.stack([jnp.cos(half), zero, zero, jnp.sin(half)], axis=-1)


def quaternion_conjugate(q: jax.Array) -> jax.Array:
    """Conjugate (inverse for unit quaternions) of (w, x, y, z)."""
    return q * jnp.array([1.0, -1.0, -1.0, -1.0], q.dtype)


def attitude_error(q_a: jax.Array, q_b: jax.Array) -> jax.Array:
    """Angle [rad] of the rotation between two quaternions.

    Uses ``2 atan2(|v|, |w|)`` of the relative quaternion rather than ``2 acos(q_a . q_b)``: the
    latter turns a norm error of 1e-7 (float32 storage) into a false angle of ~1e-3 rad.
    """
    rel = quaternion_multiply(quaternion_conjugate(q_a), q_b)
    return 2.0 * jnp.arctan2(jnp.linalg.norm(rel[..., 1:], axis=-1), jnp.abs(rel[..., 0]))
