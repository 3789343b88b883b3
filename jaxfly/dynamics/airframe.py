"""The airframe parameters pytree and its validation.

An :class:`Airframe` holds every physical parameter of one quadrotor in the l2f (Learning to Fly)
parameterisation that RAPTOR was trained on. Batches of airframes are the same pytree with a leading
axis on every leaf (see :func:`jaxfly.dynamics.randomize.sample_airframes`).

Motor order everywhere is the Crazyflie/RAPTOR order **[front-right, back-right, back-left,
front-left]**; the body frame is FLU (x forward, y left, z up).
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

N_ROTORS = 4


def _array_module(*arrays: object) -> object:
    """NumPy for host values, ``jax.numpy`` once any value is a JAX array or tracer.

    Presets, validation and reports evaluate the derived quantities below on host airframes:
    in NumPy they run at once, where ``jax.numpy`` would compile a small program per operation
    and shape (tens of milliseconds each on a first run).
    """
    return jnp if any(isinstance(x, jax.Array) for x in arrays) else np


@struct.dataclass
class Airframe:
    """Physical parameters of one quadrotor (or a batch, with a leading axis on every leaf).

    Attributes:
        mass: Take-off mass [kg].
        inertia: Diagonal of the inertia tensor in the body frame [kg m^2], shape (3,).
        rotor_positions: Rotor hub positions in the body frame [m], shape (4, 3).
        rotor_thrust_directions: Unit thrust direction of each rotor in the body frame, (4, 3).
        rotor_torque_directions: Unit direction of each rotor's reaction (yaw) torque, (4, 3).
        thrust_coefficients: c0, c1, c2 of ``f = c0 + c1 u + c2 u^2`` [N] per rotor over the
            normalised motor state ``u`` in [action_min, action_max], shape (4, 3).
        torque_constant: Reaction torque per unit thrust [m] per rotor, shape (4,).
        motor_tau_rise: First-order motor time constant when speeding up [s], shape (4,).
        motor_tau_fall: First-order motor time constant when slowing down [s], shape (4,).
        action_min: Lower limit of the normalised motor command (l2f: 0).
        action_max: Upper limit of the normalised motor command (l2f: 1).
        gravity: Gravity vector in the world frame [m/s^2], shape (3,), z up.
        disturbance_force_std: Standard deviation of the constant random force drawn per episode
            [N] (l2f's ``disturbances.random_force.std``); 0 disables it.
    """

    mass: jax.Array
    inertia: jax.Array
    rotor_positions: jax.Array
    rotor_thrust_directions: jax.Array
    rotor_torque_directions: jax.Array
    thrust_coefficients: jax.Array
    torque_constant: jax.Array
    motor_tau_rise: jax.Array
    motor_tau_fall: jax.Array
    action_min: jax.Array
    action_max: jax.Array
    gravity: jax.Array
    disturbance_force_std: jax.Array

    @property
    def batch_shape(self) -> tuple[int, ...]:
        """Leading batch axes (``()`` for a single airframe)."""
        return tuple(np.shape(self.mass))

    def max_thrust(self) -> jax.Array:
        """Sum of the rotors' thrust at full command [N]."""
        c = self.thrust_coefficients
        xp = _array_module(c, self.action_max)
        u = xp.asarray(self.action_max)[..., None]
        return xp.sum(c[..., 0] + c[..., 1] * u + c[..., 2] * u * u, axis=-1)

    def thrust_to_weight(self) -> jax.Array:
        """Full-command thrust over weight."""
        return self.max_thrust() / (self.mass * self._gravity_norm())

    def _gravity_norm(self) -> jax.Array:
        xp = _array_module(self.gravity)
        return xp.linalg.norm(self.gravity, axis=-1)

    def torque_to_inertia(self) -> jax.Array:
        """l2f's torque-to-inertia ratio [rad/s^2]: |r_x| sqrt(2) T_rotor,max / J_xx."""
        per_rotor = self.thrust_to_weight() * self.mass * self._gravity_norm() / N_ROTORS
        arm = abs(self.rotor_positions[..., 0, 0])
        return arm * math.sqrt(2.0) * per_rotor / self.inertia[..., 0]

    def hover_command(self) -> jax.Array:
        """Normalised motor state that hovers (all rotors equal), per airframe."""
        c = self.thrust_coefficients[..., 0, :]
        xp = _array_module(c, self.mass, self.gravity)
        weight_per_rotor = self.mass * self._gravity_norm() / N_ROTORS
        c0, c1, c2 = c[..., 0] - weight_per_rotor, c[..., 1], c[..., 2]
        # Positive root of c2 u^2 + c1 u + c0 = 0; falls back to the linear case when c2 == 0.
        disc = xp.sqrt(xp.maximum(c1 * c1 - 4.0 * c2 * c0, 0.0))
        safe_c2 = xp.where(c2 == 0, 1.0, c2)
        quad = (-c1 + disc) / (2.0 * safe_c2)
        return xp.where(c2 == 0, -c0 / xp.where(c1 == 0, 1.0, c1), quad)

    def hover_action(self) -> jax.Array:
        """The action in [-1, 1] that maps to :meth:`hover_command` (all four rotors)."""
        u = self.hover_command()
        xp = _array_module(u, self.action_min, self.action_max)
        a = 2.0 * (u - self.action_min) / (self.action_max - self.action_min) - 1.0
        return xp.broadcast_to(xp.asarray(a)[..., None], (*np.shape(a), N_ROTORS))


_FIELD_SHAPES: dict[str, tuple[int, ...]] = {
    "mass": (),
    "inertia": (3,),
    "rotor_positions": (N_ROTORS, 3),
    "rotor_thrust_directions": (N_ROTORS, 3),
    "rotor_torque_directions": (N_ROTORS, 3),
    "thrust_coefficients": (N_ROTORS, 3),
    "torque_constant": (N_ROTORS,),
    "motor_tau_rise": (N_ROTORS,),
    "motor_tau_fall": (N_ROTORS,),
    "action_min": (),
    "action_max": (),
    "gravity": (3,),
    "disturbance_force_std": (),
}

_POSITIVE_FIELDS = ("mass", "inertia", "motor_tau_rise", "motor_tau_fall")
_NONNEGATIVE_FIELDS = ("torque_constant", "disturbance_force_std")


def make_airframe(**fields: object) -> Airframe:
    """Builds an :class:`Airframe` from array-likes and validates it.

    Args:
        **fields: One keyword per :class:`Airframe` field.

    Returns:
        The validated airframe with float leaves (float64 when x64 is enabled).

    Raises:
        ValueError: If a field is missing, unknown, of the wrong shape or out of range.
    """
    missing = sorted(set(_FIELD_SHAPES) - set(fields))
    unknown = sorted(set(fields) - set(_FIELD_SHAPES))
    if missing or unknown:
        raise ValueError(f"Airframe fields missing: {missing}, unknown: {unknown}")
    # Converted on the host and transferred: jnp.asarray would compile a program per field.
    dtype = jnp.result_type(float)
    airframe = Airframe(**{k: jax.device_put(np.asarray(v, dtype)) for k, v in fields.items()})
    validate_airframe(airframe)
    return airframe


def validate_airframe(airframe: Airframe) -> Airframe:
    """Checks shapes, finiteness and ranges of every field (single or batched airframe).

    Call it at Python boundaries (presets, file import, sampling); it is not traceable.

    Args:
        airframe: The airframe to check.

    Returns:
        The same airframe, for chaining.

    Raises:
        ValueError: With a message naming the offending field.
    """
    host = jax.tree_util.tree_map(np.asarray, airframe)  # checked on the host, in NumPy
    batch = np.shape(host.mass)
    for name, shape in _FIELD_SHAPES.items():
        value = np.asarray(getattr(host, name))
        if value.shape != (*batch, *shape):
            raise ValueError(
                f"Airframe.{name} must have shape {(*batch, *shape)} "
                f"(batch {batch} + {shape}), got {value.shape}"
            )
        if not np.all(np.isfinite(value)):
            raise ValueError(f"Airframe.{name} contains NaN or inf: {value}")
    for name in _POSITIVE_FIELDS:
        value = np.asarray(getattr(host, name))
        if np.any(value <= 0):
            raise ValueError(f"Airframe.{name} must be > 0, got {value}")
    for name in _NONNEGATIVE_FIELDS:
        value = np.asarray(getattr(host, name))
        if np.any(value < 0):
            raise ValueError(f"Airframe.{name} must be >= 0, got {value}")
    if np.any(np.asarray(host.action_min) >= np.asarray(host.action_max)):
        raise ValueError(
            "Airframe.action_min must be < Airframe.action_max (inverted or empty action limits), "
            f"got min={np.asarray(host.action_min)}, max={np.asarray(host.action_max)}"
        )
    for name in ("rotor_thrust_directions", "rotor_torque_directions"):
        norms = np.linalg.norm(np.asarray(getattr(host, name)), axis=-1)
        if np.any(np.abs(norms - 1.0) > 1e-6):
            raise ValueError(f"Airframe.{name} rows must be unit vectors, got norms {norms}")
    if np.any(np.asarray(host.thrust_to_weight()) <= 1.0):
        raise ValueError(
            "Airframe.thrust_coefficients give a thrust-to-weight ratio <= 1: the airframe "
            f"cannot hover (got {np.asarray(host.thrust_to_weight())})"
        )
    return airframe


def stack_airframes(airframes: list[Airframe]) -> Airframe:
    """Stacks single airframes into one batched pytree (leading axis)."""
    if not airframes:
        raise ValueError("stack_airframes needs at least one airframe")
    return jax.tree_util.tree_map(lambda *xs: jnp.stack(xs), *airframes)


def index_airframe(airframes: Airframe, i: int) -> Airframe:
    """Returns airframe ``i`` of a batch."""
    return jax.tree_util.tree_map(lambda x: x[i], airframes)
