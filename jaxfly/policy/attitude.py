"""Quaternion attitude control, the way PX4's ``AttitudeControl`` does it, for one drone.

Pure functions of unit quaternions (w, x, y, z, body to world) and vectors in the world frame.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from jaxfly.dynamics import quaternion_multiply, rotation_matrix

# NumPy, not jnp: a module-level device array would start the XLA backend at import time, before
# jax.distributed.initialize() can run.
_CONJUGATE = np.array([1.0, -1.0, -1.0, -1.0])


def conjugate(q: jax.Array) -> jax.Array:
    """Inverse of a unit quaternion."""
    return q * _CONJUGATE.astype(q.dtype)


def quaternion_from_matrix(rot: jax.Array) -> jax.Array:
    """Unit quaternion (w >= 0) of a rotation matrix, branch-free (Shepperd's method).

    All four candidate formulas are computed and the numerically safest one (largest pivot) is
    selected, so the result is accurate for every rotation, including 180 degree turns.
    """
    m = rot
    trace = m[0, 0] + m[1, 1] + m[2, 2]
    pivots = jnp.stack([trace, m[0, 0], m[1, 1], m[2, 2]])
    candidates = jnp.stack(
        [
            jnp.stack([1.0 + trace, m[2, 1] - m[1, 2], m[0, 2] - m[2, 0], m[1, 0] - m[0, 1]]),
            jnp.stack(
                [m[2, 1] - m[1, 2], 1.0 + 2 * m[0, 0] - trace, m[0, 1] + m[1, 0], m[0, 2] + m[2, 0]]
            ),
            jnp.stack(
                [m[0, 2] - m[2, 0], m[0, 1] + m[1, 0], 1.0 + 2 * m[1, 1] - trace, m[1, 2] + m[2, 1]]
            ),
            jnp.stack(
                [m[1, 0] - m[0, 1], m[0, 2] + m[2, 0], m[1, 2] + m[2, 1], 1.0 + 2 * m[2, 2] - trace]
            ),
        ]
    )
    q = candidates[jnp.argmax(pivots)]
    q = q / jnp.linalg.norm(q)
    return jnp.where(q[0] < 0, -q, q)


def attitude_from_thrust_direction(body_z: jax.Array, yaw: jax.Array) -> jax.Array:
    """Attitude whose body z is ``body_z`` (unit, world) and whose heading is ``yaw``.

    The body x axis is the projection that keeps the yaw (PX4's ``bodyzToAttitude``); when body z
    is horizontal and aligned with the yaw's y axis the construction is degenerate and world z is
    used for body x instead.
    """
    y_c = jnp.stack([-jnp.sin(yaw), jnp.cos(yaw), jnp.zeros_like(yaw)])
    body_x = jnp.cross(y_c, body_z)
    norm = jnp.linalg.norm(body_x)
    fallback = jnp.array([0.0, 0.0, 1.0], body_z.dtype)
    body_x = jnp.where(norm > 1e-6, body_x / jnp.maximum(norm, 1e-12), fallback)
    body_y = jnp.cross(body_z, body_x)
    return quaternion_from_matrix(jnp.stack([body_x, body_y, body_z], axis=1))


def _rotation_between(a: jax.Array, b: jax.Array) -> jax.Array:
    """Shortest-arc quaternion rotating unit vector ``a`` onto unit vector ``b`` (a . b > -1)."""
    q = jnp.concatenate([jnp.atleast_1d(1.0 + jnp.dot(a, b)), jnp.cross(a, b)])
    return q / jnp.maximum(jnp.linalg.norm(q), 1e-12)


def attitude_rate_setpoint(
    q: jax.Array, q_desired: jax.Array, gains: jax.Array, yaw_weight: float
) -> jax.Array:
    """Body-rate setpoint [rad/s] that turns ``q`` towards ``q_desired``, tilt before yaw.

    PX4's algorithm: first the reduced attitude that only re-aligns the thrust axis, then the yaw
    part blended in with ``yaw_weight`` (< 1, yaw is the slow axis), then a proportional law on the
    quaternion error.

    Args:
        q: Current attitude.
        q_desired: Desired attitude.
        gains: Proportional gains per body axis [1/s], shape (3,).
        yaw_weight: Weight of the yaw error in [0, 1].
    """
    e_z = rotation_matrix(q)[:, 2]
    e_z_d = rotation_matrix(q_desired)[:, 2]
    # Thrust axis exactly opposite: the full attitude error already holds roll/pitch and yaw.
    opposite = jnp.dot(e_z, e_z_d) < -1.0 + 1e-6
    q_reduced = quaternion_multiply(_rotation_between(e_z, e_z_d), q)
    q_reduced = jnp.where(opposite, q_desired, q_reduced)
    q_mix = quaternion_multiply(conjugate(q_reduced), q_desired)
    q_mix = jnp.where(q_mix[0] < 0, -q_mix, q_mix)
    w = jnp.clip(q_mix[0], -1.0, 1.0)
    z = jnp.clip(q_mix[3], -1.0, 1.0)
    yaw_part = jnp.stack(
        [
            jnp.cos(yaw_weight * jnp.arccos(w)),
            jnp.zeros_like(w),
            jnp.zeros_like(w),
            jnp.sin(yaw_weight * jnp.arcsin(z)),
        ]
    )
    target = quaternion_multiply(q_reduced, yaw_part)
    q_err = quaternion_multiply(conjugate(q), target)
    return 2.0 * jnp.sign(jnp.where(q_err[0] == 0, 1.0, q_err[0])) * q_err[1:] * gains
