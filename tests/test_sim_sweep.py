"""Closed loop, scenarios, crash accounting and the ``jaxfly sweep`` command."""

from __future__ import annotations

import csv
import json
import logging
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxfly.cli import main
from jaxfly.dynamics import crazyflie, hover_state, sample_airframes, stack_airframes
from jaxfly.dynamics.backends import get_backend
from jaxfly.dynamics.geometry import EMPTY
from jaxfly.dynamics.presets import PRESETS, get_preset
from jaxfly.policy.raptor import load_params
from jaxfly.policy.registry import get_policy
from jaxfly.sim import rollout
from jaxfly.sim.initial_state import L2F_INIT, sample_initial_state
from jaxfly.sim.metrics import summarize
from jaxfly.sim.references import Lissajous
from jaxfly.sim.report import SUMMARY_KEYS
from jaxfly.sim.scenarios import RECOVER, get_scenario
from jaxfly.sim.sweep import (
    SweepConfig,
    compile_episodes,
    fly_episodes,
    run_episodes,
    run_sweep,
    sample_problem,
)
from tests.policy_fixtures import shared_raptor_dir

BACKEND = get_backend("analytic")
# One episode call against the sweep's segmented scans: float32 sums in another order.
SEGMENTS_ATOL_M = 1e-5


@pytest.fixture(scope="module")
def raptor_policy():
    return get_policy("raptor", checkpoint=shared_raptor_dir() / "raptor_checkpoint.h5")


def test_initial_states_follow_l2fs_distribution() -> None:
    airframe = crazyflie()
    keys = jax.random.split(jax.random.key(0), 4000)
    states = jax.jit(jax.vmap(lambda k: sample_initial_state(k, airframe, L2F_INIT)))(keys)
    p, v, w = map(np.asarray, (states.position, states.velocity, states.angular_velocity))
    assert np.all(np.abs(p) <= 0.5) and np.all(np.abs(v) <= 1.0) and np.all(np.abs(w) <= 1.0)
    angle = 2 * np.arccos(np.clip(np.abs(np.asarray(states.quaternion)[:, 0]), 0, 1))
    assert np.all(angle <= math.pi / 2 + 1e-5) and np.max(angle) > 1.4
    guided = np.all(p == 0, axis=1)
    assert 0.08 < guided.mean() < 0.12  # l2f's guidance probability 0.1
    rotors = np.asarray(states.rotor_state)
    assert np.all(rotors <= 0.5) and np.all(rotors >= 0)


def test_lissajous_feedforward_is_the_derivative_of_the_position() -> None:
    ref = Lissajous()
    t = jnp.linspace(0.0, 10.0, 401)
    dt = 1e-3
    batched = jax.jit(jax.vmap(ref))
    p = lambda s: batched(s).position  # noqa: E731
    sp = batched(t)
    np.testing.assert_allclose(sp.velocity, (p(t + dt) - p(t - dt)) / (2 * dt), atol=2e-3)
    v = lambda s: batched(s).velocity  # noqa: E731
    # The phase acceleration steps at the end of the ramp; central differences straddle it there.
    smooth = np.abs(np.asarray(t) - ref.ramp_s) > 2 * dt
    numeric = (v(t + dt) - v(t - dt)) / (2 * dt)
    np.testing.assert_allclose(sp.acceleration[smooth], numeric[smooth], atol=2e-2)
    np.testing.assert_allclose(sp.velocity[0], 0.0, atol=1e-7)  # starts at rest


@pytest.mark.parametrize("factory,name", [(get_policy, "autopilot"), (get_scenario, "hover")])
def test_unknown_names_list_the_choices(factory, name) -> None:
    with pytest.raises(ValueError, match="choose one of"):
        factory(name)


def test_cli_errors_are_actionable(capsys, tmp_path) -> None:
    assert main(["sweep", "--policy", "pid", "--airframes", "2", "--out", str(tmp_path)]) == 2
    assert "a registry name (raptor, cascade)" in capsys.readouterr().err
    assert main(["sweep", "--scenario", "loop", "--out", str(tmp_path)]) == 2
    assert "recover, step, figure8" in capsys.readouterr().err
    assert (
        main(
            [
                "sweep",
                "--checkpoint",
                str(tmp_path / "missing.h5"),
                "--airframes",
                "2",
                "--out",
                str(tmp_path),
            ]
        )
        == 2
    )
    assert "--checkpoint" in capsys.readouterr().err


def test_a_nan_state_is_a_crash_and_never_averaged(raptor_policy) -> None:
    policy, shared = raptor_policy
    airframes = stack_airframes([crazyflie()] * 3)
    states = jax.vmap(hover_state)(airframes)
    poisoned = states.velocity.at[1, 0].set(jnp.nan)
    states = states.replace(velocity=poisoned)
    scenario = RECOVER
    run = run_episodes(
        policy,
        shared,
        BACKEND,
        scenario,
        jax.tree_util.tree_map(np.asarray, airframes),
        jax.tree_util.tree_map(lambda x: np.asarray(x)[:, None], states),
    )
    e = {k: v[:, 0] for k, v in run.episodes.items()}
    assert e["crashed"].tolist() == [False, True, False]
    assert e["nonfinite"].tolist() == [False, True, False]
    assert np.isnan(e["final_error_m"][1]) and np.isnan(e["track_error_m"][1])
    summary = summarize(e, scenario)
    assert summary["crash_rate"] == pytest.approx(1 / 3)
    assert math.isfinite(summary["pos_err_median_m"]) and math.isfinite(summary["track_err_mean_m"])
    assert summary["pos_err_median_m"] == pytest.approx(np.median(e["final_error_m"][[0, 2]]))


def test_summary_of_all_crashed_reports_no_error_numbers() -> None:
    crashed = {
        "crashed": np.array([True, True]),
        "final_error_m": np.full(2, np.nan),
        "track_error_m": np.full(2, np.nan),
    }
    s = summarize(crashed, RECOVER)
    assert s["success_rate"] == 0.0 and s["crash_rate"] == 1.0
    assert s["pos_err_median_m"] is None and s["track_err_mean_m"] is None


def test_scan_segments_vmap_and_loop_agree(raptor_policy) -> None:
    policy, shared = raptor_policy
    airframes = sample_airframes(jax.random.key(1), 3)
    keys = jax.random.split(jax.random.key(2), 3)
    states = jax.vmap(rollout.initial_state, in_axes=(0, None, 0))(keys, RECOVER, airframes)
    world = BACKEND.make_params(airframes, EMPTY, 0.01)

    def start(af, st, wp):
        return rollout.start(policy, BACKEND, policy.bind(policy.config, shared, af), wp, af, st)

    def advance(n, af, wp, carry):
        params = policy.bind(policy.config, shared, af)
        return rollout.advance(policy, BACKEND, RECOVER, n, params, wp, carry)

    start_b = jax.jit(jax.vmap(start))
    advance_b = jax.jit(jax.vmap(advance, in_axes=(None, 0, 0, 0)), static_argnums=0)
    carry0 = start_b(airframes, states, world)
    whole = advance_b(40, airframes, world, carry0)
    pieces = carry0
    for _ in range(4):
        pieces = advance_b(10, airframes, world, pieces)
    leaves = jax.tree_util.tree_leaves
    for a, b in zip(leaves(whole), leaves(pieces), strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-6, atol=1e-6)  # one scan == scan segments
    assert advance_b._cache_size() == 2  # n=40 and n=10; the repeated n=10 calls reuse it
    # vmap == loop: every drone alone (replicated into the same batch shape, so no new
    # compilation) gives its row of the batched result, to float32 rounding: XLA:CPU's loops
    # may round a row differently depending on its position (vector body or remainder), and 40
    # steps of a tumbling recovery amplify that 1e-7 to a few 1e-6.
    for i in range(3):
        alone = jax.tree_util.tree_map(
            lambda x, i=i: jnp.stack([x[i]] * 3), (airframes, states, world)
        )
        single = advance_b(40, alone[0], alone[2], start_b(*alone))
        for a, b in zip(
            jax.tree_util.tree_leaves(whole), jax.tree_util.tree_leaves(single), strict=True
        ):
            np.testing.assert_allclose(a[i], b[0], rtol=1e-4, atol=1e-4)
    assert advance_b._cache_size() == 2


def test_sweep_cli_end_to_end(tmp_path, capsys) -> None:
    out = tmp_path / "sweep"
    code = main(
        [
            "sweep",
            "--airframes",
            "6",
            "--policy",
            "raptor",
            "--scenario",
            "recover",
            "--seed",
            "3",
            "--out",
            str(out),
            "--checkpoint",
            str(shared_raptor_dir() / "raptor_checkpoint.h5"),
        ]
    )
    assert code == 0
    captured = capsys.readouterr()
    assert "sweep raptor/recover" in captured.err and "500/500" in captured.err  # the bar
    assert "raptor / recover: success" in captured.out
    summary = json.loads((out / "summary.json").read_text())
    assert tuple(summary) == SUMMARY_KEYS
    assert summary["airframes"] == 6 and summary["seed"] == 3 and summary["policy"] == "raptor"
    assert 0.0 <= summary["success_rate"] <= 1.0 and summary["env_steps_per_s"] > 0
    with (out / "airframes.csv").open() as handle:
        rows = list(csv.DictReader(handle))
    assert len(rows) == 6 and {"mass_kg", "thrust_to_weight", "success_rate"} <= set(rows[0])
    for name in (
        "error_vs_mass_kg",
        "error_vs_thrust_to_weight",
        "error_vs_motor_tau_rise_s",
        "error_vs_torque_to_inertia",
        "success_map",
    ):
        assert (out / f"{name}.png").stat().st_size > 1000
    assert "success rate" in (out / "report.md").read_text()


@pytest.mark.parametrize("name", ["step", "figure8"])
def test_one_drone_episode_equals_the_sweep_runner_for_the_cascade(name: str) -> None:
    # rollout.episode (one drone, one call) against run_episodes (the sweep's batched, segmented
    # runner), with the registry's PX4-style cascade on the three presets.
    policy, shared = get_policy("cascade")
    scenario = get_scenario(name)
    airframes = stack_airframes([get_preset(p) for p in sorted(PRESETS)])
    keys = jax.random.split(jax.random.key(5), len(PRESETS))
    states = jax.vmap(rollout.initial_state, in_axes=(0, None, 0))(keys, scenario, airframes)
    world = BACKEND.make_params(airframes, EMPTY, 1.0 / policy.control_rate_hz)

    def one(af, st, wp):  # noqa: ANN001, ANN202
        return rollout.episode(policy, BACKEND, scenario, shared, wp, af, st)

    alone = jax.jit(jax.vmap(one))(airframes, states, world)
    host = jax.tree_util.tree_map(np.asarray, (airframes, states))
    run = run_episodes(policy, shared, BACKEND, scenario, host[0], _with_episode_axis(host[1]))
    for field in ("crashed", "nonfinite", "final_error_m", "track_error_m", "max_error_m"):
        np.testing.assert_allclose(
            run.episodes[field][:, 0], np.asarray(getattr(alone, field)), atol=SEGMENTS_ATOL_M
        )
    assert not run.episodes["crashed"].any()  # the cascade flies every preset through it
    assert summarize({k: v[:, 0] for k, v in run.episodes.items()}, scenario)["success_rate"] == 1.0


def _with_episode_axis(tree):  # noqa: ANN001, ANN202
    return jax.tree_util.tree_map(lambda x: x[:, None], tree)


def test_the_sweep_compiled_beside_its_sampler_flies_as_run_episodes(raptor_policy) -> None:
    # run_sweep compiles the closed loop on stand-ins (the nominal airframe repeated, zero
    # states) while the sampler runs in a worker: the same episodes as compiling on the samples.
    checkpoint = str(shared_raptor_dir() / "raptor_checkpoint.h5")
    config = SweepConfig(airframes=5, initial_states=2, seed=7, checkpoint=checkpoint)
    result = run_sweep(config)
    scenario = get_scenario(config.scenario)
    airframes, states = sample_problem(config, scenario)
    run = run_episodes(*raptor_policy, BACKEND, scenario, airframes, states)
    np.testing.assert_array_equal(result.airframes.mass, airframes.mass)
    for field, values in run.episodes.items():
        np.testing.assert_array_equal(result.episodes[field], values, err_msg=field)
    # Programs compiled for 5 x 2 refuse another batch with a message, never fly it.
    programs = compile_episodes(*raptor_policy, BACKEND, scenario, airframes, states)
    fewer = jax.tree_util.tree_map(lambda x: x[:4], (airframes, states))
    with pytest.raises(ValueError, match="not the one the programs were compiled for"):
        fly_episodes(programs, *fewer)


def test_presets_and_raptor_weights_load_without_compiling(caplog) -> None:
    # Each eager jax.numpy call on the host would compile a program (tens of ms on a first
    # run); presets, their validation and the checkpoint's weights stay in NumPy.
    caplog.set_level(logging.DEBUG, logger="jax")
    with jax.log_compiles(True):
        airframe = crazyflie()
        get_preset("x500")
        load_params(shared_raptor_dir() / "raptor_checkpoint.h5")
        host = jax.tree_util.tree_map(np.asarray, airframe)
        ratio = host.thrust_to_weight()
    compiled = [r.getMessage() for r in caplog.records if "XLA compilation" in r.getMessage()]
    assert compiled == []
    assert isinstance(ratio, np.generic) and isinstance(airframe.mass, jax.Array)
    np.testing.assert_allclose(ratio, jax.jit(lambda a: a.thrust_to_weight())(airframe), 1e-6)


def test_an_mjx_sweep_compiles_on_its_samples() -> None:
    # MJX's model keeps the first airframe's values as static data: its loop cannot be compiled
    # on stand-ins before sampling (fly_episodes would refuse the samples), so run_sweep samples
    # first for such a backend.
    checkpoint = str(shared_raptor_dir() / "raptor_checkpoint.h5")
    assert not get_backend("mjx").shape_only_params and BACKEND.shape_only_params
    result = run_sweep(SweepConfig(backend="mjx", airframes=2, seed=1, checkpoint=checkpoint))
    assert result.summary["airframes"] == 2 and 0.0 <= result.summary["success_rate"] <= 1.0
    assert result.episodes["crashed"].shape == (2, 1)
