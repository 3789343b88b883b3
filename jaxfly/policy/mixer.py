"""Control allocation for the cascade: collective thrust and body torque to motor actions.

The allocation matrix comes from the airframe's geometry (rotor positions, thrust and torque
directions, torque constants). Saturation is resolved like PX4's multirotor mixer without airmode:
roll/pitch first, then yaw, then the collective thrust is shifted into the remaining room.
Finally the rotor thrust is mapped back through the airframe's quadratic thrust curve.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

from jaxfly.dynamics import Airframe

_YAW_BISECTION_STEPS = 12  # 2^-12 resolution on the yaw scale; fixed for jit.


@struct.dataclass
class Mixer:
    """Allocation data of one airframe.

    Attributes:
        collective: Rotor thrusts per newton of collective thrust, (4,).
        roll_pitch: Rotor thrusts per N m of roll and pitch torque, (4, 2).
        yaw: Rotor thrusts per N m of yaw torque, (4,).
        thrust_coefficients: c0, c1, c2 per rotor, (4, 3).
        thrust_min: Rotor thrust at the lowest command [N], (4,).
        thrust_max: Rotor thrust at the highest command [N], (4,).
        action_min: Lowest normalised motor command. action_max: Highest.
    """

    collective: jax.Array
    roll_pitch: jax.Array
    yaw: jax.Array
    thrust_coefficients: jax.Array
    thrust_min: jax.Array
    thrust_max: jax.Array
    action_min: jax.Array
    action_max: jax.Array


def _thrust(c: jax.Array, u: jax.Array) -> jax.Array:
    return c[:, 0] + c[:, 1] * u + c[:, 2] * u * u


def make_mixer(airframe: Airframe) -> Mixer:
    """Builds the allocation of one (unbatched) airframe; traceable (vmap it for batches)."""
    torque_per_thrust = (
        jnp.cross(airframe.rotor_positions, airframe.rotor_thrust_directions)
        + airframe.rotor_torque_directions * airframe.torque_constant[:, None]
    )
    # Rows: body-z force, roll, pitch, yaw torque; columns: rotors (thrust magnitudes).
    allocation = jnp.concatenate(
        [airframe.rotor_thrust_directions[:, 2][None, :], torque_per_thrust.T], axis=0
    )
    inverse = jnp.linalg.inv(allocation)
    c = airframe.thrust_coefficients
    ones = jnp.ones(c.shape[0], c.dtype)
    return Mixer(
        collective=inverse[:, 0],
        roll_pitch=inverse[:, 1:3],
        yaw=inverse[:, 3],
        thrust_coefficients=c,
        thrust_min=_thrust(c, airframe.action_min * ones),
        thrust_max=_thrust(c, airframe.action_max * ones),
        action_min=airframe.action_min,
        action_max=airframe.action_max,
    )


def _span(f: jax.Array) -> jax.Array:
    return jnp.max(f) - jnp.min(f)


def rotor_thrusts(mixer: Mixer, collective: jax.Array, torque: jax.Array) -> jax.Array:
    """Rotor thrusts [N] for a collective thrust [N] and body torque [N m], desaturated.

    Priority: roll/pitch torque (scaled down only if it alone exceeds the rotors' range), then yaw
    torque (scaled into the room left), then the collective (moved as little as possible so every
    rotor stays within its range).
    """
    room = jnp.min(mixer.thrust_max) - jnp.max(mixer.thrust_min)
    f_rp = mixer.roll_pitch @ torque[:2]
    f_rp = f_rp * jnp.minimum(1.0, room / jnp.maximum(_span(f_rp), 1e-12))
    f_yaw = mixer.yaw * torque[2]

    def fits(scale: jax.Array) -> jax.Array:
        return _span(f_rp + scale * f_yaw) <= room

    # The span is convex in the yaw scale and fits at 0, so bisection finds the largest fit.
    lo, hi = jnp.zeros(()), jnp.ones(())
    for _ in range(_YAW_BISECTION_STEPS):
        mid = 0.5 * (lo + hi)
        lo, hi = jnp.where(fits(mid), mid, lo), jnp.where(fits(mid), hi, mid)
    yaw_scale = jnp.where(fits(jnp.ones(())), 1.0, lo)
    f_torque = f_rp + yaw_scale * f_yaw
    w = mixer.collective
    low = jnp.max((mixer.thrust_min - f_torque) / w)
    high = jnp.min((mixer.thrust_max - f_torque) / w)
    collective = jnp.where(low <= high, jnp.clip(collective, low, high), 0.5 * (low + high))
    return jnp.clip(collective * w + f_torque, mixer.thrust_min, mixer.thrust_max)


def thrust_to_action(mixer: Mixer, thrust: jax.Array) -> jax.Array:
    """Inverts each rotor's thrust curve and maps the command to the action range [-1, 1]."""
    c0, c1, c2 = (mixer.thrust_coefficients[:, i] for i in range(3))
    disc = jnp.sqrt(jnp.maximum(c1 * c1 - 4.0 * c2 * (c0 - thrust), 0.0))
    quadratic = (-c1 + disc) / (2.0 * jnp.where(c2 == 0, 1.0, c2))
    linear = (thrust - c0) / jnp.where(c1 == 0, 1.0, c1)
    u = jnp.clip(jnp.where(c2 == 0, linear, quadratic), mixer.action_min, mixer.action_max)
    return 2.0 * (u - mixer.action_min) / (mixer.action_max - mixer.action_min) - 1.0
