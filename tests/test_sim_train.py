"""``jaxfly train``: brax's PPO on HoverEnv, a folder that the sweep flies, seeded runs."""

from __future__ import annotations

import argparse
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from brax.training.agents.ppo import networks as ppo_networks

from jaxfly.bench import train as bench_train
from jaxfly.cli import main
from jaxfly.dynamics.setpoint import hold
from jaxfly.policy import trained
from jaxfly.policy.spec import load_policy
from jaxfly.sim import train, train_options
from jaxfly.sim.brax_env import HoverConfig, HoverEnv

# A few thousand steps of a small batch: the command's whole path, not a useful policy.
SMALL = {
    "timesteps": 1000,
    "num_envs": 16,
    "batch_size": 16,
    "num_minibatches": 4,
    "unroll_length": 10,
    "episode_length": 100,
    "num_evals": 2,
}
ORIGIN = jnp.zeros(3)
FLAGS = [
    "--timesteps", "1000", "--num-envs", "16", "--batch-size", "16", "--minibatches", "4",
    "--unroll", "10", "--episode-length", "100", "--evals", "2",
]  # fmt: skip


@pytest.fixture(scope="module")
def folder(tmp_path_factory):
    out = tmp_path_factory.mktemp("train")
    assert main(["train", *FLAGS, "--seed", "3", "--out", str(out), "--no-progress"]) == 0
    return out


def test_the_command_writes_a_policy_folder_and_its_curve(folder):
    body = json.loads((folder / trained.CONFIG_FILE).read_text())
    assert body["format"] == "jaxfly-trained-ppo" and body["airframes"] == "nominal"
    assert body["env_steps"] >= 1000 and len(body["curve"]) == 2
    assert all(np.isfinite(r) for _, r in body["curve"])
    assert (folder / "curve.png").stat().st_size > 1000
    policy, _ = trained.load(folder)
    assert policy.control_rate_hz == 100


def test_the_sweep_flies_the_folder_beside_another_policy(folder, tmp_path):
    out = tmp_path / "sweep"
    args = ["sweep", "--policy", f"cascade,{folder}", "--airframes", "4", "--no-progress"]
    assert main([*args, "--out", str(out)]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert set(summary["policies"]) == {"cascade", str(folder)}
    assert 0.0 <= summary["policies"][str(folder)]["success_rate"] <= 1.0


def test_training_is_seeded(folder):
    again = train.train(train.TrainConfig(seed=3, **SMALL))
    _, saved = trained.load(folder)
    for a, b in zip(jax.tree.leaves(saved), jax.tree.leaves(again.params), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_a_folder_without_a_trained_policy_is_refused(tmp_path):
    with pytest.raises(ValueError, match="not a folder written by jaxfly train"):
        load_policy(str(tmp_path))
    (tmp_path / trained.CONFIG_FILE).write_text('{"config": {}}')
    (tmp_path / trained.PARAMS_FILE).write_bytes(b"")
    with pytest.raises(ValueError, match="does not describe a trained policy"):
        load_policy(str(tmp_path))


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"airframes": "x500"}, "choose from nominal, raptor"),
        ({"timesteps": 0}, "--timesteps must be >= 1"),
        ({"num_envs": 3}, "must be a multiple of --num-envs"),
        ({"num_evals": 1}, "num_evals must be >= 2"),
    ],
)
def test_bad_settings_say_what_to_change(kwargs, match):
    with pytest.raises(ValueError, match=match):
        train.TrainConfig(**kwargs)


def config_from(argv):
    parser = argparse.ArgumentParser()
    train_options.add_training_arguments(parser)
    args = parser.parse_args(argv)
    return train.config_for(args.airframes, **train_options.overrides_from(args))


def test_raptor_ranges_start_from_their_preset_and_options_override_it():
    nominal = config_from([])
    raptor = config_from(["--airframes", "raptor"])
    assert nominal == train.TrainConfig()
    assert raptor == train.config_for("raptor")
    assert raptor.network.policy_hidden == (128, 128) and raptor.max_grad_norm == 1.0
    assert train.environment(raptor).config.weights == (4.0, 0.2, 0.02, 0.5, 0.01)
    flags = ["--airframes", "raptor", "--policy-hidden", "32,16", "--max-grad-norm", "2"]
    mine = config_from(flags)
    assert mine.network.policy_hidden == (32, 16) and mine.max_grad_norm == 2.0
    assert mine.reward_weights == raptor.reward_weights  # what was not given stays the preset's


@pytest.mark.parametrize(
    ("flags", "match"),
    [
        (["--policy-hidden", "64,x"], "--policy-hidden '64,x': give positive integers"),
        (["--policy-hidden", "0"], "give positive integers"),
        (["--reward-weights", "1,2"], "give five non-negative numbers"),
        (["--reward-weights", "1,0.1,0.02,0.5,-1"], "give five non-negative numbers"),
        (["--airframes", "x500"], "choose from nominal, raptor"),
    ],
)
def test_bad_training_options_say_what_to_give(flags, match):
    with pytest.raises(ValueError, match=match):
        config_from(flags)


def test_the_benchmark_flies_the_policy_at_each_evaluation_point(tmp_path):
    out = tmp_path / "train.json"
    flags = [*FLAGS, "--eval-airframes", "8", "--target-of-raptor", "0.5", "--json", str(out)]
    assert main(["bench", "train", *flags]) == 0
    report = json.loads(out.read_text())
    curve = report["curve"]
    assert [p["env_steps"] for p in curve][0] == 0 and len(curve) == 2  # untrained, then trained
    assert curve[1]["env_steps"] >= 1000 and curve[1]["train_wall_s"] > curve[0]["train_wall_s"]
    assert all(0.0 <= p["train_compile_s"] <= p["train_wall_s"] for p in curve)
    assert all(0.0 <= p["success_rate"] <= 1.0 for p in curve)
    # RAPTOR, the anchor, recovers nominal Crazyflies; the target is half its success, and the
    # steps to it are those of the first point at or above it.
    assert report["raptor_success_rate"] >= 0.75 and report["eval_airframes"] == 8
    assert report["target"] == pytest.approx(0.5 * report["raptor_success_rate"])
    first = next((p for p in curve if p["success_rate"] >= report["target"]), None)
    assert report["reached"] == (first is not None)
    assert report["steps_to_target"] == (first["env_steps"] if first else None)


def test_the_benchmark_refuses_a_share_of_raptor_that_is_not_positive():
    with pytest.raises(ValueError, match="--target-of-raptor must be > 0"):
        bench_train.measure(train.TrainConfig(), 8, 0.95, target_of_raptor=0.0)


def test_the_benchmark_names_the_airframe_choices():
    with pytest.raises(ValueError, match="nominal, raptor"):
        bench_train.eval_problem("heavy", 8, 0)


def test_a_history_network_flies_as_it_was_trained():
    # The environment's observation and history and the flown policy's carry and command agree.
    cfg = trained.TrainedConfig(history=3, action_offset=0.5)
    env = HoverEnv(HoverConfig(history=3, action_offset=0.5, randomize_airframe=False))
    assert env.observation_size == cfg.input_size == 18 + 3 * 22
    net = trained.networks(cfg)
    params = (trained.template(cfg)[0], net.policy_network.init(jax.random.PRNGKey(1)))
    infer = ppo_networks.make_inference_fn(net)(params, deterministic=True)
    policy = trained.make_policy(cfg)
    state = env.reset(jax.random.key(0))
    carry = policy.init(cfg, params, env.nominal, state.pipeline_state.quad)
    for _ in range(5):
        action, _ = infer(state.obs, jax.random.PRNGKey(0))
        carry, command = policy.step(cfg, params, carry, state.pipeline_state.quad, hold(ORIGIN))
        state = env.step(state, action)
        np.testing.assert_allclose(carry, state.pipeline_state.history, atol=1e-6)
        np.testing.assert_allclose(command, np.clip(action + 0.5, -1.0, 1.0), atol=1e-6)
    assert np.any(carry[-1] != 0.0)  # five steps filled the three slots
    assert train.network(train.TrainConfig(airframes="raptor")).history == train.RAPTOR_HISTORY
    assert train.network(train.TrainConfig()).history == 0
