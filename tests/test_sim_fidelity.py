"""jaxfly's RAPTOR loop against foundation-policy + l2f on the same airframes and initial states."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from jaxfly.bench.fidelity import compare, fidelity_airframes
from jaxfly.bench.l2f_reference import run_reference
from jaxfly.cli import main
from jaxfly.sim.scenarios import RECOVER

N = 128  # one outcome flip is 0.78 percentage points


@pytest.fixture(scope="module")
def result() -> dict:
    return compare(N, seed=0)


def test_success_rates_agree_within_one_point(result) -> None:
    assert result["success_rate_difference_pp"] <= 1.0
    assert result["outcome_agreement"] >= 1.0 - 1.0 / N - 1e-9
    # Not a trivial agreement: RAPTOR recovers most, but not all, of these airframes.
    assert 0.3 < result["success_rate_l2f"] < 1.0


def test_final_positions_agree_where_both_succeed(result) -> None:
    # float32 in both simulators, different operation order: trajectories drift apart slowly.
    assert result["final_error_abs_diff_median_m"] < 1e-3


def test_reference_reads_back_l2fs_initial_states() -> None:
    airframes = fidelity_airframes(4, seed=5)
    run = run_reference(airframes, RECOVER, seed=5)
    s = run.initial_states
    assert s.position.shape == (4, 3) and np.all(np.abs(s.position) <= 0.5)
    np.testing.assert_allclose(np.linalg.norm(s.quaternion, axis=1), 1.0, atol=1e-5)
    assert np.all((s.rotor_state >= 0) & (s.rotor_state <= 0.5))
    assert run.wall_s > 0 and run.episodes["crashed"].shape == (4,)


def test_reference_refuses_what_l2f_cannot_represent() -> None:
    airframes = fidelity_airframes(2, seed=0)
    with pytest.raises(ValueError, match="disturbance"):
        run_reference(airframes.replace(disturbance_force_std=np.ones(2)), RECOVER)


def test_bench_sweep_cli_writes_its_three_parts(tmp_path) -> None:

    out = tmp_path / "sweep.json"
    argv = ["bench", "sweep", "--airframes", "8", "--scale", "8", "--scaling-devices", "1"]
    assert main([*argv, "--per-device", "8", "--out", str(out)]) == 0
    report = json.loads(out.read_text())
    head = report["head_to_head"]  # jaxfly and foundation-policy + l2f on the same 8 airframes
    assert head["airframes"] == 8 and head["outcome_agreement"] == 1.0
    assert head["ratio_jaxfly_over_l2f"] == pytest.approx(
        head["wall_s_jaxfly"] / head["wall_s_l2f"]
    )
    assert head["ratio_with_compile"] > head["ratio_jaxfly_over_l2f"]
    (row,) = report["scaling"]
    assert row["airframes"] == 8 and row["steps"] == 500  # 5 s at 100 Hz
    assert row["policy_steps_per_s"] == pytest.approx(8 * 500 / row["wall_s"], rel=1e-6)
    (weak,) = report["weak_scaling"]
    assert weak["devices"] == 1 and weak["efficiency"] == pytest.approx(1.0)


def test_fidelity_script_exits_zero_and_writes_the_comparison(tmp_path) -> None:

    out = tmp_path / "fidelity.json"
    cmd = [sys.executable, "scripts/fidelity_l2f.py", "--airframes", "8", "--out", str(out)]
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-2000:]
    result = json.loads(out.read_text())
    assert result["airframes"] == 8 and result["success_rate_difference_pp"] <= 1.0
    assert f"wrote {out}" in done.stdout
