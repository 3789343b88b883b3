"""The analytic quadrotor model, term for term the l2f model RAPTOR was trained in.

Per rotor ``i`` with normalised motor state ``u_i``: thrust ``f_i = c0 + c1 u_i + c2 u_i^2`` along
the rotor's thrust direction, a reaction torque ``k_i f_i`` along its torque direction, and the
moment arm ``r_i x f_i``. The motors follow an asymmetric first-order lag towards the command
(``tau_rise`` when the command is at or above the state, else ``tau_fall``), integrated inside the
same classical RK4 step as the rigid body. After the step the quaternion is renormalised and the
motor state clamped to the action limits. There is no drag, as in l2f.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from jaxfly.dynamics.airframe import Airframe
from jaxfly.dynamics.state import QuadState

DEFAULT_DT = 0.01  # s; RAPTOR's native 100 Hz


def action_to_command(airframe: Airframe, action: jax.Array) -> jax.Array:
    """Maps a policy action in [-1, 1] to the normalised motor command, as l2f does.

    Args:
        airframe: The airframe (its action limits).
        action: Raw action, shape (4,); values outside [-1, 1] are clamped.

    Returns:
        Motor command in [action_min, action_max], shape (4,).
    """
    half_range = 0.5 * (airframe.action_max - airframe.action_min)
    clamped = jnp.clip(action, -1.0, 1.0)
    return clamped * half_range + airframe.action_min + half_range


def rotate(q: jax.Array, v: jax.Array) -> jax.Array:
    """Rotates ``v`` by quaternion ``q`` (w, x, y, z) with l2f's formula.

    ``v + w t + q_v x t`` with ``t = 2 q_v x v``; for a non-unit ``q`` (RK4 stages) this is what l2f
    computes, which keeps the two models equal stage by stage.
    """
    t = 2.0 * jnp.cross(q[1:], v)
    return v + q[0] * t + jnp.cross(q[1:], t)


def quaternion_derivative(q: jax.Array, omega: jax.Array) -> jax.Array:
    """``q_dot = 0.5 q * (0, omega)`` for body rates ``omega``."""
    w, x, y, z = q[0], q[1], q[2], q[3]
    wx, wy, wz = omega[0], omega[1], omega[2]
    return 0.5 * jnp.stack(
        [
            -x * wx - y * wy - z * wz,
            w * wx + y * wz - z * wy,
            w * wy + z * wx - x * wz,
            w * wz + x * wy - y * wx,
        ]
    )


def rotor_forces(airframe: Airframe, rotor_state: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Total body-frame force and torque of the four rotors.

    Args:
        airframe: A single airframe.
        rotor_state: Normalised motor states, shape (4,).

    Returns:
        ``(force, torque)``, each shape (3,), in the body frame.
    """
    c = airframe.thrust_coefficients
    magnitude = c[:, 0] + c[:, 1] * rotor_state + c[:, 2] * rotor_state * rotor_state
    thrust = airframe.rotor_thrust_directions * magnitude[:, None]
    reaction = airframe.rotor_torque_directions * (magnitude * airframe.torque_constant)[:, None]
    torque = jnp.sum(reaction + jnp.cross(airframe.rotor_positions, thrust), axis=0)
    return jnp.sum(thrust, axis=0), torque


def derivative(airframe: Airframe, state: QuadState, command: jax.Array) -> QuadState:
    """Time derivative of the state under a constant motor command.

    The disturbance fields are constants, so their derivative is zero.
    """
    force, torque = rotor_forces(airframe, state.rotor_state)
    accel = rotate(state.quaternion, force) / airframe.mass + airframe.gravity
    accel = accel + state.disturbance_force / airframe.mass
    omega = state.angular_velocity
    inertia = airframe.inertia
    angular_accel = (torque - jnp.cross(omega, inertia * omega) + state.disturbance_torque) / inertia
    tau = jnp.where(command >= state.rotor_state, airframe.motor_tau_rise, airframe.motor_tau_fall)
    return QuadState(
        position=state.velocity,
        quaternion=quaternion_derivative(state.quaternion, omega),
        velocity=accel,
        angular_velocity=angular_accel,
        rotor_state=(command - state.rotor_state) / tau,
        disturbance_force=jnp.zeros_like(state.disturbance_force),
        disturbance_torque=jnp.zeros_like(state.disturbance_torque),
    )


def _axpy(a: jax.Array | float, x: QuadState, y: QuadState) -> QuadState:
    return jax.tree_util.tree_map(lambda xi, yi: yi + a * xi, x, y)


def rk4(airframe: Airframe, state: QuadState, command: jax.Array, dt: float) -> QuadState:
    """One classical RK4 step of :func:`derivative`, with l2f's stage arithmetic."""
    k1 = derivative(airframe, state, command)
    k2 = derivative(airframe, _axpy(dt / 2, k1, state), command)
    k3 = derivative(airframe, _axpy(dt / 2, k2, state), command)
    k4 = derivative(airframe, _axpy(dt, k3, state), command)
    out = _axpy(dt / 6, k1, state)
    out = _axpy(dt / 3, k2, out)
    out = _axpy(dt / 3, k3, out)
    return _axpy(dt / 6, k4, out)


def post_integration(airframe: Airframe, state: QuadState) -> QuadState:
    """Renormalises the quaternion and clamps the motor state, as l2f does after each step."""
    q = state.quaternion / jnp.linalg.norm(state.quaternion)
    u = jnp.clip(state.rotor_state, airframe.action_min, airframe.action_max)
    return state.replace(quaternion=q, rotor_state=u)


def step(
    airframe: Airframe, state: QuadState, action: jax.Array, dt: float = DEFAULT_DT
) -> QuadState:
    """Advances one quadrotor by ``dt`` under a raw policy action.

    Args:
        airframe: A single airframe (vmap for batches).
        state: The current state.
        action: Raw action in [-1, 1] per rotor (clamped), motor order FR, BR, BL, FL.
        dt: Step length [s]; 10 ms is the l2f/RAPTOR rate.

    Returns:
        The next state.
    """
    command = action_to_command(airframe, action)
    return post_integration(airframe, rk4(airframe, state, command, dt))
