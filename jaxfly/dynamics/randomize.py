"""Airframe domain randomisation: RAPTOR's distribution of quadrotors, batched.

:func:`sample_airframes` follows l2f's ``_sample_initial_parameters`` (the procedure that sampled
RAPTOR's 1000 teacher airframes) step by step, starting from a nominal airframe (the Crazyflie):
thrust-to-weight, then mass uniform in linear size, thrust curve rescaled, torque-to-inertia, arm
length from the mass ratio and a random size deviation, inertia rescaled to hit the sampled
torque-to-inertia, then torque constant, disturbance force and motor time constants.
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp

from jaxfly.dynamics.airframe import N_ROTORS, Airframe
from jaxfly.dynamics.presets import crazyflie


@dataclasses.dataclass(frozen=True)
class RandomizationRanges:
    """Ranges of the airframe distribution; defaults are RAPTOR's (``raptor.md`` section 3).

    Attributes:
        thrust_to_weight: U(min, max) of full-command thrust over weight.
        mass: Mass range [kg]; sampled uniformly in linear size (cube root of mass).
        torque_to_inertia: U(min, max) [rad/s^2] of l2f's torque-to-inertia ratio.
        mass_size_deviation: sigma of the arm-length deviation factor. l2f draws
            ``f ~ N(-sigma, sigma)`` (its call passes ``-sigma`` as the mean) and maps ``f < 0`` to
            ``1 / (1 - f)``, ``f >= 0`` to ``1 + f``; we do the same.
        torque_constant: U(min, max) of the rotor torque constant [m], equal for all rotors.
        motor_tau_rise: U(min, max) of the rising motor time constant [s].
        motor_tau_fall: U(min, max) of the falling motor time constant [s].
        disturbance_force_max: The disturbance force std is
            ``U(0, max(T/W - 1, 0) * this) * T/W * m / 3`` [N], as in l2f; 0 disables it.
    """

    thrust_to_weight: tuple[float, float] = (1.5, 5.0)
    mass: tuple[float, float] = (0.02, 5.0)
    torque_to_inertia: tuple[float, float] = (40.0, 1200.0)
    mass_size_deviation: float = 0.1
    torque_constant: tuple[float, float] = (0.005, 0.05)
    motor_tau_rise: tuple[float, float] = (0.03, 0.10)
    motor_tau_fall: tuple[float, float] = (0.03, 0.30)
    disturbance_force_max: float = 0.3

    def __post_init__(self) -> None:
        for field in dataclasses.fields(self):
            value = getattr(self, field.name)
            if isinstance(value, tuple) and not (0 < value[0] <= value[1]):
                raise ValueError(
                    f"RandomizationRanges.{field.name} must satisfy 0 < min <= max, got {value}"
                )
        if self.thrust_to_weight[0] <= 1.0:
            raise ValueError("RandomizationRanges.thrust_to_weight min must be > 1 to hover")
        if self.mass_size_deviation < 0 or self.disturbance_force_max < 0:
            raise ValueError("mass_size_deviation and disturbance_force_max must be >= 0")


RAPTOR_RANGES = RandomizationRanges()


def _sample_one(key: jax.Array, nominal: Airframe, ranges: RandomizationRanges) -> Airframe:
    """One airframe from the distribution (unbatched; vmapped by :func:`sample_airframes`).

    The seven uniform draws come from one PRNG call and the size deviation's normal from one
    more: each call is a threefry expansion that XLA compiles separately, so a call per draw made
    the sampler of a sweep compile ~4x longer than the sweep's own rollout took to run.
    """
    k_uniform, k_normal = jax.random.split(key)
    u = jax.random.uniform(k_uniform, (7,), nominal.mass.dtype)
    g = jnp.linalg.norm(nominal.gravity)

    def between(i: int, bounds: tuple[float, float]) -> jax.Array:
        return bounds[0] + (bounds[1] - bounds[0]) * u[i]

    # 1. thrust-to-weight ~ U(min, max), relative to the nominal airframe's.
    tw = between(0, ranges.thrust_to_weight)
    factor_tw = tw / nominal.thrust_to_weight()
    # 2. mass: linear size ~ U(cbrt(m_min), cbrt(m_max)), mass = size^3.
    size = between(1, (ranges.mass[0] ** (1 / 3), ranges.mass[1] ** (1 / 3)))
    mass = jnp.clip(size**3, ranges.mass[0], ranges.mass[1])
    scale_relative = jnp.cbrt(mass / nominal.mass)
    # 3. thrust curve scaled by both factors.
    thrust_coefficients = nominal.thrust_coefficients * (factor_tw * mass / nominal.mass)
    # 4. torque-to-inertia ~ U(min, max), relative to the nominal arm and inertia at the new thrust.
    max_thrust_rotor = tw * mass * g / N_ROTORS
    tti_nominal = jnp.abs(nominal.rotor_positions[0, 0]) * jnp.sqrt(2.0) * max_thrust_rotor
    tti_nominal = tti_nominal / nominal.inertia[0]
    tti = between(2, ranges.torque_to_inertia)
    factor_tti = tti / tti_nominal
    # 5. arm length: cube-root mass scaling times a reciprocal-mapped size deviation.
    sigma = ranges.mass_size_deviation
    deviation = -sigma + sigma * jax.random.normal(k_normal, dtype=mass.dtype)
    size_factor = jnp.where(deviation < 0, 1.0 / (1.0 - deviation), 1.0 + deviation)
    rotor_distance_factor = scale_relative * size_factor
    # 6. inertia rescaled so the sampled torque-to-inertia holds with the new arm.
    inertia = nominal.inertia / (factor_tti / rotor_distance_factor)
    # 7. torque constant, disturbance force and motor time constants.
    torque_constant = between(3, ranges.torque_constant)
    surplus = jnp.maximum(tw - 1.0, 0.0)
    disturbance_multiple = u[4] * surplus * ranges.disturbance_force_max
    tau_rise = between(5, ranges.motor_tau_rise)
    tau_fall = between(6, ranges.motor_tau_fall)
    return nominal.replace(
        mass=mass,
        inertia=inertia,
        rotor_positions=nominal.rotor_positions * rotor_distance_factor,
        thrust_coefficients=thrust_coefficients,
        torque_constant=jnp.full((N_ROTORS,), torque_constant),
        motor_tau_rise=jnp.full((N_ROTORS,), tau_rise),
        motor_tau_fall=jnp.full((N_ROTORS,), tau_fall),
        disturbance_force_std=disturbance_multiple * tw * mass / 3.0,
    )


def sample_airframes(
    key: jax.Array,
    n: int,
    ranges: RandomizationRanges = RAPTOR_RANGES,
    nominal: Airframe | None = None,
) -> Airframe:
    """Samples ``n`` airframes as one pytree with a leading axis of size ``n``.

    Args:
        key: PRNG key.
        n: Number of airframes.
        ranges: The distribution (default: RAPTOR's).
        nominal: Airframe the sampling starts from (default: the Crazyflie, as in l2f).

    Returns:
        The batched airframes.

    Raises:
        ValueError: If ``n`` < 1.
    """
    if n < 1:
        raise ValueError(f"sample_airframes needs n >= 1, got {n}")
    nominal = crazyflie() if nominal is None else nominal
    if nominal.batch_shape:
        raise ValueError("sample_airframes needs a single (unbatched) nominal airframe")
    return _sample_batch(jax.random.split(key, n), nominal, ranges)


@functools.partial(jax.jit, static_argnums=2)
def _sample_batch(keys: jax.Array, nominal: Airframe, ranges: RandomizationRanges) -> Airframe:
    return jax.vmap(_sample_one, in_axes=(0, None, None))(keys, nominal, ranges)


def sample_disturbance(key: jax.Array, airframe: Airframe) -> jax.Array:
    """Draws the constant episode disturbance force [N], world frame, ``N(0, std)`` per axis."""
    return airframe.disturbance_force_std * jax.random.normal(key, (3,), airframe.mass.dtype)
