"""Policies of the user's own in the sweep: SPECs, side by side, and the errors a bad SPEC gives."""

from __future__ import annotations

import csv
import json
import sys
from pathlib import Path

import numpy as np
import pytest

from jaxfly.cli import main
from jaxfly.policy import Policy
from jaxfly.policy.spec import load_policies, load_policy, split_specs
from jaxfly.sim.sweep import SweepConfig, run_sweep
from tests.policy_fixtures import shared_raptor_dir

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"
CHECKPOINT = str(shared_raptor_dir() / "raptor_checkpoint.h5")
USER = "pd_hover:make_policy"
AIRFRAMES = 12


@pytest.fixture(autouse=True)
def examples_on_path(monkeypatch):
    monkeypatch.syspath_prepend(str(EXAMPLES))


@pytest.fixture(scope="module")
def side_by_side():
    sys.path.insert(0, str(EXAMPLES))
    try:
        config = SweepConfig(
            policy=f"raptor,{CHECKPOINT},{USER}", checkpoint=CHECKPOINT, airframes=AIRFRAMES, seed=4
        )
        return run_sweep(config)
    finally:
        sys.path.remove(str(EXAMPLES))


def test_a_checkpoint_spec_flies_as_the_registrys_raptor_on_the_same_airframes(side_by_side):
    runs = side_by_side.runs
    assert list(runs) == ["raptor", CHECKPOINT, USER]
    for field, value in runs["raptor"].episodes.items():
        np.testing.assert_array_equal(runs[CHECKPOINT].episodes[field], value, err_msg=field)


def test_each_policy_of_a_side_by_side_sweep_equals_its_own_sweep(side_by_side):
    # Same seed, one policy alone: the same airframes and initial states, so the same episodes.
    alone = run_sweep(SweepConfig(policy=USER, airframes=AIRFRAMES, seed=4))
    for field, value in alone.episodes.items():
        np.testing.assert_array_equal(side_by_side.runs[USER].episodes[field], value, err_msg=field)
    for key in ("success_rate", "crash_rate", "pos_err_median_m", "track_err_mean_m"):
        assert side_by_side.runs[USER].summary[key] == alone.runs[USER].summary[key], key


def test_the_users_policy_flies_and_is_told_apart_from_raptor(side_by_side):
    user = side_by_side.runs[USER].summary
    raptor = side_by_side.runs["raptor"].summary
    assert 0.0 <= user["success_rate"] <= 1.0 and np.isfinite(user["wall_s"])
    assert raptor["success_rate"] >= user["success_rate"]  # a PD law against a foundation policy
    assert side_by_side.summary["policy"] == f"raptor,{CHECKPOINT},{USER}"


def test_a_policy_object_is_a_spec_too():
    from pd_hover import make_policy  # importable once a fixture puts examples/ on the path

    made = make_policy()
    ((label, policy, params),) = load_policies(made)
    assert label == "pd_hover" and policy is made[0] and params == {}
    result = run_sweep(SweepConfig(policy=made[0], airframes=2))
    assert list(result.runs) == ["pd_hover"]


def test_the_command_writes_every_policy(tmp_path):
    out = tmp_path / "sweep"
    args = ["sweep", "--policy", f"raptor,{USER}", "--checkpoint", CHECKPOINT]
    assert main([*args, "--airframes", "6", "--out", str(out), "--no-progress"]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert set(summary["policies"]) == {"raptor", USER}
    for entry in summary["policies"].values():
        assert {"success_rate", "crash_rate", "final_error_median_m", "compile_s"} <= set(entry)
    with (out / "airframes.csv").open() as handle:
        rows = list(csv.DictReader(handle))
    assert [r["policy"] for r in rows] == ["raptor"] * 6 + [USER] * 6
    assert [int(r["airframe"]) for r in rows] == list(range(6)) * 2
    report = (out / "report.md").read_text()
    assert "| `raptor` |" in report and f"| `{USER}` |" in report
    assert "Where the policies disagree" in report
    for name in ("success_vs_mass_kg", "success_vs_thrust_to_weight", "success_map_1"):
        assert (out / f"{name}.png").stat().st_size > 1000


@pytest.mark.parametrize(
    ("spec", "match"),
    [
        ("hover9000", "unknown policy 'hover9000'; expected a registry name"),
        ("missing.h5", "no such checkpoint file"),
        ("no_such_module_xyz:make", "cannot import module 'no_such_module_xyz'"),
        ("pd_hover:no_such_function", "has no function 'no_such_function'"),
        ("pd_hover:PdConfig", "gave a PdConfig; expected a jaxfly.policy.Policy"),
    ],
)
def test_a_bad_spec_says_what_was_expected(spec, match):
    with pytest.raises(ValueError, match=match):
        load_policy(spec)


def test_a_file_that_is_no_raptor_checkpoint_is_refused(tmp_path):
    fake = tmp_path / "weights.h5"
    fake.write_text("not hdf5")
    with pytest.raises(ValueError, match="is not a RAPTOR-format checkpoint"):
        load_policy(str(fake))


@pytest.mark.parametrize(
    ("text", "match"),
    [("raptor,,cascade", "empty SPEC"), ("raptor,raptor", "named twice")],
)
def test_a_bad_list_is_refused(text, match):
    with pytest.raises(ValueError, match=match):
        split_specs(text)


def test_a_checkpoint_needs_a_raptor_spec():
    with pytest.raises(ValueError, match="--checkpoint applies to --policy raptor only"):
        load_policies("cascade", checkpoint=CHECKPOINT)


def test_two_objects_with_one_name_are_refused():
    from pd_hover import make_policy  # importable once a fixture puts examples/ on the path

    with pytest.raises(ValueError, match="share a label"):
        load_policies([make_policy(), make_policy()])
    assert isinstance(make_policy()[0], Policy)
