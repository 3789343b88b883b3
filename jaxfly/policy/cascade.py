"""A PX4-style cascade: position -> velocity -> attitude -> body rate -> allocation.

This is the conventional hand-tuned stack that RAPTOR replaces. Instead of hand tuning, every gain
is derived from the airframe's nominal parameters (perfect model knowledge, the baseline's best
case):

* rate loop: a PD law on the body rates producing angular acceleration, scaled by the inertia; the
  D/P ratio equals the mean motor time constant, which cancels the motor lag pole so the loop
  behaves like a first-order system of bandwidth ``k_rate``;
* ``k_rate`` is the smaller of a fraction of the control rate (sampling delay) and a multiple of
  1 / motor time constant (the cancellation is only nominal: rise and fall constants differ);
* attitude, velocity and position bandwidths are fixed ratios below the next inner loop;
* collective thrust from mass and gravity; allocation from the rotor geometry and the thrust curve
  (:mod:`jaxfly.policy.mixer`).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
from flax import struct

from jaxfly.dynamics import Airframe, QuadState, rotation_matrix
from jaxfly.dynamics.setpoint import Setpoint
from jaxfly.policy.attitude import attitude_from_thrust_direction, attitude_rate_setpoint
from jaxfly.policy.mixer import Mixer, make_mixer, rotor_thrusts, thrust_to_action


@dataclasses.dataclass(frozen=True)
class CascadeConfig:
    """How gains follow from the airframe (hashable: a static jit argument).

    Attributes:
        control_rate_hz: Rate the controller is called at (its derivative and integral use it).
        rate_bandwidth_per_sample: ``k_rate <= this * control_rate_hz`` [rad/s per Hz].
        rate_bandwidth_per_lag: ``k_rate <= this / tau_motor`` [rad/s * s].
        attitude_ratio: ``k_att = k_rate * attitude_ratio``.
        velocity_ratio: ``k_vel = k_att * velocity_ratio``.
        position_ratio: ``k_pos = k_vel * position_ratio``.
        velocity_integral_ratio: ``ki_vel = k_vel * velocity_integral_ratio`` [1/s].
        integral_limit: Per-axis clamp of the integral term [m/s^2] (anti-windup).
        integral_zone_m: The integral only runs while the position error is below this [m]
            (conditional integration: it is for steady disturbances, not for transients).
        yaw_weight: Share of the yaw error in the attitude loop (PX4 default 0.4).
        max_tilt: Largest commanded tilt [rad].
        max_speed: Largest commanded speed [m/s].
        max_rate: Largest commanded body rate [rad/s] (roll, pitch, yaw).
        max_descent_accel: Largest commanded downward acceleration as a fraction of g.
    """

    control_rate_hz: int = 100
    rate_bandwidth_per_sample: float = 0.2
    rate_bandwidth_per_lag: float = 3.0
    attitude_ratio: float = 0.4
    velocity_ratio: float = 0.35
    position_ratio: float = 0.45
    velocity_integral_ratio: float = 0.5
    integral_limit: float = 5.0
    integral_zone_m: float = 1.0
    yaw_weight: float = 0.4
    max_tilt: float = 0.7853981633974483
    max_speed: float = 3.0
    max_rate: tuple[float, float, float] = (12.0, 12.0, 4.0)
    max_descent_accel: float = 0.7

    def __post_init__(self) -> None:
        if self.control_rate_hz <= 0:
            raise ValueError(f"cascade control rate must be > 0 Hz, got {self.control_rate_hz}")
        if not 0.0 <= self.yaw_weight <= 1.0:
            raise ValueError(f"cascade yaw_weight must be in [0, 1], got {self.yaw_weight}")


@struct.dataclass
class CascadeGains:
    """Everything the cascade needs to know about one airframe.

    Attributes:
        mass: [kg]. inertia: diagonal [kg m^2], (3,). gravity: world [m/s^2], (3,).
        k_pos: [1/s]. k_vel: [1/s]. ki_vel: [1/s^2]. k_att: [1/s], (3,).
        k_rate: [1/s]. kd_rate: [-] (multiplies the angular acceleration).
        mixer: Allocation and thrust curve.
    """

    mass: jax.Array
    inertia: jax.Array
    gravity: jax.Array
    k_pos: jax.Array
    k_vel: jax.Array
    ki_vel: jax.Array
    k_att: jax.Array
    k_rate: jax.Array
    kd_rate: jax.Array
    mixer: Mixer


@struct.dataclass
class CascadeCarry:
    """Controller memory: the velocity-error integral and the last body rates (for the D term)."""

    velocity_integral: jax.Array
    previous_angular_velocity: jax.Array


def derive_gains(config: CascadeConfig, airframe: Airframe) -> CascadeGains:
    """Gains of one (unbatched) airframe from its nominal parameters; traceable."""
    tau_motor = 0.5 * jnp.mean(airframe.motor_tau_rise + airframe.motor_tau_fall)
    k_rate = jnp.minimum(
        config.rate_bandwidth_per_sample * config.control_rate_hz,
        config.rate_bandwidth_per_lag / tau_motor,
    )
    k_att = k_rate * config.attitude_ratio
    k_vel = k_att * config.velocity_ratio
    return CascadeGains(
        mass=airframe.mass,
        inertia=airframe.inertia,
        gravity=airframe.gravity,
        k_pos=k_vel * config.position_ratio,
        k_vel=k_vel,
        ki_vel=k_vel * config.velocity_integral_ratio,
        k_att=jnp.stack([k_att, k_att, k_att]),
        k_rate=k_rate,
        kd_rate=k_rate * tau_motor,
        mixer=make_mixer(airframe),
    )


def init_carry(config: CascadeConfig, gains: CascadeGains, state: QuadState) -> CascadeCarry:
    """Zero integral; the D term starts from the current rates (no derivative kick)."""
    return CascadeCarry(
        velocity_integral=jnp.zeros_like(state.velocity),
        previous_angular_velocity=state.angular_velocity,
    )


def _acceleration_setpoint(
    config: CascadeConfig,
    gains: CascadeGains,
    carry: CascadeCarry,
    state: QuadState,
    setpoint: Setpoint,
) -> tuple[jax.Array, jax.Array]:
    """Position P and velocity PI: ``(world acceleration setpoint, next integral)``."""
    dt = 1.0 / config.control_rate_hz
    position_err = setpoint.position - state.position
    velocity_sp = setpoint.velocity + gains.k_pos * position_err
    speed = jnp.linalg.norm(velocity_sp)
    velocity_sp = velocity_sp * jnp.minimum(1.0, config.max_speed / jnp.maximum(speed, 1e-9))
    velocity_err = velocity_sp - state.velocity
    limit = config.integral_limit / jnp.maximum(gains.ki_vel, 1e-9)
    near = jnp.linalg.norm(position_err) < config.integral_zone_m
    integral = carry.velocity_integral + jnp.where(near, velocity_err * dt, 0.0)
    integral = jnp.clip(integral, -limit, limit)
    accel = setpoint.acceleration + gains.k_vel * velocity_err + gains.ki_vel * integral
    g = jnp.linalg.norm(gains.gravity)
    accel_z = jnp.maximum(accel[2], -config.max_descent_accel * g)
    # Tilt limit: the horizontal part may not exceed tan(max_tilt) times the vertical thrust.
    horizontal = accel[:2]
    max_horizontal = (accel_z + g) * jnp.tan(config.max_tilt)
    norm = jnp.linalg.norm(horizontal)
    horizontal = horizontal * jnp.minimum(1.0, max_horizontal / jnp.maximum(norm, 1e-9))
    return jnp.concatenate([horizontal, accel_z[None]]), integral


def control_step(
    config: CascadeConfig,
    gains: CascadeGains,
    carry: CascadeCarry,
    state: QuadState,
    setpoint: Setpoint,
) -> tuple[CascadeCarry, jax.Array]:
    """One controller call: ``(next_carry, action in [-1, 1])``, motor order FR, BR, BL, FL."""
    dt = 1.0 / config.control_rate_hz
    accel_sp, integral = _acceleration_setpoint(config, gains, carry, state, setpoint)
    force = gains.mass * (accel_sp - gains.gravity)
    body_z_sp = force / jnp.maximum(jnp.linalg.norm(force), 1e-9)
    body_z = rotation_matrix(state.quaternion)[:, 2]
    # Project onto the current thrust axis: no thrust towards the wrong side while re-orienting.
    collective = jnp.maximum(jnp.dot(force, body_z), 0.0)
    q_sp = attitude_from_thrust_direction(body_z_sp, setpoint.yaw)
    rate_sp = attitude_rate_setpoint(state.quaternion, q_sp, gains.k_att, config.yaw_weight)
    max_rate = jnp.asarray(config.max_rate, rate_sp.dtype)
    rate_sp = jnp.clip(rate_sp, -max_rate, max_rate)
    omega = state.angular_velocity
    angular_accel = (omega - carry.previous_angular_velocity) / dt
    desired_accel = gains.k_rate * (rate_sp - omega) - gains.kd_rate * angular_accel
    inertia = gains.inertia
    torque = inertia * desired_accel + jnp.cross(omega, inertia * omega)
    thrusts = rotor_thrusts(gains.mixer, collective, torque)
    action = thrust_to_action(gains.mixer, thrusts)
    return CascadeCarry(velocity_integral=integral, previous_angular_velocity=omega), action
