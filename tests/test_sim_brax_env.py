"""jaxfly's dynamics behind brax's Env API: brax's own wrappers drive it; it steps our model."""

import jax
import jax.numpy as jnp
import numpy as np
from brax.envs.wrappers import training

from jaxfly.dynamics import step
from jaxfly.sim.brax_env import OBSERVATION_SIZE, HoverConfig, HoverEnv, observe, reward
from jaxfly.sim.initial_state import InitialStateDistribution
from jaxfly.sim.scenarios import get_scenario


def test_brax_training_wrappers_run_a_batch_of_different_airframes() -> None:
    env = training.wrap(HoverEnv(), episode_length=50, action_repeat=1)
    keys = jax.random.split(jax.random.PRNGKey(0), 8)
    state = jax.jit(env.reset)(keys)
    assert state.obs.shape == (8, OBSERVATION_SIZE)
    masses = np.asarray(state.pipeline_state.airframe.mass)
    assert len(np.unique(masses)) == 8  # one randomised vehicle per environment
    step_fn = jax.jit(env.step)
    for _ in range(60):  # past the episode length: the auto-reset wrapper takes over
        state = step_fn(state, jnp.zeros((8, 4)))
    assert np.all(np.isfinite(np.asarray(state.obs)))
    assert np.all(np.asarray(state.info["steps"]) <= 50)


def test_step_is_jaxflys_dynamics_and_the_reward_prefers_hover() -> None:
    env = HoverEnv()
    state = env.reset(jax.random.PRNGKey(1))
    action = jnp.full(4, 0.1)
    nxt = jax.jit(env.step)(state, action)
    want = step(state.pipeline_state.airframe, state.pipeline_state.quad, action, 0.01)
    np.testing.assert_allclose(nxt.obs, observe(want), rtol=1e-6, atol=1e-6)
    # At the setpoint, level and at rest, the reward is the survival bonus minus the action cost.
    at_rest = state.pipeline_state.quad.replace(
        position=jnp.zeros(3),
        velocity=jnp.zeros(3),
        angular_velocity=jnp.zeros(3),
        quaternion=jnp.array([1.0, 0.0, 0.0, 0.0]),
    )

    assert float(reward(env.config, at_rest, jnp.zeros(4))) == 1.0
    off = at_rest.replace(position=jnp.array([0.3, 0.0, 0.0]))
    assert 0.0 < float(reward(env.config, off, jnp.zeros(4))) < 1.0
    # Far off and tumbling the reward is 0, never below: a crash must never pay.
    lost = off.replace(position=jnp.full(3, 2.0), angular_velocity=jnp.full(3, 10.0))
    assert float(reward(env.config, lost, jnp.ones(4))) == 0.0


def test_episodes_start_from_the_recover_sweeps_states_and_the_offset_applies() -> None:
    assert HoverConfig().initial == get_scenario("recover").initial
    env = HoverEnv(HoverConfig(action_offset=0.6))
    state = env.reset(jax.random.PRNGKey(3))
    nxt = jax.jit(env.step)(state, jnp.full(4, 0.1))
    want = step(state.pipeline_state.airframe, state.pipeline_state.quad, jnp.full(4, 0.7), 0.01)
    np.testing.assert_allclose(nxt.obs, observe(want), rtol=1e-6, atol=1e-6)


def test_a_crash_ends_the_episode_with_a_finite_observation() -> None:
    env = HoverEnv(HoverConfig(initial=InitialStateDistribution(max_angle=0.0)))
    state = env.reset(jax.random.PRNGKey(2))
    fall = state.replace(
        pipeline_state=state.pipeline_state._replace(
            quad=state.pipeline_state.quad.replace(position=jnp.array([0.0, 0.0, 5.0]))
        )
    )
    out = jax.jit(env.step)(fall, -jnp.ones(4))  # 5 m up: outside the 3 m box
    assert float(out.done) == 1.0 and float(out.reward) == -1.0
    nan = fall.replace(
        pipeline_state=fall.pipeline_state._replace(
            quad=fall.pipeline_state.quad.replace(velocity=jnp.full(3, jnp.nan))
        )
    )
    out = jax.jit(env.step)(nan, jnp.zeros(4))
    assert float(out.done) == 1.0 and np.all(np.isfinite(np.asarray(out.obs)))


def test_a_step_keeps_the_metrics_a_wrapper_added() -> None:
    # brax's evaluation wrapper adds keys at reset; a scan over steps needs them kept.
    env = HoverEnv()
    state = env.reset(jax.random.PRNGKey(3))
    state = state.replace(metrics={**state.metrics, "reward": jnp.zeros(())})
    out = jax.jit(env.step)(state, jnp.zeros(4))
    assert set(out.metrics) == {"reward", "position_error"}


def test_the_nominal_setting_flies_one_airframe() -> None:
    env = HoverEnv(HoverConfig(randomize_airframe=False))
    state = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.PRNGKey(4), 4))
    masses = np.asarray(state.pipeline_state.airframe.mass)
    assert np.all(masses == float(env.nominal.mass))
