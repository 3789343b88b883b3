"""The MJX backend: against the analytic model, against MuJoCo C, batching, contacts."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from jaxfly.dynamics import (
    crazyflie,
    hover_state,
    index_airframe,
    mjx_backend,
    sample_airframes,
    stack_airframes,
    step,
)
from jaxfly.dynamics.backends import build, get_backend, vmap_init, vmap_step
from jaxfly.dynamics.geometry import layout_from_rows

# The MJX step feeds each rotor's exact mean thrust over the step while the analytic RK4 varies
# the thrust inside the step; the difference is second order in dt and stays under 1 mm over 1 s
# of aggressive random flight (measured worst case ~5e-4 m over sampled airframes).
_MJX_VS_ANALYTIC_M = 1e-3
# MJX in float32 against MuJoCo C in float64, one step from the same data (mjx forward_test uses
# 1e-5 for float32 as well).
_MJX_VS_C_TOL = 1e-5

N_WORLDS = 8


@pytest.fixture(scope="module")
def batch():
    airframes = sample_airframes(jax.random.key(0), N_WORLDS)
    backend, params = build("mjx", airframes)
    states0 = jax.vmap(hover_state)(airframes)
    init = jax.jit(lambda p, s: vmap_init(backend, p, s))
    noise = jax.random.uniform(jax.random.key(1), (100, N_WORLDS, 4), minval=-1, maxval=1)
    actions = jax.vmap(lambda af: af.hover_action())(airframes)[None] + 0.05 * noise
    # One jitted batched step for the module's tests (an MJX step compiles for ~20 s on a CPU).
    batched_step = jax.jit(vmap_step(backend, params))
    return airframes, backend, params, states0, init(params, states0), actions, batched_step


def test_mjx_matches_analytic_after_one_second(batch):
    airframes, backend, params, states0, mjx_states, actions, batched_step = batch
    analytic_step = jax.jit(jax.vmap(step))
    analytic = states0
    for a in actions:  # 100 steps of 10 ms
        mjx_states = batched_step(params, mjx_states, a)
        analytic = analytic_step(airframes, analytic, a)
    ours = jax.vmap(backend.observe)(mjx_states)
    error = np.max(np.abs(np.asarray(ours.position) - np.asarray(analytic.position)))
    assert error <= _MJX_VS_ANALYTIC_M
    # The flight was not trivial: the airframes moved and rotated.
    assert np.max(np.abs(np.asarray(analytic.position))) > 0.05


def test_batched_model_carries_each_airframe(batch):
    airframes, _, params, *_ = batch
    body = params.model.body_mass.shape[-1] - 1
    np.testing.assert_allclose(params.model.body_mass[:, body], airframes.mass, rtol=1e-6)
    np.testing.assert_allclose(params.model.body_inertia[:, body], airframes.inertia, rtol=1e-6)
    np.testing.assert_allclose(params.model.site_pos, airframes.rotor_positions, rtol=1e-6)


def test_vmap_equals_loop(batch):
    airframes, backend, params, states0, mjx_states, actions, batched_step = batch
    batched = batched_step(params, mjx_states, actions[0])
    single_step = jax.jit(backend.step)
    for i in (0, N_WORLDS - 1):
        single_params = mjx_backend.make_params(index_airframe(airframes, i))
        single_state = jax.jit(backend.init)(
            single_params, jax.tree_util.tree_map(lambda x, i=i: x[i], states0)
        )
        single = single_step(single_params, single_state, actions[0, i])
        np.testing.assert_allclose(single.data.qpos, batched.data.qpos[i], atol=1e-6)
        np.testing.assert_allclose(single.data.qvel, batched.data.qvel[i], atol=1e-5)


def test_step_matches_mujoco_c():
    """One MJX step equals ``mujoco.mj_step`` on the compiled C model with the same ctrl."""
    airframe = crazyflie()
    params = mjx_backend.make_params(airframe)
    state = hover_state(airframe, jnp.array([0.1, -0.2, 1.0])).replace(
        angular_velocity=jnp.array([0.3, -0.2, 0.5]), velocity=jnp.array([0.2, 0.1, -0.1])
    )
    action = airframe.hover_action() + jnp.array([0.1, -0.05, 0.02, 0.0])
    ours = jax.jit(mjx_backend.step)(params, jax.jit(mjx_backend.init_state)(params, state), action)

    mj_model = mjx_backend.compile_model(airframe)
    mj_data = mujoco.MjData(mj_model)
    mj_data.qpos[:] = np.concatenate([state.position, state.quaternion])
    mj_data.qvel[:] = np.concatenate([state.velocity, state.angular_velocity])
    command = np.asarray(jax.numpy.clip(action, -1, 1) * 0.5 + 0.5)
    _, mean_thrust = mjx_backend.lag_step(airframe, state.rotor_state, jnp.asarray(command), 0.01)
    mj_data.ctrl[:] = np.asarray(mean_thrust)
    mujoco.mj_step(mj_model, mj_data)
    np.testing.assert_allclose(ours.data.qpos, mj_data.qpos, atol=_MJX_VS_C_TOL)
    np.testing.assert_allclose(ours.data.qvel, mj_data.qvel, atol=_MJX_VS_C_TOL)


def test_contacts_follow_the_layout():
    empty = mjx_backend.compile_model(crazyflie())
    assert empty.opt.disableflags & mujoco.mjtDisableBit.mjDSBL_CONTACT
    layout = layout_from_rows(
        cylinders=[[0.0, 2.0, 0.1, 0.0, 2.0]],
        boxes=[[2.0, 0.0, 1.0, 0.5, 0.5, 1.0, 0.3]],
        capsules=[[0.0, -2.0, 0.5, 0.0, -2.0, 1.5, 0.1]],
        floor_z=0.0,
    )
    with_layout = mjx_backend.compile_model(crazyflie(), layout)
    assert not with_layout.opt.disableflags & mujoco.mjtDisableBit.mjDSBL_CONTACT
    assert with_layout.ngeom == 5  # floor, cylinder (as a capsule), box, capsule and the hull


def test_each_world_collides_with_its_own_layout():
    """Two worlds, one model: a floor in the first, a box 1 m lower in the second.

    The second world's floor and the cylinder slot of both are masked, so parked out of reach.
    """
    airframes = stack_airframes([crazyflie(), crazyflie()])
    layout = layout_from_rows(
        cylinders=[[[0.0, 0.0, 0.3, -3.0, 3.0]]] * 2,
        cylinder_mask=[[False], [False]],
        boxes=[[[0.0, 0.0, -1.5, 0.5, 0.5, 0.5, 0.4]]] * 2,
        box_mask=[[False], [True]],
        floor_z=[0.0, float("nan")],
    )
    backend, params = build("mjx", airframes, layout)
    assert "geom_pos" in params.batched_fields
    start = jax.vmap(hover_state)(airframes, jnp.array([[0.0, 0.0, 0.2]] * 2))
    states = jax.jit(lambda p, s: vmap_init(backend, p, s))(params, start)
    step_fn = jax.jit(vmap_step(backend, params))
    off = -jnp.ones((2, 4))
    for _ in range(100):  # 1 s with the motors off: free fall would reach z = -4.7 m
        states = step_fn(params, states, off)
    z = np.asarray(jax.vmap(backend.observe)(states).position[:, 2])
    assert -0.02 < z[0] < 0.05  # on the floor
    assert -1.02 < z[1] < -0.95  # on the box's top face, 1 m lower


def test_analytic_backend_rejects_layouts():
    with pytest.raises(ValueError, match="use --backend mjx"):
        build("analytic", crazyflie(), layout_from_rows(floor_z=0.0))


def test_unknown_backend():
    with pytest.raises(ValueError, match="known: analytic, mjx"):
        get_backend("bullet")
