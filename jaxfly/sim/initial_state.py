"""Random initial states: l2f's ``init_90_deg`` distribution, for one drone (vmap for batches).

l2f (``operations_generic/30_sample_initial_state.h``, parameters ``init_90_deg``): with
probability ``guidance`` (0.1) the drone starts exactly at the target, level and at rest;
otherwise each position axis is U(-0.5, 0.5) m, the attitude is a rotation about a uniformly random
axis, each velocity axis U(-1, 1) m/s and each body-rate axis U(-1, 1) rad/s. In both cases every
motor starts at a uniform random state in the lower half of its range (relative rpm -1 .. 0).
The episode's constant disturbance force is drawn from the airframe's ``disturbance_force_std``.

The rotation angle is U(0, ``max_angle``) with ``max_angle`` = 90 degrees, the distribution l2f's
parameters name. (l2f 2.0.18's sampler ignores its limit and draws the angle from U(0, 1) rad;
set ``max_angle=1.0`` to reproduce that exactly.)
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp

from jaxfly.dynamics import Airframe, QuadState, sample_disturbance


@dataclasses.dataclass(frozen=True)
class InitialStateDistribution:
    """Parameters of the initial-state distribution (defaults: l2f's ``init_90_deg``).

    Attributes:
        guidance: Probability of starting at the target, level and at rest.
        max_position: Per-axis half-range of the position offset [m].
        max_angle: Largest rotation angle from level [rad].
        max_linear_velocity: Per-axis half-range of the velocity [m/s].
        max_angular_velocity: Per-axis half-range of the body rates [rad/s].
        rotor_min: Lowest initial motor state, as a fraction of the action range.
        rotor_max: Highest initial motor state, as a fraction of the action range.
        disturbance: Whether to draw the constant disturbance force.
    """

    guidance: float = 0.1
    max_position: float = 0.5
    max_angle: float = math.pi / 2
    max_linear_velocity: float = 1.0
    max_angular_velocity: float = 1.0
    rotor_min: float = 0.0
    rotor_max: float = 0.5
    disturbance: bool = True

    def __post_init__(self) -> None:
        if not 0.0 <= self.guidance <= 1.0:
            raise ValueError(f"guidance must be a probability, got {self.guidance}")
        if not 0.0 <= self.rotor_min <= self.rotor_max <= 1.0:
            raise ValueError("rotor_min/rotor_max must satisfy 0 <= min <= max <= 1")
        for name in ("max_position", "max_angle", "max_linear_velocity", "max_angular_velocity"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}")


L2F_INIT = InitialStateDistribution()


def attitude_from_uniforms(u: jax.Array, max_angle: float) -> jax.Array:
    """Rotation by U(0, max_angle) about an axis uniform on the sphere (l2f's construction).

    Args:
        u: Three U(0, 1) draws: the axis's azimuth, its height, the angle.
        max_angle: Largest rotation angle [rad].
    """
    phi = 2.0 * math.pi * u[0]
    cos_theta = 1.0 - 2.0 * u[1]
    sin_theta = jnp.sqrt(jnp.maximum(1.0 - cos_theta * cos_theta, 0.0))
    axis = jnp.stack([sin_theta * jnp.cos(phi), sin_theta * jnp.sin(phi), cos_theta])
    half = 0.5 * max_angle * u[2]
    return jnp.concatenate([jnp.cos(half)[None], jnp.sin(half) * axis])


# Where each uniform draw of one initial state sits in its one PRNG call.
_GUIDED, _POSITION, _ATTITUDE, _VELOCITY, _OMEGA, _ROTORS, _DRAWS = 0, 1, 4, 7, 10, 13, 17


def sample_initial_state(
    key: jax.Array,
    airframe: Airframe,
    distribution: InitialStateDistribution = L2F_INIT,
    target: jax.Array | None = None,
) -> QuadState:
    """One initial state around ``target`` (default: the origin).

    Every uniform draw comes from one PRNG call (and the disturbance from one more): each call
    is a threefry expansion that XLA compiles on its own.

    Args:
        key: PRNG key.
        airframe: A single airframe (action limits, disturbance std).
        distribution: The distribution.
        target: Position the offsets are relative to, (3,).

    Returns:
        The state.
    """
    dtype = airframe.mass.dtype
    k_uniform, k_force = jax.random.split(key)
    u = jax.random.uniform(k_uniform, (_DRAWS,), dtype)
    d = distribution
    guided = u[_GUIDED] < d.guidance

    def symmetric(start: int, half_range: float) -> jax.Array:
        return half_range * (2.0 * u[start : start + 3] - 1.0)

    zeros = jnp.zeros(3, dtype)
    offset = jnp.where(guided, zeros, symmetric(_POSITION, d.max_position))
    level = jnp.array([1.0, 0.0, 0.0, 0.0], dtype)
    tilted = attitude_from_uniforms(u[_ATTITUDE : _ATTITUDE + 3], d.max_angle)
    quaternion = jnp.where(guided, level, tilted)
    velocity = jnp.where(guided, zeros, symmetric(_VELOCITY, d.max_linear_velocity))
    omega = jnp.where(guided, zeros, symmetric(_OMEGA, d.max_angular_velocity))
    span = airframe.action_max - airframe.action_min
    rotor_lo = airframe.action_min + d.rotor_min * span
    rotor_hi = airframe.action_min + d.rotor_max * span
    rotors = rotor_lo + (rotor_hi - rotor_lo) * u[_ROTORS:_DRAWS]
    force = sample_disturbance(k_force, airframe) if d.disturbance else zeros
    target = zeros if target is None else jnp.asarray(target, dtype)
    return QuadState(
        position=target + offset,
        quaternion=quaternion,
        velocity=velocity,
        angular_velocity=omega,
        rotor_state=rotors,
        disturbance_force=force,
        disturbance_torque=zeros,
    )
