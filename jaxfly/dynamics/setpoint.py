"""The setpoint: position, velocity and acceleration feedforward, yaw. One type end to end.

The tracking bridge samples the planner's B-spline into it, every low-level policy tracks it,
and the MAVLink bridge streams it to PX4 (its ``trajectory_setpoint`` carries position and
velocity to RAPTOR; RAPTOR ignores acceleration). World ENU/FLU frame, z up.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct


@struct.dataclass
class Setpoint:
    """Reference for one quadrotor at one instant (batch with a leading axis).

    Attributes:
        position: Target position, world frame [m], shape (3,).
        velocity: Velocity feedforward, world frame [m/s], shape (3,).
        acceleration: Acceleration feedforward, world frame [m/s^2], shape (3,).
        yaw: Target heading about world z [rad], scalar.
    """

    position: jax.Array
    velocity: jax.Array
    acceleration: jax.Array
    yaw: jax.Array


def hold(position: jax.Array, yaw: float | jax.Array = 0.0) -> Setpoint:
    """A setpoint that holds ``position`` at rest with heading ``yaw``."""
    position = jnp.asarray(position)
    zeros = jnp.zeros_like(position)
    return Setpoint(
        position=position, velocity=zeros, acceleration=zeros, yaw=jnp.asarray(yaw, position.dtype)
    )
