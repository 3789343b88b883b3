"""The MJX backend: the same quadrotor stepped by MuJoCo XLA, batched over airframes.

Per step, outside MuJoCo: the motor command follows the asymmetric first-order lag in closed
form, and the actuators receive each rotor's *mean* thrust over the step (exact for the lag, so
the impulse matches the analytic model's); inside MuJoCo: RK4 of the free body with body-frame
site actuators, contacts when the obstacle layout has any slot. Per-world airframe values live
in the batched ``mjx.Model`` fields listed in :data:`BATCHED_FIELDS`, and a batched layout
(:mod:`jaxfly.dynamics.geometry`: one obstacle layout per world) adds :data:`GEOMETRY_FIELDS`;
:func:`params_in_axes` gives the matching ``in_axes`` pytree for ``jax.vmap``.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from flax import struct
from mujoco import mjx

from jaxfly.dynamics.airframe import N_ROTORS, Airframe, index_airframe
from jaxfly.dynamics.analytic import action_to_command
from jaxfly.dynamics.geometry import EMPTY, Geometry, mujoco_geoms, slot_names
from jaxfly.dynamics.mjx_model import (
    HULL_GEOM,
    QUAD_BODY,
    build_mjcf,
    hull_half_extents,
    rotor_gears,
)
from jaxfly.dynamics.state import QuadState, rotation_matrix

# mjx.Model fields that carry one value per world when the airframes are batched.
BATCHED_FIELDS = ("body_mass", "body_inertia", "site_pos", "actuator_gear", "geom_size")
# ... and with one obstacle layout per world (geometry.mujoco_geoms's keys).
GEOMETRY_FIELDS = {
    "geom_pos": "pos",
    "geom_quat": "quat",
    "geom_size": "size",
    "geom_rbound": "rbound",
    "geom_aabb": "aabb",
}


@struct.dataclass
class MjxParams:
    """Parameters of the MJX backend (single world or batched over worlds).

    Attributes:
        model: The MJX model; with a batch, the ``batched_fields`` have a leading axis.
        airframe: The airframe(s) (thrust curve and motor lag are applied outside MuJoCo).
        batched_fields: The model fields that carry one value per world (static).
    """

    model: mjx.Model
    airframe: Airframe
    batched_fields: tuple[str, ...] = struct.field(pytree_node=False, default=BATCHED_FIELDS)


@struct.dataclass
class MjxState:
    """State of the MJX backend: MuJoCo data plus what MuJoCo does not model."""

    data: mjx.Data
    rotor_state: jax.Array
    disturbance_force: jax.Array
    disturbance_torque: jax.Array


def compile_model(airframe: Airframe, layout: Geometry = EMPTY, dt: float = 0.01) -> mujoco.MjModel:
    """Compiles the MuJoCo C model of one airframe among a layout's obstacle slots."""
    return mujoco.MjModel.from_xml_string(build_mjcf(airframe, layout, dt))


def _per_world_fields(mj_model: mujoco.MjModel, airframes: Airframe) -> dict[str, np.ndarray]:
    """Values of :data:`BATCHED_FIELDS` for each airframe of a batch, shape (n, ...)."""
    n = airframes.batch_shape[0]
    body = mujoco.mj_name2id(mj_model, mujoco.mjtObj.mjOBJ_BODY, QUAD_BODY)
    hull = mujoco.mj_name2id(mj_model, mujoco.mjtObj.mjOBJ_GEOM, HULL_GEOM)
    site_ids = [
        mujoco.mj_name2id(mj_model, mujoco.mjtObj.mjOBJ_SITE, f"rotor{i}") for i in range(N_ROTORS)
    ]
    body_mass = np.tile(mj_model.body_mass, (n, 1))
    body_mass[:, body] = np.asarray(airframes.mass)
    body_inertia = np.tile(mj_model.body_inertia, (n, 1, 1))
    body_inertia[:, body] = np.asarray(airframes.inertia)
    site_pos = np.tile(mj_model.site_pos, (n, 1, 1))
    site_pos[:, site_ids] = np.asarray(airframes.rotor_positions)
    geom_size = np.tile(mj_model.geom_size, (n, 1, 1))
    geom_size[:, hull] = hull_half_extents(airframes)
    return {
        "body_mass": body_mass,
        "body_inertia": body_inertia,
        "site_pos": site_pos,
        "actuator_gear": rotor_gears(airframes),
        "geom_size": geom_size,
    }


def _per_world_geometry(
    mj_model: mujoco.MjModel, layout: Geometry, fields: dict[str, np.ndarray]
) -> None:
    """Writes a batched layout's slots into the (per-world) geometry fields, in place."""
    n = layout.batch_shape[0]
    ids = [
        mujoco.mj_name2id(mj_model, mujoco.mjtObj.mjOBJ_GEOM, name)
        for name, _ in slot_names(layout)
    ]
    values = mujoco_geoms(layout)
    for field, key in GEOMETRY_FIELDS.items():
        base = getattr(mj_model, field)
        target = fields.get(field)
        if target is None:
            target = np.tile(base, (n,) + (1,) * base.ndim)
        target[:, ids] = values[key]
        fields[field] = target


def make_params(airframes: Airframe, layout: Geometry = EMPTY, dt: float = 0.01) -> MjxParams:
    """Builds MJX parameters for one airframe or a batch (leading axis).

    Args:
        airframes: A single airframe or a batch.
        layout: Obstacle slots: one layout for every world, or (batched, leading axis the
            airframes') one per world.
        dt: Step length [s].

    Returns:
        The parameters; batched fields have a leading axis when ``airframes`` is batched.

    Raises:
        ValueError: If a batched layout's world count is not the airframes'.
    """
    batched = bool(airframes.batch_shape)
    if layout.batch_shape and layout.batch_shape != airframes.batch_shape[:1]:
        raise ValueError(
            f"a batched layout needs one airframe per world: layout {layout.batch_shape}, "
            f"airframes {airframes.batch_shape}"
        )
    template = index_airframe(airframes, 0) if batched else airframes
    mj_model = compile_model(template, layout, dt)
    model = mjx.put_model(mj_model)
    fields: dict[str, np.ndarray] = {}
    if batched:
        fields = _per_world_fields(mj_model, airframes)
    if layout.batch_shape and layout.has_geometry:
        _per_world_geometry(mj_model, layout, fields)
    model = model.tree_replace({k: jnp.asarray(v, np.float32) for k, v in fields.items()})
    return MjxParams(model=model, airframe=airframes, batched_fields=tuple(fields))


def params_in_axes(params: MjxParams) -> MjxParams:
    """The ``in_axes`` pytree for vmapping a batched :class:`MjxParams` (0 on batched leaves)."""
    model_axes = jax.tree_util.tree_map(lambda _: None, params.model)
    model_axes = model_axes.tree_replace({k: 0 for k in params.batched_fields})
    airframe_axes = jax.tree_util.tree_map(lambda _: 0, params.airframe)
    return MjxParams(model=model_axes, airframe=airframe_axes, batched_fields=params.batched_fields)


def init_state(params: MjxParams, state: QuadState) -> MjxState:
    """MJX state of one world from a :class:`QuadState` (unbatched; vmap for a batch)."""
    data = mjx.make_data(params.model)
    qpos = jnp.concatenate([state.position, state.quaternion]).astype(data.qpos.dtype)
    qvel = jnp.concatenate([state.velocity, state.angular_velocity]).astype(data.qvel.dtype)
    data = data.replace(qpos=qpos, qvel=qvel)
    return MjxState(
        data=mjx.forward(params.model, data),
        rotor_state=state.rotor_state,
        disturbance_force=state.disturbance_force,
        disturbance_torque=state.disturbance_torque,
    )


def quad_state(state: MjxState) -> QuadState:
    """The kinematic :class:`QuadState` view of an MJX state.

    The free joint holds the world-frame linear velocity and the body-frame angular velocity, as
    the analytic model does.
    """
    qpos, qvel = state.data.qpos, state.data.qvel
    return QuadState(
        position=qpos[0:3],
        quaternion=qpos[3:7],
        velocity=qvel[0:3],
        angular_velocity=qvel[3:6],
        rotor_state=state.rotor_state,
        disturbance_force=state.disturbance_force,
        disturbance_torque=state.disturbance_torque,
    )


def lag_step(
    airframe: Airframe, rotor_state: jax.Array, command: jax.Array, dt: float
) -> tuple[jax.Array, jax.Array]:
    """Closed-form motor lag over one step: the next state and the step's mean thrust per rotor.

    For ``u(t) = a + (u0 - a) exp(-t / tau)`` the mean of ``c0 + c1 u + c2 u^2`` over the step is
    exact; the rising/falling time constant is fixed over the step because the lag never
    overshoots the command.
    """
    tau = jnp.where(command >= rotor_state, airframe.motor_tau_rise, airframe.motor_tau_fall)
    decay = jnp.exp(-dt / tau)
    delta = rotor_state - command
    mean_e1 = tau / dt * (1.0 - decay)
    mean_e2 = tau / (2.0 * dt) * (1.0 - decay * decay)
    mean_u = command + delta * mean_e1
    mean_u2 = command * command + 2.0 * command * delta * mean_e1 + delta * delta * mean_e2
    c = airframe.thrust_coefficients
    mean_thrust = c[:, 0] + c[:, 1] * mean_u + c[:, 2] * mean_u2
    next_state = jnp.clip(command + delta * decay, airframe.action_min, airframe.action_max)
    return next_state, mean_thrust


def step(params: MjxParams, state: MjxState, action: jax.Array) -> MjxState:
    """Advances one world by the model's timestep under a raw action in [-1, 1].

    Args:
        params: Single-world parameters (vmap with :func:`params_in_axes` for a batch).
        state: The current MJX state.
        action: Raw action per rotor, order FR, BR, BL, FL.

    Returns:
        The next state.
    """
    airframe = params.airframe
    dt = params.model.opt.timestep
    command = action_to_command(airframe, action)
    next_rotor, mean_thrust = lag_step(airframe, state.rotor_state, command, dt)
    data = state.data
    body = data.xfrc_applied.shape[0] - 1  # the quadrotor is the last (only) body
    torque_world = rotation_matrix(data.qpos[3:7]) @ state.disturbance_torque
    wrench = jnp.concatenate([state.disturbance_force, torque_world]).astype(data.qpos.dtype)
    data = data.replace(
        ctrl=mean_thrust.astype(data.ctrl.dtype),
        xfrc_applied=data.xfrc_applied.at[body].set(wrench),
    )
    data = mjx.step(params.model, data)
    return state.replace(data=data, rotor_state=next_rotor)
