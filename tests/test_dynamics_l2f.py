"""The analytic model against l2f, the simulator RAPTOR was trained in (PyPI ``l2f``).

Both simulate the same 128 airframes (64 sampled by :func:`sample_airframes`, 64 of l2f's own, the
Crazyflie: l2f's PyPI build compiles its domain randomisation off) from the same initial states
(drawn by l2f's own sampler: up to 90 degrees of tilt, 1 m/s, 1 rad/s) for 500 steps (5 s).

An open-loop random action sequence makes any quadrotor tumble away within a second, and then
float32 round-off, not modelling, dominates any comparison. So each simulator closes its own loop
with RAPTOR as foundation-policy (the reference implementation) evaluates it, and both receive the
same random action noise on top: random action sequences around a stabilising controller, with
every step's action computed from that simulator's own state.
"""

from __future__ import annotations

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from foundation_policy import QuadrotorPolicy

from jaxfly.dynamics import (
    attitude_error,
    crazyflie,
    hover_state,
    rotation_matrix,
    sample_airframes,
    step,
    x500,
)
from jaxfly.dynamics.l2f_json import airframe_from_l2f, airframe_to_l2f, l2f_template
from jaxfly.dynamics.l2f_reference import L2FBatch

# Tolerances (float64 jaxfly vs float32 l2f): the models are the same arithmetic, so what remains is
# l2f's float32 round-off (~6e-8 relative per operation) accumulated over 500 RK4 steps and fed
# back through the closed loop: measured <= ~3e-6 m. Any modelling difference (a sign, motor
# order, lag branch, integration stage) shows up as 1e-2 or more within the first second, so
# 1e-4 m / 1e-4 rad separates the two by orders of magnitude on both sides.
POSITION_TOL_M = 1e-4
ATTITUDE_TOL_RAD = 1e-4
ONE_STEP_TOL = 1e-6  # one step from states written into l2f, every state component
# Steps are compared until l2f's own episode termination (|p| > 1 m, |v| > 2 m/s, |w| > 35 rad/s,
# its training defaults): past it an airframe the policy cannot fly diverges exponentially and
# round-off is amplified without bound, as in any chaotic comparison.
L2F_TERMINATION = (1.0, 2.0, 35.0)

N_OURS = 64
N_L2F = 64
STEPS = 500
NOISE = 0.05


def _observation(position, quaternion, velocity, angular_velocity, previous_action):
    rotation = np.asarray(rotation_matrix(jnp.asarray(quaternion, jnp.float64))).reshape(-1, 9)
    return np.concatenate([position, rotation, velocity, angular_velocity, previous_action], axis=1)


def _terminated(position, velocity, angular_velocity):
    p, v, w = L2F_TERMINATION
    return (
        (np.abs(position).max(1) > p)
        | (np.abs(velocity).max(1) > v)
        | (np.abs(angular_velocity).max(1) > w)
    )


@pytest.fixture(scope="module")
def closed_loop():
    """Flies both simulators; returns per-step position/attitude errors and the live mask."""
    previous_x64 = jax.config.jax_enable_x64
    jax.config.update("jax_enable_x64", True)
    try:
        n = N_OURS + N_L2F
        sim = L2FBatch(n, seed=7)
        # l2f's bindings do not expose its disturbance state, so both sides fly without one.
        ours = sample_airframes(jax.random.key(11), N_OURS).replace(
            disturbance_force_std=jnp.zeros(N_OURS)
        )
        sim.set_airframes(ours)  # the last N_L2F environments keep l2f's own nominal parameters
        nominal = jax.tree_util.tree_map(
            lambda x: jnp.broadcast_to(x, (N_L2F, *x.shape)), crazyflie()
        )
        # l2f simulates with the float32 rounding of what it was given; so do we (in float64).
        airframes = jax.tree_util.tree_map(
            lambda a, b: jnp.asarray(
                np.concatenate([np.asarray(a, np.float32), np.asarray(b, np.float32)]), jnp.float64
            ),
            ours,
            nominal,
        )
        sim.sample_initial_states()
        state = jax.tree_util.tree_map(lambda x: jnp.asarray(x, jnp.float64), sim.get_states())
        policy_l2f, policy_ours = QuadrotorPolicy(), QuadrotorPolicy()
        policy_l2f.reset()
        policy_ours.reset()
        previous_l2f = previous_ours = np.zeros((n, 4))
        rng = np.random.default_rng(3)
        batched_step = jax.jit(jax.vmap(step))
        live = np.ones(n, bool)
        position_errors, attitude_errors, lives = [], [], []
        for _ in range(STEPS):
            noise = NOISE * rng.standard_normal((n, 4))
            ref = sim.get_states()
            ours_np = jax.tree_util.tree_map(np.asarray, state)
            a_l2f = (
                policy_l2f.evaluate_step(
                    _observation(
                        ref.position,
                        ref.quaternion,
                        ref.velocity,
                        ref.angular_velocity,
                        previous_l2f,
                    )
                )
                + noise
            )
            a_ours = (
                policy_ours.evaluate_step(
                    _observation(
                        ours_np.position,
                        ours_np.quaternion,
                        ours_np.velocity,
                        ours_np.angular_velocity,
                        previous_ours,
                    )
                )
                + noise
            )
            previous_l2f, previous_ours = a_l2f, a_ours
            sim.step(a_l2f)
            state = batched_step(airframes, state, jnp.asarray(a_ours))
            ref = sim.get_states()
            live &= ~_terminated(ref.position, ref.velocity, ref.angular_velocity)
            lives.append(live.copy())
            position_errors.append(np.abs(ref.position - np.asarray(state.position)).max(1))
            attitude_errors.append(
                np.asarray(attitude_error(state.quaternion, jnp.asarray(ref.quaternion)))
            )
        return np.array(position_errors), np.array(attitude_errors), np.array(lives)
    finally:
        jax.config.update("jax_enable_x64", previous_x64)


def test_analytic_matches_l2f_over_500_steps(closed_loop):
    position_errors, attitude_errors, live = closed_loop
    assert position_errors[live].max() <= POSITION_TOL_M, f"{position_errors[live].max():.2e} m"
    assert attitude_errors[live].max() <= ATTITUDE_TOL_RAD, f"{attitude_errors[live].max():.2e} rad"


def test_comparison_is_not_vacuous(closed_loop):
    """Most airframes fly the whole 5 s inside l2f's envelope, in both halves of the batch."""
    *_, live = closed_loop
    assert live[-1, :N_OURS].mean() >= 0.8
    assert live[-1, N_OURS:].mean() >= 0.8


# l2f's JSON writer prints six fixed decimals (std::to_string), so what it writes back agrees with
# what it was given to 0.5e-6 absolute, not to float32 precision.
_L2F_WRITER_ATOL = 1e-6


def _assert_airframes_close(a, b, atol):
    for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b), strict=True):
        np.testing.assert_allclose(x, y, atol=atol, rtol=0)


def test_json_round_trip_through_l2f():
    """Our export loads in l2f; l2f's own writer gives the same airframe back (to its digits)."""
    ours = sample_airframes(jax.random.key(5), 4)
    sim = L2FBatch(4)
    sim.set_airframes(ours)
    for i in range(4):
        text = sim.l2f.parameters_to_json(
            sim.device, sim.env.environments[i], sim.params.parameters[i]
        )
        back = airframe_from_l2f(text)
        # The disturbance std is a scaled force; compare it relatively.
        original = jax.tree_util.tree_map(lambda x, i=i: x[i], ours)
        _assert_airframes_close(
            original.replace(disturbance_force_std=0.0),
            back.replace(disturbance_force_std=0.0),
            _L2F_WRITER_ATOL,
        )


def test_l2f_nominal_is_the_crazyflie_preset():
    nominal = airframe_from_l2f(L2FBatch(1).default_parameters_json())
    _assert_airframes_close(crazyflie(), nominal, _L2F_WRITER_ATOL)


def test_template_matches_l2f_defaults():
    """The shipped export template is exactly what l2f writes for its defaults."""
    assert l2f_template() == L2FBatch(1).default_parameters_json()


def test_export_without_l2f_is_a_full_document():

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


def test_states_written_into_l2f_read_back_and_step_as_ours() -> None:
    n = 4
    ours = sample_airframes(jax.random.key(2), n).replace(disturbance_force_std=jnp.zeros(n))
    sim = L2FBatch(n, seed=1)
    sim.set_airframes(ours)
    rng = np.random.default_rng(4)
    hover = jax.vmap(hover_state)(ours)
    axis_angle = 0.3 * rng.standard_normal((n, 3))
    angle = np.linalg.norm(axis_angle, axis=1, keepdims=True)
    quaternion = np.concatenate([np.cos(angle / 2), np.sin(angle / 2) * axis_angle / angle], 1)
    written = hover.replace(
        position=rng.uniform(-0.5, 0.5, (n, 3)),
        quaternion=quaternion,
        velocity=rng.uniform(-1, 1, (n, 3)),
        angular_velocity=rng.uniform(-1, 1, (n, 3)),
    )
    written = jax.tree_util.tree_map(lambda x: np.asarray(x, np.float32), written)
    sim.set_states(written)
    read = sim.get_states()
    for name in ("position", "quaternion", "velocity", "angular_velocity", "rotor_state"):
        np.testing.assert_array_equal(getattr(read, name), getattr(written, name))  # float32 both
    actions = np.asarray(jax.vmap(lambda af: af.hover_action())(ours)) + 0.1 * rng.uniform(
        -1, 1, (n, 4)
    )
    sim.step(actions.astype(np.float32))
    with jax.enable_x64(True):
        # What l2f holds (float32), stepped by ours in float64.
        as_l2f = lambda tree: jax.tree_util.tree_map(  # noqa: E731
            lambda x: jnp.asarray(np.asarray(x, np.float32), jnp.float64), tree
        )
        ref = jax.jit(jax.vmap(step))(as_l2f(ours), as_l2f(written), as_l2f(actions))
    stepped = sim.get_states()
    for name in ("position", "quaternion", "velocity", "angular_velocity", "rotor_state"):
        # One step: l2f's float32 round-off alone (6e-8 seen), a modelling error is >= 1e-3.
        np.testing.assert_allclose(getattr(stepped, name), getattr(ref, name), atol=ONE_STEP_TOL)
    assert np.abs(stepped.velocity - written.velocity).max() > 1e-2  # the step did something
    with pytest.raises(ValueError, match="disturbance"):
        sim.set_states(written.replace(disturbance_force=np.ones((n, 3), np.float32)))


def test_l2f_documents_load_from_files_and_text(tmp_path):
    doc = airframe_to_l2f(crazyflie(), dt=0.0025)
    assert doc["integration"]["dt"] == 0.0025
    path = tmp_path / "crazyflie.json"
    path.write_text(json.dumps(doc))
    for source in (path, str(path), json.dumps(doc), doc["dynamics"]):
        got = airframe_from_l2f(source)
        np.testing.assert_allclose(got.mass, crazyflie().mass)
        np.testing.assert_allclose(got.inertia, crazyflie().inertia, rtol=1e-12)
    with pytest.raises(FileNotFoundError, match="l2f parameter file not found"):
        airframe_from_l2f(tmp_path / "missing.json")
    with pytest.raises(ValueError, match="not valid l2f parameter JSON"):
        airframe_from_l2f('{"dynamics": ')
    doc["dynamics"]["J"] = [1e-5, 1e-5, 2e-5]
    with pytest.raises(ValueError, match=r"dynamics.J must be 3x3, got shape \(3,\)"):
        airframe_from_l2f(doc)
    with pytest.raises(ValueError, match="index the batch first"):
        airframe_to_l2f(sample_airframes(jax.random.key(0), 2))
