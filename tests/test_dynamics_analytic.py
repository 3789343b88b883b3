"""The analytic model: physics sanity, transform equivalences, recompilation, validation."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxfly.dynamics import (
    QuadState,
    crazyflie,
    get_preset,
    hover_state,
    index_airframe,
    micro,
    sample_airframes,
    step,
    x500,
)
from jaxfly.dynamics.airframe import make_airframe, validate_airframe

# float32 round-off over a few hundred RK4 steps stays well below this; differences between
# jit and eager come only from XLA fusion reordering floating-point operations.
_EQUIV_TOL = 1e-5

jit_step = jax.jit(step)


def _rollout_loop(airframe, state, actions):
    for a in actions:
        state = jit_step(airframe, state, a)
    return state


@pytest.mark.parametrize("name", ["crazyflie", "micro", "x500"])
def test_hover_holds_altitude(name):
    airframe = get_preset(name)
    state = hover_state(airframe, jnp.array([0.0, 0.0, 1.0]))
    action = airframe.hover_action()
    for _ in range(200):
        state = jit_step(airframe, state, action)
    np.testing.assert_allclose(state.position, [0.0, 0.0, 1.0], atol=1e-4)
    # float32: the hover command is solved in float32; its residual integrates to ~1e-4 m/s in 2 s.
    np.testing.assert_allclose(state.velocity, 0.0, atol=5e-4)


def test_free_fall_follows_gravity():
    airframe = crazyflie()
    state = hover_state(airframe).replace(rotor_state=jnp.zeros(4))
    off = -jnp.ones(4)
    for _ in range(100):  # 1 s with the motors off (c0 adds a tiny thrust)
        state = jit_step(airframe, state, off)
    c0_accel = 4 * airframe.thrust_coefficients[0, 0] / airframe.mass
    expected = 0.5 * (-9.81 + c0_accel) * 1.0**2
    np.testing.assert_allclose(state.position[2], expected, rtol=1e-4)
    np.testing.assert_allclose(state.position[:2], 0.0, atol=1e-7)


def test_yaw_torque_sign():
    """Spinning up the counter-clockwise-torque rotors (torque dir +z: BR, FL) yaws left (+z)."""
    airframe = crazyflie()
    state = hover_state(airframe)
    hover = airframe.hover_action()
    action = hover + jnp.array([-0.1, 0.1, -0.1, 0.1])
    for _ in range(10):
        state = jit_step(airframe, state, action)
    assert state.angular_velocity[2] > 0.1
    np.testing.assert_allclose(state.angular_velocity[:2], 0.0, atol=1e-6)


def test_roll_pitch_signs():
    """FLU axes: thrust on the right rotors rolls negative, on the front rotors pitches negative.

    More thrust on the right rotors (FR, BR) lifts the right side, a negative rate about x; more
    thrust on the front rotors lifts the nose, a negative rate about y.
    """
    airframe = crazyflie()
    hover = airframe.hover_action()
    right = jit_step(airframe, hover_state(airframe), hover + jnp.array([0.1, 0.1, -0.1, -0.1]))
    front = jit_step(airframe, hover_state(airframe), hover + jnp.array([0.1, -0.1, -0.1, 0.1]))
    assert right.angular_velocity[0] < 0
    assert front.angular_velocity[1] < 0


def test_motor_lag_rise_fall_asymmetry():
    airframe = crazyflie()
    state = hover_state(airframe).replace(rotor_state=jnp.full(4, 0.5))
    up = jit_step(airframe, state, jnp.full(4, 1.0))  # command 1.0
    down = jit_step(airframe, state, jnp.full(4, -1.0))  # command 0.0
    dt = 0.01
    expected_up = 1.0 + (0.5 - 1.0) * np.exp(-dt / float(airframe.motor_tau_rise[0]))
    expected_down = 0.0 + 0.5 * np.exp(-dt / float(airframe.motor_tau_fall[0]))
    np.testing.assert_allclose(up.rotor_state, expected_up, rtol=1e-5)
    np.testing.assert_allclose(down.rotor_state, expected_down, rtol=1e-5)
    # Rising is faster than falling on the Crazyflie (tau 0.055 s vs 0.249 s).
    assert (up.rotor_state[0] - 0.5) > (0.5 - down.rotor_state[0])


def test_actions_are_clamped():
    airframe = crazyflie()
    state = hover_state(airframe)
    a = jit_step(airframe, state, jnp.full(4, 5.0))
    b = jit_step(airframe, state, jnp.full(4, 1.0))
    np.testing.assert_array_equal(a.rotor_state, b.rotor_state)


def _random_actions(key, airframe, n):
    return airframe.hover_action() + 0.2 * jax.random.uniform(key, (n, 4), minval=-1, maxval=1)


def test_jit_equals_eager():
    airframe = micro()
    state = hover_state(airframe)
    actions = _random_actions(jax.random.key(0), airframe, 20)
    eager, jitted = state, state
    for a in actions:
        eager = step(airframe, eager, a)
        jitted = jit_step(airframe, jitted, a)
    for x, y in zip(
        jax.tree_util.tree_leaves(eager), jax.tree_util.tree_leaves(jitted), strict=True
    ):
        np.testing.assert_allclose(x, y, atol=_EQUIV_TOL)


def test_vmap_equals_loop():
    airframes = sample_airframes(jax.random.key(1), 8)
    states = jax.vmap(hover_state)(airframes)
    actions = jax.vmap(lambda af: af.hover_action())(airframes) + 0.1
    batched = jax.jit(jax.vmap(step))(airframes, states, actions)
    for i in range(8):
        single = jit_step(
            index_airframe(airframes, i),
            jax.tree_util.tree_map(lambda x, i=i: x[i], states),
            actions[i],
        )
        for x, y in zip(
            jax.tree_util.tree_leaves(single), jax.tree_util.tree_leaves(batched), strict=True
        ):
            np.testing.assert_allclose(x, y[i], atol=_EQUIV_TOL)


def test_scan_equals_loop():
    airframe = x500()
    state = hover_state(airframe)
    actions = _random_actions(jax.random.key(2), airframe, 50)

    @jax.jit
    def scanned(state, actions):
        return jax.lax.scan(lambda s, a: (step(airframe, s, a), None), state, actions)[0]

    looped = _rollout_loop(airframe, state, actions)
    for x, y in zip(
        jax.tree_util.tree_leaves(looped),
        jax.tree_util.tree_leaves(scanned(state, actions)),
        strict=True,
    ):
        np.testing.assert_allclose(x, y, atol=_EQUIV_TOL)


def test_no_recompilation_on_second_call():
    fn = jax.jit(jax.vmap(step))
    airframes = sample_airframes(jax.random.key(3), 4)
    states = jax.vmap(hover_state)(airframes)
    actions = jnp.zeros((4, 4))
    fn(airframes, states, actions)
    other = sample_airframes(jax.random.key(4), 4)
    fn(other, jax.vmap(hover_state)(other), actions + 0.1)
    assert fn._cache_size() == 1


def test_finite_gradients():
    airframe = crazyflie()

    def final_height(actions):
        state = hover_state(airframe)
        state = jax.lax.scan(lambda s, a: (step(airframe, s, a), None), state, actions)[0]
        return state.position[2]

    grad = jax.grad(final_height)(jnp.tile(airframe.hover_action(), (30, 1)))
    assert np.all(np.isfinite(grad))
    assert np.any(grad != 0)


@pytest.mark.parametrize(
    ("field", "value", "message"),
    [
        ("mass", -1.0, "Airframe.mass must be > 0"),
        ("mass", float("nan"), "Airframe.mass contains NaN"),
        ("inertia", [1e-5, 1e-5], "Airframe.inertia must have shape"),
        ("action_min", 1.0, "Airframe.action_min must be < Airframe.action_max"),
        ("motor_tau_rise", [0.05, 0.05, 0.0, 0.05], "Airframe.motor_tau_rise must be > 0"),
        ("rotor_thrust_directions", [[0, 0, 2]] * 4, "rotor_thrust_directions rows must be unit"),
    ],
)
def test_invalid_airframes_name_the_field(field, value, message):
    fields = {k: np.asarray(v) for k, v in vars(crazyflie()).items()}
    fields[field] = value
    with pytest.raises(ValueError, match=message):
        make_airframe(**fields)


def test_weak_thrust_is_rejected():
    with pytest.raises(ValueError, match="cannot hover"):
        validate_airframe(crazyflie().replace(mass=jnp.asarray(1.0)))


def test_unknown_preset():
    with pytest.raises(ValueError, match="known: crazyflie, micro, x500"):
        get_preset("f450")


def test_state_is_a_pytree():
    state = hover_state(crazyflie())
    assert isinstance(jax.tree_util.tree_map(lambda x: x, state), QuadState)
