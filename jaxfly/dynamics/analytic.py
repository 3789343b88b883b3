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


def rotor_forces(airframe: Airframe, rotor_state: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Total body-frame force and torque of the four rotors (array form, for controllers).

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


# The integrator below works on Python lists of scalars (one entry per state component) rather
# than on small arrays. Under ``vmap`` every scalar becomes one contiguous batch vector, so XLA
# emits long elementwise loops instead of many small (4, 3)-shaped kernels: with the batch axis
# last this is ~4x faster on CPU (see docs/benchmarks.md). The arithmetic is l2f's, term by term.
Scalars = list[jax.Array]


def _cross(a: Scalars, b: Scalars) -> Scalars:
    return [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]]


class _Constants:
    """Per-airframe constants of one step, unpacked to scalars once (not per RK4 stage)."""

    def __init__(self, airframe: Airframe, state: QuadState) -> None:
        directions = airframe.rotor_thrust_directions
        # Torque per newton of rotor thrust: reaction torque plus the moment arm r x d.
        moment = airframe.rotor_torque_directions * airframe.torque_constant[:, None]
        moment = moment + jnp.cross(airframe.rotor_positions, directions)
        self.thrust = [[airframe.thrust_coefficients[i, j] for j in range(3)] for i in range(4)]
        self.direction = [[directions[i, k] for k in range(3)] for i in range(4)]
        self.moment = [[moment[i, k] for k in range(3)] for i in range(4)]
        self.inv_mass = 1.0 / airframe.mass
        self.gravity = [airframe.gravity[k] for k in range(3)]
        self.inertia = [airframe.inertia[k] for k in range(3)]
        self.force = [state.disturbance_force[k] for k in range(3)]
        self.torque = [state.disturbance_torque[k] for k in range(3)]
        self.tau_rise = [airframe.motor_tau_rise[i] for i in range(4)]
        self.tau_fall = [airframe.motor_tau_fall[i] for i in range(4)]


def _derivative(k: _Constants, x: Scalars, command: Scalars) -> Scalars:
    """Time derivative of the 17 state scalars (p, q, v, omega, u) under a constant command."""
    q, v, omega, u = x[3:7], x[7:10], x[10:13], x[13:17]
    c = k.thrust
    magnitude = [c[i][0] + c[i][1] * u[i] + c[i][2] * u[i] * u[i] for i in range(4)]
    force = [sum(k.direction[i][a] * magnitude[i] for i in range(4)) for a in range(3)]
    torque = [sum(k.moment[i][a] * magnitude[i] for i in range(4)) for a in range(3)]
    # Rotation of the body force into the world as l2f computes it: v + w t + q_v x t, t = 2 q_v x v
    # (for the non-unit quaternions of RK4 stages this keeps both models equal stage by stage).
    t = [2.0 * e for e in _cross(q[1:], force)]
    qv_t = _cross(q[1:], t)
    accel = [
        (force[a] + q[0] * t[a] + qv_t[a] + k.force[a]) * k.inv_mass + k.gravity[a]
        for a in range(3)
    ]
    gyro = _cross(omega, [k.inertia[a] * omega[a] for a in range(3)])
    angular_accel = [(torque[a] - gyro[a] + k.torque[a]) / k.inertia[a] for a in range(3)]
    qw, qx, qy, qz = q
    wx, wy, wz = omega
    q_dot = [
        0.5 * (-qx * wx - qy * wy - qz * wz),
        0.5 * (qw * wx + qy * wz - qz * wy),
        0.5 * (qw * wy + qz * wx - qx * wz),
        0.5 * (qw * wz + qx * wy - qy * wx),
    ]
    u_dot = [
        (command[i] - u[i]) / jnp.where(command[i] >= u[i], k.tau_rise[i], k.tau_fall[i])
        for i in range(4)
    ]
    return v + q_dot + accel + angular_accel + u_dot


def _axpy(a: float, x: Scalars, y: Scalars) -> Scalars:
    return [yi + a * xi for xi, yi in zip(x, y, strict=True)]


def _unpack(state: QuadState) -> Scalars:
    arrays = (
        state.position,
        state.quaternion,
        state.velocity,
        state.angular_velocity,
        state.rotor_state,
    )
    return [arr[i] for arr in arrays for i in range(arr.shape[0])]


def rk4(airframe: Airframe, state: QuadState, command: jax.Array, dt: float) -> QuadState:
    """One classical RK4 step with l2f's stage arithmetic (no renormalisation or clamping)."""
    constants = _Constants(airframe, state)
    cmd = [command[i] for i in range(4)]
    x = _unpack(state)
    k1 = _derivative(constants, x, cmd)
    k2 = _derivative(constants, _axpy(dt / 2, k1, x), cmd)
    k3 = _derivative(constants, _axpy(dt / 2, k2, x), cmd)
    k4 = _derivative(constants, _axpy(dt, k3, x), cmd)
    y = _axpy(dt / 6, k4, _axpy(dt / 3, k3, _axpy(dt / 3, k2, _axpy(dt / 6, k1, x))))
    return state.replace(
        position=jnp.stack(y[0:3]),
        quaternion=jnp.stack(y[3:7]),
        velocity=jnp.stack(y[7:10]),
        angular_velocity=jnp.stack(y[10:13]),
        rotor_state=jnp.stack(y[13:17]),
    )


def post_integration(airframe: Airframe, state: QuadState) -> QuadState:
    """Renormalises the quaternion and clamps the motor state, as l2f does after each step."""
    q = state.quaternion / jnp.sqrt(jnp.sum(state.quaternion * state.quaternion))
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
