"""The PX4-style cascade: allocation against the dynamics, attitude math, hover on the presets."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxfly.dynamics import PRESETS, get_preset, hover_state, rotation_matrix, step
from jaxfly.dynamics.analytic import action_to_command, rotor_forces
from jaxfly.dynamics.setpoint import hold
from jaxfly.policy import cascade
from jaxfly.policy.attitude import quaternion_from_matrix
from jaxfly.policy.mixer import make_mixer, rotor_thrusts, thrust_to_action

CONFIG = cascade.CascadeConfig()


@pytest.mark.parametrize("name", sorted(PRESETS))
def test_mixer_reproduces_the_wrench_through_the_dynamics_model(name: str) -> None:
    """Allocation -> thrust-curve inversion -> l2f command mapping -> l2f rotor model."""
    airframe = get_preset(name)
    mixer = make_mixer(airframe)
    weight = float(airframe.mass) * 9.81
    torque = jnp.array([0.02, -0.015, 0.004]) * weight * float(airframe.rotor_positions[0, 0])
    action = thrust_to_action(mixer, rotor_thrusts(mixer, jnp.asarray(weight), torque))
    force, torque_out = rotor_forces(airframe, action_to_command(airframe, action))
    np.testing.assert_allclose(force, [0.0, 0.0, weight], rtol=1e-4, atol=1e-6)
    np.testing.assert_allclose(torque_out, torque, rtol=1e-3, atol=1e-7)


def test_mixer_keeps_rotors_in_range_and_prioritises_roll_pitch() -> None:
    airframe = get_preset("crazyflie")
    mixer = make_mixer(airframe)
    huge = jnp.array([1.0, 0.0, 1.0])  # far more roll and yaw than the rotors can give
    thrusts = rotor_thrusts(mixer, jnp.asarray(0.9 * float(airframe.max_thrust())), huge)
    assert np.all(thrusts >= mixer.thrust_min - 1e-9)
    assert np.all(thrusts <= mixer.thrust_max + 1e-9)
    command = action_to_command(airframe, thrust_to_action(mixer, thrusts))
    _, torque = rotor_forces(airframe, command)
    assert float(torque[0]) > 0  # roll kept, with the requested sign
    assert abs(float(torque[2])) < abs(float(torque[0]))  # yaw gave way first


def test_quaternion_from_matrix_round_trips_including_half_turns() -> None:
    q = jax.random.normal(jax.random.key(0), (64, 4))
    q = q / jnp.linalg.norm(q, axis=-1, keepdims=True)
    half_turns = jnp.array(
        [
            [0.0, 1.0, 0.0, 0.0],
            [0.0, 0.0, 1.0, 0.0],
            [0.0, 0.0, 0.0, 1.0],
            [0.0, math.sqrt(0.5), math.sqrt(0.5), 0.0],
        ]
    )
    q = jnp.concatenate([q, half_turns])
    back = jax.vmap(quaternion_from_matrix)(jax.vmap(rotation_matrix)(q))
    same = jnp.minimum(jnp.linalg.norm(back - q, axis=-1), jnp.linalg.norm(back + q, axis=-1))
    assert float(jnp.max(same)) < 1e-5


def _fly(airframe, offset: jax.Array, tilt: jax.Array, seconds: float = 5.0):
    gains = cascade.derive_gains(CONFIG, airframe)
    state = hover_state(airframe, offset)
    axis = jnp.array([1.0, 1.0, 0.0]) / math.sqrt(2.0)
    state = state.replace(
        quaternion=jnp.concatenate([jnp.cos(tilt / 2)[None], jnp.sin(tilt / 2) * axis])
    )
    sp = hold(jnp.zeros(3))

    def body(c, _):
        s, k = c
        k, a = cascade.control_step(CONFIG, gains, k, s, sp)
        s = step(airframe, s, a)
        return (s, k), jnp.linalg.norm(s.position)

    (final, _), errors = jax.lax.scan(
        body,
        (state, cascade.init_carry(CONFIG, gains, state)),
        None,
        length=int(seconds * CONFIG.control_rate_hz),
    )
    return final, errors


FLY = jax.jit(_fly)  # one compilation for every preset and start (same pytree structure)


@pytest.mark.parametrize("name", sorted(PRESETS))
def test_cascade_holds_hover_on_the_presets(name: str) -> None:
    final, errors = FLY(get_preset(name), jnp.zeros(3), jnp.asarray(0.0))
    assert float(jnp.max(errors)) < 0.01  # starts in equilibrium, must stay there
    assert np.all(np.isfinite(np.asarray(final.position)))


@pytest.mark.parametrize("name", sorted(PRESETS))
def test_cascade_recovers_an_offset_and_a_tilt(name: str) -> None:
    final, errors = FLY(get_preset(name), jnp.array([0.4, -0.3, 0.2]), jnp.asarray(0.6))
    assert float(errors[-1]) < 0.1  # half the sweep's success radius, after 5 s
    assert float(rotation_matrix(final.quaternion)[2, 2]) > math.cos(0.15)  # level again
