"""Per-stage compute time of the batched VLN program: one small config, two episodes."""

from __future__ import annotations

import argparse
import math

import numpy as np
import pytest

from jaxfly.bench import vln as bench_vln
from jaxfly.grounding.oracle import OracleParams
from jaxfly.sim import vln, vln_profile

CFG = vln.VlnConfig(duration_s=2.0)
EPISODES = vln.make_episodes([0, 1])


@pytest.fixture(scope="module")
def result() -> dict:
    return vln_profile.stage_times(CFG, EPISODES, repeats=2, warm_periods=6)


def test_every_stage_is_timed_with_positive_finite_times(result):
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


def test_shares_sum_to_one(result):
    shares = [row["share"] for row in result["stages"].values()]
    assert sum(shares) == pytest.approx(1.0) and min(shares) >= 0


def test_the_batch_is_timed_after_the_periods_flown(result):
    assert result["episodes"] == 2 and result["period"] == 6
    low, high = result["planning"]["busy_share"]
    assert 0 <= low <= high <= 1
    assert result["planning"]["plan_lanes"] == 1  # a quarter of two lanes, at least one


def test_busy_planning_ticks_are_bounded_by_the_plans_per_period():
    # Periods x lanes: a burst of 4 plans (2 lanes per call -> 2 ticks), 1 plan, 2 on one lane.
    plans = np.array([[1, 1, 1, 1], [0, 1, 0, 0], [2, 0, 0, 0], [0, 0, 0, 0]])
    assert vln_profile._busy_ticks(plans, lanes_n=2, per_period=4) == (2 + 1 + 2, 4 + 1 + 2)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"repeats": 0}, "repeats must be >= 1"),
        ({"warm_periods": 0}, r"warm_periods must be in \[1, 10\]"),
        ({"warm_periods": 11}, r"warm_periods must be in \[1, 10\]"),
        ({"oracle": OracleParams(p_modal_region=2.0)}, "p_modal_region"),
    ],
)
def test_bad_arguments_raise_before_anything_compiles(kwargs, match):
    with pytest.raises(ValueError, match=match):
        vln_profile.stage_times(CFG, EPISODES, **kwargs)


def test_stage_programs_need_a_worker():
    with pytest.raises(ValueError, match="workers must be >= 1"):
        vln_profile.compile_stages(CFG, EPISODES, workers=0)


def test_a_batch_and_a_config_are_required():
    with pytest.raises(ValueError, match="cfg must be a VlnConfig"):
        vln_profile.stage_times({"duration_s": 2.0}, EPISODES)
    with pytest.raises(ValueError, match="vln.make_episodes"):
        vln_profile.stage_times(CFG, [0, 1])


def test_the_bench_rejects_no_timed_calls():
    parser = argparse.ArgumentParser()
    bench_vln.add_arguments(parser)
    with pytest.raises(ValueError, match="--repeats must be >= 1"):
        bench_vln.run(parser.parse_args(["--stages", "--repeats", "0"]))
