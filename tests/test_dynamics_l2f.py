"""The analytic model against l2f, the simulator RAPTOR was trained in (PyPI ``l2f``).

Both simulate the same airframes from the same initial states under the same random action
sequences for 500 steps (5 s), open loop. jaxfly runs in float64; l2f is compiled in float32.
"""

from __future__ import annotations

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxfly.dynamics import attitude_error, sample_airframes, stack_airframes, step
from jaxfly.dynamics.l2f_json import airframe_from_l2f, airframe_to_l2f, l2f_template
from jaxfly.dynamics.l2f_reference import L2FBatch

# Tolerances (float64 jaxfly vs float32 l2f, 500 open-loop steps): the models are the same
# arithmetic, so the difference is l2f's float32 round-off (~6e-8 relative per operation)
# accumulated over 500 RK4 steps and amplified by the attitude dynamics. We keep the flights
# inside a few metres (level start, small action noise) so that position round-off stays at the
# 1e-6 m level; 1e-4 m / 1e-4 rad then leaves a margin for the most agile sampled airframes while
# any modelling difference (a wrong sign, motor order, lag branch or integration stage) shows up
# as 1e-2 or more within the first second.
POSITION_TOL_M = 1e-4
ATTITUDE_TOL_RAD = 1e-4

N_OURS = 64  # airframes sampled by jaxfly.sample_airframes
N_L2F = 64  # l2f's own airframe (its PyPI build compiles domain randomisation off: nominal)
STEPS = 500


@pytest.fixture(scope="module")
def l2f_run():
    """Runs l2f and returns (airframes as l2f holds them, initial states, actions, trajectory)."""
    n = N_OURS + N_L2F
    sim = L2FBatch(n, seed=7)
    ours = sample_airframes(jax.random.key(11), N_OURS)
    sim.set_airframes(ours)
    # The last N_L2F environments get l2f's own parameters back.
    own = L2FBatch(1)
    nominal = own.default_parameters_json()
    template_docs = [nominal] * N_L2F
    params = sim.params.parameters
    for i, doc in enumerate(template_docs):
        sim.l2f.parameters_from_json(sim.device, sim.env.environments[N_OURS + i], json.dumps(doc), params[N_OURS + i])
    sim.params.parameters = params
    # Compare against exactly the (float32) values l2f simulates with.
    airframes = stack_airframes(sim.airframes())
    # l2f's own initial-state sampler, then a level, slow start so open-loop flight stays local.
    sim.sample_initial_states()
    init = sim.get_states()
    rng = np.random.default_rng(3)
    init = init.replace(
        quaternion=np.tile([1.0, 0.0, 0.0, 0.0], (n, 1)),
        velocity=0.1 * init.velocity,
        angular_velocity=0.1 * init.angular_velocity,
    )
    sim.set_states(init)
    init = sim.get_states()  # float32-rounded, as l2f holds it
    hover = np.asarray(jax.vmap(lambda af: af.hover_action())(airframes))
    actions = hover[None] + 0.02 * rng.standard_normal((STEPS, n, 4))
    positions, quaternions = [], []
    for a in actions:
        sim.step(a)
        s = sim.get_states()
        positions.append(s.position)
        quaternions.append(s.quaternion)
    return airframes, init, actions, np.stack(positions), np.stack(quaternions)


def test_analytic_matches_l2f_over_500_steps(l2f_run, x64):
    airframes, init, actions, l2f_positions, l2f_quaternions = l2f_run
    to64 = lambda tree: jax.tree_util.tree_map(lambda x: jnp.asarray(x, jnp.float64), tree)  # noqa: E731
    airframes, state = to64(airframes), to64(init)

    @jax.jit
    def rollout(state, actions):
        def body(s, a):
            s = jax.vmap(step)(airframes, s, a)
            return s, (s.position, s.quaternion)

        return jax.lax.scan(body, state, actions)[1]

    positions, quaternions = rollout(state, jnp.asarray(actions))
    position_error = np.max(np.abs(np.asarray(positions) - l2f_positions))
    attitude = np.max(np.asarray(attitude_error(quaternions, jnp.asarray(l2f_quaternions))))
    assert position_error <= POSITION_TOL_M, f"max position error {position_error:.2e} m"
    assert attitude <= ATTITUDE_TOL_RAD, f"max attitude error {attitude:.2e} rad"
    # The flights were not trivial: they moved and rotated.
    assert np.max(np.abs(l2f_positions - l2f_positions[0])) > 0.05
    assert np.max(np.asarray(attitude_error(l2f_quaternions[-1], l2f_quaternions[0]))) > 0.05


def test_json_round_trip_through_l2f():
    """Our export loads in l2f, and l2f's own writer reads back to the same airframe."""
    ours = sample_airframes(jax.random.key(5), 4)
    sim = L2FBatch(4)
    sim.set_airframes(ours)
    for i, back in enumerate(sim.airframes()):
        original = jax.tree_util.tree_map(lambda x: x[i], ours)
        for a, b in zip(jax.tree_util.tree_leaves(original), jax.tree_util.tree_leaves(back)):
            np.testing.assert_allclose(a, b, rtol=1e-6)  # float32 storage in l2f


def test_l2f_nominal_is_the_crazyflie_preset():
    from jaxfly.dynamics import crazyflie

    nominal = airframe_from_l2f(L2FBatch(1).default_parameters_json())
    for a, b in zip(jax.tree_util.tree_leaves(crazyflie()), jax.tree_util.tree_leaves(nominal)):
        np.testing.assert_allclose(a, b, rtol=1e-6)


def test_template_matches_l2f_defaults():
    """The shipped export template is exactly what l2f writes for its defaults."""
    assert l2f_template() == L2FBatch(1).default_parameters_json()


def test_export_without_l2f_is_a_full_document():
    from jaxfly.dynamics import x500

    doc = airframe_to_l2f(x500())
    assert set(doc) >= {"dynamics", "integration", "mdp", "disturbances"}
    assert doc["dynamics"]["mass"] == 2.0


@pytest.mark.parametrize(
    ("mutate", "message"),
    [
        (lambda d: d["dynamics"].pop("mass"), "missing key dynamics.mass"),
        (lambda d: d["dynamics"]["J"][0].__setitem__(1, 1e-6), "off-diagonal"),
        (lambda d: d["dynamics"].__setitem__("mass", -1.0), "Airframe.mass must be > 0"),
    ],
)
def test_bad_l2f_documents(mutate, message):
    doc = l2f_template()
    mutate(doc)
    with pytest.raises(ValueError, match=message):
        airframe_from_l2f(doc)
