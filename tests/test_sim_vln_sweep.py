"""``jaxfly sweep --scenario vln``: the airframe stress test of the VLN stack, end to end.

One sweep (3 airframes x 2 layouts, 4 s, seed 1: one compile of the batched VLN program, the
module's only one) runs through the CLI entry point; the other tests read its outputs or check
input errors that are raised before anything compiles.
"""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pytest

from jaxfly.cli import main
from jaxfly.sim.episode_metrics import FAILURES
from jaxfly.sim.scenarios import get_scenario
from jaxfly.sim.sweep import SweepConfig, sample_problem
from jaxfly.sim.vln_report import binned_success, wilson_interval
from jaxfly.sim.vln_sweep import SEED_STRIDE, VlnSweepConfig, sample_sweep_airframes

# 10 episodes: the shape of test_sim_vln_faults.py's fault-free batch, so the run's compile cache
# serves both files one program (the loop does not depend on the duration).
AIRFRAMES, LAYOUTS, SEED = 5, 2, 1
ARGV = [
    "sweep",
    "--scenario", "vln",
    "--airframes", str(AIRFRAMES),
    "--initial-states", str(LAYOUTS),
    "--seed", str(SEED),
    "--duration", "4",
    "--no-progress",
]  # fmt: skip
SUMMARY_KEYS = {
    "scenario", "scene", "policy", "instruction", "oracle", "airframes", "layouts_per_airframe",
    "episodes", "seed", "duration_s", "success_rate", "crash_rate", "failure_rates",
    "goal_error_median_m", "goal_error_p90_m", "tracking_error_mean_m", "tracking_error_p90_m",
    "time_to_goal_median_s", "periods", "device", "compile_s", "programs_loaded", "wall_s",
    "episodes_per_s", "sim_s_per_wall_s",
}  # fmt: skip
CSV_COLUMNS = {
    "episode", "airframe", "layout", "layout_seed", "mass_kg", "thrust_to_weight",
    "motor_tau_rise_s", "torque_to_inertia", "success", "goal_error_m", "tracking_error_mean_m",
    "collision", "min_clearance_m", "flight_time_s", "queries", "plans", "final_position_x",
    "last_goal_z", "rejections", "failure",
}  # fmt: skip


@pytest.fixture(scope="module")
def sweep_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("vln_sweep")
    assert main([*ARGV, "--out", str(out)]) == 0
    return out


def _rows(out: Path) -> list[dict]:
    with (out / "episodes.csv").open() as f:
        return list(csv.DictReader(f))


def test_the_summary_has_every_key_and_the_outcomes_add_up(sweep_dir):
    s = json.loads((sweep_dir / "summary.json").read_text())
    assert set(s) == SUMMARY_KEYS
    assert (s["scene"], s["policy"], s["oracle"]) == ("lab", "raptor", "paper")
    assert s["instruction"] == "go to the trash bin"
    assert (s["airframes"], s["episodes"], s["duration_s"]) == (AIRFRAMES, AIRFRAMES * LAYOUTS, 4)
    assert list(s["failure_rates"]) == list(FAILURES)
    assert s["success_rate"] + sum(s["failure_rates"].values()) == pytest.approx(1.0)
    assert s["crash_rate"] == pytest.approx(s["failure_rates"]["collision"])
    assert s["compile_s"] > 0 and s["wall_s"] > 0
    assert s["episodes_per_s"] == pytest.approx(s["episodes"] / s["wall_s"])
    assert 0 < s["periods"] <= 20  # 4 s at 5 Hz
    assert s["sim_s_per_wall_s"] > 0


def test_the_csv_has_one_row_per_episode_with_its_airframe_and_layout(sweep_dir):
    rows = _rows(sweep_dir)
    assert len(rows) == AIRFRAMES * LAYOUTS
    assert CSV_COLUMNS <= set(rows[0])
    # Airframe-major order; every airframe flies the same layouts (a paired design).
    airframes = [a for a in range(AIRFRAMES) for _ in range(LAYOUTS)]
    assert [int(r["airframe"]) for r in rows] == airframes
    layouts = [SEED * SEED_STRIDE + j for j in range(LAYOUTS)]
    assert [int(r["layout_seed"]) for r in rows] == layouts * AIRFRAMES
    s = json.loads((sweep_dir / "summary.json").read_text())
    failures = [r["failure"] for r in rows]
    assert all(f in FAILURES for f in failures if f)
    assert all((f == "") == (r["success"] == "1") for f, r in zip(failures, rows, strict=True))
    for label, rate in s["failure_rates"].items():
        assert failures.count(label) == round(rate * len(rows))
    # The airframes are those `jaxfly sweep --seed 1` draws for the same count.
    mass = np.asarray([float(r["mass_kg"]) for r in rows[::LAYOUTS]])
    swept, _ = sample_problem(SweepConfig(airframes=AIRFRAMES, seed=SEED), get_scenario("recover"))
    np.testing.assert_allclose(mass, np.asarray(swept.mass), rtol=1e-5)
    np.testing.assert_allclose(mass, sample_sweep_airframes(SEED, AIRFRAMES).mass, rtol=1e-5)


def test_plots_and_report_are_written(sweep_dir):
    for column in ("mass_kg", "thrust_to_weight", "motor_tau_rise_s"):
        png = sweep_dir / f"success_vs_{column}.png"
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    s = json.loads((sweep_dir / "summary.json").read_text())
    report = (sweep_dir / "report.md").read_text()
    assert f"| success rate | {s['success_rate']:.1%} |" in report
    assert f"| crash (collision) rate | {s['crash_rate']:.1%} |" in report
    for label, rate in s["failure_rates"].items():
        assert f"| {label} | {round(rate * s['episodes'])} | {rate:.1%} |" in report
    assert "success_vs_mass_kg.png" in report and "episodes.csv" in report
    assert "Worst and best parameter bins" in report


def test_the_wilson_interval_matches_the_hand_computed_one():
    # 8 of 10, z = 1.96: (p + z^2/2n) / (1 + z^2/n) -+ z sqrt(p(1-p)/n + z^2/4n^2) / (1 + z^2/n)
    lo, hi = wilson_interval(8, 10)
    assert (float(lo), float(hi)) == pytest.approx((0.490162, 0.943318), abs=1e-6)
    # 0 of 5: the upper bound is z^2 / (n + z^2) = 3.8415 / 8.8415.
    assert float(wilson_interval(0, 5)[1]) == pytest.approx(0.434482, abs=1e-6)
    # Two equal-count bins of 10 with 8 and 2 successes.
    x = np.arange(20.0)
    success = np.r_[np.ones(8), np.zeros(2), np.ones(2), np.zeros(8)].astype(bool)
    b = binned_success(x, success, n_bins=2)
    assert b["n"].tolist() == [10, 10] and b["successes"].tolist() == [8, 2]
    assert b["ci_lo"][0] == pytest.approx(0.490162, abs=1e-6)
    assert b["ci_hi"][0] == pytest.approx(0.943318, abs=1e-6)
    assert b["ci_lo"][1] == pytest.approx(1 - 0.943318, abs=1e-6)
    assert b["hi"][-1] == 19.0  # the last bin holds the largest value


@pytest.mark.parametrize(
    ("flags", "message"),
    [
        (["--scenario", "vln", "--scene", "moon"], "choose from lab, lab_clutter"),
        (["--scenario", "vln", "--policy", "pid"], "choose one of: raptor, cascade"),
        (["--scenario", "vln", "--backend", "mjx"], "analytic dynamics only"),
        (["--scenario", "vln", "--oracle", "vlm"], "choose from paper, perfect"),
        (["--scenario", "vln", "--instruction", "go to the moon"], "choose from trash bin"),
        (["--scenario", "vln", "--rate", "400"], "--rate applies to --scenario recover"),
        (["--scenario", "vln", "--initial-states", "0"], "--initial-states must be in"),
        (["--scenario", "vln", "--duration", "0"], "--duration must be > 0"),
        (["--scenario", "vln", "--seed", "-1"], "--seed must be in [0,"),
        (["--scene", "lab"], "--scene applies to --scenario vln only"),
        (["--scenario", "step", "--duration", "5"], "recover, step, figure8, vln"),
    ],
)
def test_bad_flags_name_the_choices(flags, message, tmp_path, capsys):
    assert main(["sweep", *flags, "--airframes", "1", "--out", str(tmp_path)]) == 2
    assert message in capsys.readouterr().err
    assert not any(tmp_path.iterdir())  # refused before anything ran or was written


def test_the_config_refuses_seeds_whose_layouts_overflow_int32():
    top = (2**31 - 2 - 1) // SEED_STRIDE
    VlnSweepConfig(seed=top)
    with pytest.raises(ValueError, match=f"--seed must be in \\[0, {top}\\]"):
        VlnSweepConfig(seed=top + 1)
