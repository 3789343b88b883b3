"""Full traces of chosen episodes of a VLN batch, the profiled flight, per-stage times.

One batch of three short lab episodes with a perfect oracle (one program, compiled once),
episodes 0 and 2 traced. The traces are checked against the batch's own per-episode metrics
(final position, goals published, queries, least clearance), and the profiled flight
(:func:`jaxfly.sim.vln_profile.profiled_run`, one blocking call per period) against
:func:`jaxfly.sim.vln.run_vln` flying the same program in segments. The per-stage times
(:func:`jaxfly.sim.vln_profile.stage_times`, what ``jaxfly bench vln --stages`` reports) are
taken on the same batch: its program and stage programs compile once for the whole file.
"""

from __future__ import annotations

import argparse
import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxfly.bench import vln as bench_vln
from jaxfly.grounding.oracle import OracleParams
from jaxfly.sim import vln, vln_profile, vln_trace
from jaxfly.sim.episode import TICK_HZ
from jaxfly.world import geometry

PERFECT = OracleParams(p_not_visible_present=0.0, p_modal_region=1.0)
CFG = vln.VlnConfig(duration_s=8.0, trace_episodes=(0, 2))
SEEDS = [0, 1, 2]
POS_TOL = 1e-6  # [m]: the trace holds the same float32 state the metrics read


@pytest.fixture(scope="module")
def batch() -> dict:
    return vln.run_vln(CFG, vln.make_episodes(SEEDS), PERFECT)


def _trace(batch: dict, j: int) -> dict:
    b = CFG.trace_episodes[j]
    return vln_trace.episode(batch["traces"], j, batch["flight_time_s"][b], CFG)


def test_a_trace_ends_where_its_episode_ends_with_its_goals_and_queries(batch):
    for j, b in enumerate(CFG.trace_episodes):
        tr = _trace(batch, j)
        ticks = round(float(batch["flight_time_s"][b]) * TICK_HZ)
        assert tr["position"].shape == tr["setpoint"].shape == (ticks, 3)
        np.testing.assert_allclose(tr["position"][-1], batch["final_position"][b], atol=POS_TOL)
        assert len(tr["goals"]) == int(batch["goals_published"][b]) >= 1
        np.testing.assert_allclose(tr["goals"][-1], batch["last_goal"][b], atol=POS_TOL)
        assert len(tr["queries"]) == int(batch["queries"][b])
        assert [q["t"] for q in tr["queries"]] == [2.0 * i for i in range(len(tr["queries"]))]
        assert tr["referent"] >= 0
        # One 10 ms tick moves the vehicle by far less than a metre: the rows are in order.
        assert np.max(np.linalg.norm(np.diff(tr["position"], axis=0), axis=1)) < 0.05


def test_the_trace_gives_the_batchs_least_clearance(batch):
    # The metric is the least signed distance from the scene over the positions after every
    # tick: the trace's rows, measured again here.
    for j, b in enumerate(CFG.trace_episodes):
        tr = _trace(batch, j)
        scene = jax.tree.map(jnp.asarray, tr["scene"])
        sd = jax.vmap(lambda p, s=scene: geometry.signed_distance(s, p))(tr["position"])
        assert float(jnp.min(sd)) == pytest.approx(float(batch["min_clearance_m"][b]), abs=1e-6)


def test_the_profiled_flight_equals_run_vln(batch):
    episodes = vln.make_episodes(SEEDS)
    # The stage programs compiled ahead of time, from the program's shapes, as eval does.
    programs = vln_profile.compile_stages(CFG, episodes, PERFECT, workers=2)
    assert set(programs) == set(vln_profile.STAGES)
    outputs, profile = vln_profile.profiled_run(
        CFG, episodes, PERFECT, repeats=1, warm_periods=4, stage_programs=programs
    )
    assert outputs["compile_s"] == 0.0  # the program run_vln compiled
    for name, value in batch.items():
        if name in ("compile_s", "run_s", "programs_loaded"):
            continue
        got = outputs[name]
        if name == "traces":
            for key in ("position", "setpoint", "goal", "cell", "answer_goal"):
                np.testing.assert_array_equal(got[key], value[key], err_msg=key)
            continue
        np.testing.assert_array_equal(np.asarray(got), np.asarray(value), err_msg=name)
    assert profile["episodes"] == len(SEEDS) and set(profile["stages"]) == set(vln_profile.STAGES)


def test_trace_indices_must_be_in_the_batch():
    with pytest.raises(ValueError, match="batch indices"):
        vln.VlnConfig(trace_episodes=(-1,))
    cfg = dataclasses.replace(CFG, trace_episodes=(5,))
    with pytest.raises(ValueError, match="must index the batch's 3 episodes"):
        vln.run_vln(cfg, vln.make_episodes(SEEDS), PERFECT)


@pytest.fixture(scope="module")
def stage_result(batch) -> dict:
    # After test_the_profiled_flight_equals_run_vln (file order): the stage programs load from
    # the run's compile cache, the batch's program from this process.
    return vln_profile.stage_times(
        CFG, vln.make_episodes(SEEDS), PERFECT, repeats=2, warm_periods=6
    )


def test_every_stage_is_timed_with_positive_finite_times(stage_result):
    result = stage_result
    assert tuple(result["stages"]) == vln_profile.STAGES
    for name, row in result["stages"].items():
        assert math.isfinite(row["s_per_call"]) and row["s_per_call"] > 0, name
        assert math.isfinite(row["s_per_sim_s"]) and row["s_per_sim_s"] >= 0, name
        assert row["calls_per_sim_s"] >= 0, name
    rates = {name: row["calls_per_sim_s"] for name, row in result["stages"].items()}
    assert rates["fusion"] == rates["supervisor"] == CFG.camera_hz
    assert rates["grounding"] == rates["camera_whole"] == CFG.camera_hz / CFG.grounding_every
    assert rates["camera"] + rates["camera_whole"] == pytest.approx(CFG.camera_hz)
    assert rates["dynamics"] == rates["tracking"] == rates["decide"] == 100
    assert rates["planning"] <= result["planning"]["planning_ticks_per_s"]
    assert result["program_s_per_sim_s"] > 0 and result["stages_s_per_sim_s"] > 0


def test_shares_sum_to_one(stage_result):
    shares = [row["share"] for row in stage_result["stages"].values()]
    assert sum(shares) == pytest.approx(1.0) and min(shares) >= 0


def test_the_batch_is_timed_after_the_periods_flown(stage_result):
    assert stage_result["episodes"] == len(SEEDS) and stage_result["period"] == 6
    low, high = stage_result["planning"]["busy_share"]
    assert 0 <= low <= high <= 1
    assert stage_result["planning"]["plan_lanes"] == 1  # a quarter of three lanes, at least one


def test_busy_planning_ticks_are_bounded_by_the_plans_per_period():
    # Periods x lanes: a burst of 4 plans (2 lanes per call -> 2 ticks), 1 plan, 2 on one lane.
    plans = np.array([[1, 1, 1, 1], [0, 1, 0, 0], [2, 0, 0, 0], [0, 0, 0, 0]])
    assert vln_profile._busy_ticks(plans, lanes_n=2, per_period=4) == (2 + 1 + 2, 4 + 1 + 2)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"repeats": 0}, "repeats must be >= 1"),
        ({"warm_periods": 0}, r"warm_periods must be in \[1, 40\]"),
        ({"warm_periods": 41}, r"warm_periods must be in \[1, 40\]"),
        ({"oracle": OracleParams(p_modal_region=2.0)}, "p_modal_region"),
    ],
)
def test_bad_arguments_raise_before_anything_compiles(kwargs, match):
    with pytest.raises(ValueError, match=match):
        vln_profile.stage_times(CFG, vln.make_episodes(SEEDS), **kwargs)


def test_stage_programs_need_a_worker():
    with pytest.raises(ValueError, match="workers must be >= 1"):
        vln_profile.compile_stages(CFG, vln.make_episodes(SEEDS), workers=0)


def test_a_batch_and_a_config_are_required():
    with pytest.raises(ValueError, match="cfg must be a VlnConfig"):
        vln_profile.stage_times({"duration_s": 2.0}, vln.make_episodes(SEEDS))
    with pytest.raises(ValueError, match="vln.make_episodes"):
        vln_profile.stage_times(CFG, [0, 1])


def test_the_bench_rejects_no_timed_calls():
    parser = argparse.ArgumentParser()
    bench_vln.add_arguments(parser)
    with pytest.raises(ValueError, match="--repeats must be >= 1"):
        bench_vln.run(parser.parse_args(["--stages", "--repeats", "0"]))
