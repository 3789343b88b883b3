"""``jaxfly bench plan``: its options, its report, and the figures it computes."""

import argparse
import json

import numpy as np
import pytest
from planner_fixtures import EGO, forest_set

from jaxfly.bench import plan as bench_plan
from jaxfly.bench.common import parse_overrides
from jaxfly.bench.plan import problem_key
from jaxfly.bench.plan_figures import time_breakdown
from jaxfly.bench.plan_optax import compare_optax
from jaxfly.cli import main
from jaxfly.planner.batch import BatchConfig
from jaxfly.planner.config import EgoConfig

COST_RTOL = 0.01  # final cost of our L-BFGS against optax.lbfgs (0.02 % seen on 8 forests)


def test_bad_bench_settings_raise_value_error() -> None:

    with pytest.raises(ValueError, match="--search-unroll"):
        bench_plan._parse(argparse.Namespace(batch="1", density="mid", problems=4, search_unroll=0))
    with pytest.raises(ValueError, match="--profile-top"):
        bench_plan._parse(argparse.Namespace(batch="1", density="mid", problems=4, profile_top=-1))
    bad = argparse.Namespace(batch="1,x", density="mid", problems=4)
    with pytest.raises(ValueError, match="--batch"):
        bench_plan._parse(bad)
    with pytest.raises(ValueError, match="--density"):
        bench_plan._parse(argparse.Namespace(batch="1", density="dense", problems=4))
    for text, message in [
        ("fraction=0.3", "--batch-config: expected name=value with a name among"),
        ("search_fraction", "expected name=value"),
        ("search_fraction=high", "search_fraction takes a number"),
        ("max_wait=2.5", "max_wait takes an integer"),
        ("search_fraction=2", "search_fraction must be in"),  # BatchConfig.validate
        ("newton_fraction=0", "newton_fraction must be in"),
    ]:
        args = argparse.Namespace(batch="1", density="mid", problems=4, batch_config=text)
        with pytest.raises(ValueError, match=message):
            bench_plan._parse(args)
    for text, message in [
        ("products=blas", "products must be one of"),  # LbfgsConfig.validate
        ("memory=0", "memory, max_iterations and max_linesearch must be >= 1"),
        ("product=fused", "--solver-config: expected name=value"),
    ]:
        args = argparse.Namespace(batch="1", density="mid", problems=4, solver_config=text)
        with pytest.raises(ValueError, match=message):
            bench_plan._parse(args)
    for text, message in [
        ("solver.rebound=3", "expected name=value"),  # a nested config is opened, not set
        ("refine_newton_steps=0", "expected name=value"),  # a field is named with its group
        ("capacities.search_window=3", "search_window is not a number, flag or string"),
        ("solver.refine_newton_steps=-1", "refine_newton_steps must be >= 0"),  # validate()
    ]:
        args = argparse.Namespace(batch="1", density="mid", problems=4, planner_config=text)
        with pytest.raises(ValueError, match=message):
            bench_plan._parse(args)
    fused = argparse.Namespace(solver_config="products=fused_reduce")
    cfg = bench_plan.planner_config(fused)
    assert cfg.solver.rebound.products == cfg.solver.refine.products == "fused_reduce"
    # Each stage keeps the rest.
    assert cfg.solver.refine.g_epsilon == EgoConfig().solver.refine.g_epsilon
    both = argparse.Namespace(
        planner_config="solver.refine_newton_steps=0,solver.rebound.max_iterations=50,"
        "capacities.max_segments=6",
        solver_config="memory=8",
    )
    cfg = bench_plan.planner_config(both)
    assert (
        cfg.solver.refine_newton_steps == 0
        and cfg.solver.rebound.memory == cfg.solver.refine.memory == 8
    )
    assert cfg.solver.rebound.max_iterations == 50 and cfg.solver.refine.max_iterations == 200
    assert cfg.capacities.max_segments == 6
    assert cfg.parameters.check_fraction == 1.0  # the bench's own setting stays


def test_batch_config_overrides_set_typed_fields() -> None:

    got = parse_overrides(BatchConfig(), " max_wait=8, search_fraction=0.5,", "--batch-config")
    assert got == BatchConfig(max_wait=8, search_fraction=0.5)
    assert isinstance(got.max_wait, int) and isinstance(got.search_fraction, float)
    assert parse_overrides(BatchConfig(), "", "--batch-config") == BatchConfig()


def test_bench_plan_keys_each_problem_set_by_its_density_name() -> None:

    # A density's problems do not depend on which other densities the run times.
    assert [problem_key(0, d) for d in ("low", "mid", "high")] == [0, 1, 2]
    assert problem_key(3, "mid") == 3001
    with pytest.raises(ValueError, match="dense"):
        problem_key(0, "dense")


def test_bench_plan_writes_the_issue_schema(tmp_path) -> None:

    out = tmp_path / "plan.json"
    # Batches of all 8 problems: the quality pass plans them in one call of the same shape, so
    # each batched program compiles once (the flat one takes ~40 s on a CPU).
    argv = ["bench", "plan", "--batch", "1,8", "--density", "low", "--problems", "8"]
    assert main([*argv, "--repeats", "2", "--optax-problems", "0", "--json", str(out)]) == 0
    report = json.loads(out.read_text())
    assert isinstance(report["device"], str) and isinstance(report["xla_small_loops"], bool)
    assert isinstance(report["synchronous_dispatch"], bool)
    keys = {"batch", "density", "problems", "success_rate", "clearance_min_m", "path_ratio"}
    keys |= {"latency_ms_median", "latency_ms_p90", "plans_per_s"}
    assert [row["batch"] for row in report["rows"]] == [1, 8]
    for row in report["rows"]:
        assert keys <= set(row)
        assert 0.0 <= row["success_rate"] <= 1.0 and row["plans_per_s"] > 0.0
        assert row["problem_key"] == 0  # low's set for seed 0, wherever low stands in --density
    breakdown = report["rows"][0]["time_breakdown"]  # batch 1 only
    assert breakdown["evaluations_median"] > 0 and breakdown["rounds_median"] >= 1
    assert "time_breakdown" not in report["rows"][1]
    # The flat batch driver plans the same problems with the same outcomes.
    flat = tmp_path / "flat.json"
    argv = ["bench", "plan", "--batch", "8", "--density", "low", "--problems", "8", "--batched"]
    argv += ["flat", "--lanes", "2", "--repeats", "2", "--optax-problems", "0", "--profile"]
    argv += ["--batch-config", "search_fraction=0.5"]
    assert main([*argv, "--search-unroll", "3", "--json", str(flat)]) == 0
    flat_report = json.loads(flat.read_text())
    assert flat_report["batched"] == "flat" and report["batched"] == "vmap"
    assert flat_report["batch_config"]["search_fraction"] == 0.5
    assert "batch_config" not in report
    assert flat_report["lanes"] == 2 and flat_report["search_unroll"] == 3
    assert flat_report["maps"] == "shared" and report["maps"] == "copies"  # flat: grid_index
    steps = flat_report["rows"][0]["steps"]  # flat rows only
    assert steps["lanes"] == 2 and steps["steps_median"] >= 1 and steps["step_ms_median"] > 0
    assert 0.0 < steps["lane_utilisation"] <= 1.0 and 1 <= steps["changes_median"] < 1e4
    assert "steps" not in report["rows"][1]
    profile = flat_report["rows"][0]["profile"]  # --profile: one traced call per row
    assert profile["events"] > 0 and profile["busy_ms"] > 0.0 and profile["top_ops"]
    assert "profile" not in report["rows"][0]
    assert abs(flat_report["rows"][0]["success_rate"] - report["rows"][1]["success_rate"]) <= 0.25


def test_time_breakdown_recovers_a_known_split() -> None:

    rng = np.random.default_rng(0)
    work = np.column_stack([rng.integers(50, 700, 40), rng.integers(1, 9, 40)]).astype(float)
    times = (600.0 + 220.0 * work[:, 1] + 8.5 * work[:, 0]) * 1e-6
    got = time_breakdown(times, work)
    np.testing.assert_allclose(
        [got["fixed_us"], got["per_round_us"], got["per_evaluation_us"]], [600, 220, 8.5], rtol=1e-6
    )
    assert got["evaluations_median"] == np.median(work[:, 0])


def test_bench_solver_comparison_reaches_optax_lbfgs_minimum() -> None:

    # optax.lbfgs is the independent reference: both solvers minimise the same smoothness +
    # feasibility cost from the same start with the same memory and tolerance.
    _, _, requests = forest_set("mid", 3, 1)
    out = compare_optax(requests, EGO, count=3)
    ours, theirs = out["jaxfly"], out["optax"]
    assert ours["cost_median"] == pytest.approx(theirs["cost_median"], rel=COST_RTOL)
    assert 1 <= ours["iterations_median"] <= EGO.solver.rebound.max_iterations
    assert 1 <= theirs["iterations_median"] <= EGO.solver.rebound.max_iterations
    assert np.isfinite(out["optax_over_jaxfly_time"]) and out["optax_over_jaxfly_time"] > 0
