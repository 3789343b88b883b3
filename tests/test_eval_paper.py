"""``jaxfly eval paper`` end to end: the files, their columns, and the tables' own logic.

One run of the command (Tables I-IV, two flights per referent, short flights) flies the lab
and replay sets in one compiled batch, and draws the figures from the traces that batch kept.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from jaxfly.cli import main
from jaxfly.eval import tables
from jaxfly.eval.flights import EvalConfig, FlightSet
from jaxfly.sim.episode_metrics import FAILURES
from jaxfly.world.scene import REFERENTS

ARGS = ["--tables", "I,II,III,IV", "--episodes", "2", "--duration", "8", "--no-stages"]


@pytest.fixture(scope="module")
def out(tmp_path_factory):
    folder = tmp_path_factory.mktemp("eval")
    assert main(["eval", "paper", *ARGS, "--out", str(folder)]) == 0
    return folder


def test_the_command_writes_tables_and_figures(out):
    report = json.loads((out / "tables.json").read_text())
    md = (out / "tables.md").read_text()
    for title in ("Table I", "Table II", "Table III", "Table IV", "Failure attribution"):
        assert title in md
    assert "Table V" not in md  # not asked for
    assert len(report["figures"]) == 2 * len(REFERENTS)
    for path in report["figures"]:
        assert (out / path.split("/")[-1]).stat().st_size > 1000


def test_table_i_has_a_row_per_referent_with_the_columns(out):
    t = json.loads((out / "tables.json").read_text())["table_I"]
    assert [r["referent"] for r in t["rows"]] == list(REFERENTS)
    for r in [*t["rows"], t["overall"]]:
        assert {
            "referent",
            "success_rate",
            "success_ci95",
            "goal_error_cm",
            "tracking_error_cm",
        } <= set(r)
        lo, hi = r["success_ci95"]
        assert 0.0 <= lo <= r["success_rate"] <= hi <= 1.0
        assert r["paper"]["success_rate"] > 0
    assert t["overall"]["flights"] == 2 * len(REFERENTS)


def test_every_flight_is_in_the_report_and_waiting_lanes_still_fly(out):
    flights = json.loads((out / "tables.json").read_text())["flights"]
    assert len(flights["lab"]) == 2 * len(REFERENTS) and len(flights["replay"]) == 2
    rows = flights["lab"] + flights["replay"]
    # Eight lanes plan at most two at a time (plan_lanes: a quarter), and the queries are in
    # step: some lanes wait for a plan, and they fly it once planned.
    assert any(r["plans_deferred_ticks"] > 0 and r["plans"] > 0 for r in rows)
    assert all(r["failure"] in FAILURES for r in rows if not r["success"])


def test_replay_tables_use_the_logged_frames(out):
    report = json.loads((out / "tables.json").read_text())
    iii, iv = report["table_III"], report["table_IV"]
    assert [r["grid"] for r in iii["rows"]] == ["1x1", "3x3", "5x5", "pixel"]
    assert iii["frames_with_referent"] > 0
    for r, low in zip(iii["rows"], iii["rows_low_texture"], strict=True):
        assert 0.0 <= r["valid_goal_rate"] <= r["depth_valid_rate"] <= 1.0
        # The same selections on fewer valid pixels: never more valid readouts.
        assert low["grid"] == r["grid"] and low["depth_valid_rate"] <= r["depth_valid_rate"]
    rows = {r["referent"]: r for r in iv["rows"]}
    assert rows["fire extinguisher"]["in_view_rate"] == 0.0  # absent from the replay layouts
    assert rows["fire extinguisher"]["true_region"] is None
    assert rows["trash bin"]["in_view_rate"] > 0.5
    assert report["table_II"]["modelled_total_s"] == pytest.approx(0.8)


def _row(success: bool, failure: str | None, published: int, tracking: float | None) -> dict:
    return {
        "success": success, "failure": failure, "goals_published": published,
        "collision": failure == "collision", "goal_error_m": 0.1 if success else 0.5,
        "tracking_error_mean_m": tracking, "tracking_error_p90_m": tracking,
    }  # fmt: skip


def test_table_v_counts_executed_runs_no_commits_and_collisions():
    rows = [
        _row(True, None, 1, 0.1),
        _row(False, "no_commit_invalid_depth", 0, None),
        _row(False, "collision", 1, 0.3),
        _row(False, "tracking_outside_radius", 2, 0.2),
    ]
    clutter = FlightSet("clutter", "lab_clutter", ["trash bin"] * 4, [0, 1, 2, 3], rows)
    t = tables.table_v(clutter)
    assert (t["executed"], t["safe_no_commits"], t["collisions"]) == (3, 1, 1)
    assert t["collisions_after_commit"] == 1 and t["successes"] == 1
    assert t["mean"]["tracking_mean_cm"] == pytest.approx(20.0)
    f = tables.failure_attribution({"clutter": clutter})["clutter"]
    assert f["successes"] == 1 and set(f["labels"]) == set(FAILURES)
    assert sum(v["count"] for v in f["labels"].values()) == 3
    assert f["labels"]["collision"]["share"] == pytest.approx(0.25)


def test_the_wilson_interval_of_table_i():
    lab = FlightSet(
        "lab", "lab", ["chair"] * 5, list(range(5)), [_row(i < 4, None, 1, 0.2) for i in range(5)]
    )
    row = tables.table_i(lab)["rows"][0]
    # 4 of 5: the Wilson 95 % interval is (0.376, 0.964).
    np.testing.assert_allclose(row["success_ci95"], [0.3755, 0.9638], atol=1e-3)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [({"tables": ("VI",)}, "choose from"), ({"episodes": 0}, "episodes"), ({"airframe": "x"}, "x")],
)
def test_bad_settings_say_what_to_change(kwargs, match):
    with pytest.raises((ValueError, KeyError), match=match):
        EvalConfig(**kwargs)


def test_a_real_grounder_needs_a_url(tmp_path, capsys):
    code = main(["eval", "paper", "--tables", "II", "--grounder", "openai", "--out", str(tmp_path)])
    assert code == 2 and "--url" in capsys.readouterr().err
