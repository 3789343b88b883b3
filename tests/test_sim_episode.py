"""The single-episode VLN runner: the lab's trash bin reached through the onboard modules.

A perfect oracle (every answer the referent's true cell) isolates the flight; the paper's oracle
rates fly through ``jaxfly fly``; a real HTTP VLM server (the loopback replay server) answers the
openai backend with the cell the referent is in; an absent referent ends as a safe no-commit.
"""

from __future__ import annotations

import json

import jax
import numpy as np
import pytest

from jaxfly.cli import main
from jaxfly.grounding.backends import make_backend
from jaxfly.grounding.grid import GRID_MODES, cell_names
from jaxfly.grounding.oracle import OracleParams, true_cell
from jaxfly.grounding.replay_server import ReplayServer, ScriptedReply
from jaxfly.sim.episode import EpisodeConfig, run_episode
from jaxfly.world import camera, layouts, rendering
from jaxfly.world.scene import class_mask

SUCCESS_RADIUS_M = 0.20
PERFECT = OracleParams(p_not_visible_present=0.0, p_modal_region=1.0)


def test_a_lab_episode_reaches_the_trash_bin_with_a_perfect_oracle():
    out = run_episode(
        EpisodeConfig(seed=0, duration_s=20.0), backend=make_backend("oracle", params=PERFECT)
    )
    m = out["metrics"]
    assert m["success"] and m["failure"] is None
    assert m["goal_error_m"] < SUCCESS_RADIUS_M and not m["collision"]
    # The episode ends once the vehicle has held above the bin for 1 s, which at the indoor 1 m/s
    # can come before the plan's last metres are flown: no verdict, or done, never a failure.
    assert m["goals_published"] >= 1
    assert set(m["planner_reports"]) <= {"planner_done"}
    assert 0.0 < m["tracking_error_mean_m"] < 0.5
    kinds = {r["kind"] for r in out["records"]}
    assert kinds == {"supervisor", "grounding"}


def test_jaxfly_fly_writes_the_episode_and_its_figures(tmp_path, capsys):
    assert main(["fly", "--seed", "1", "--duration", "20", "--out", str(tmp_path)]) == 0
    record = json.loads((tmp_path / "episode.json").read_text())
    for key in ("success", "goal_error_m", "tracking_error_mean_m", "tracking_error_p90_m",
                "goals_published", "collision", "failure", "records"):  # fmt: skip
        assert key in record
    assert record["success"] is True and record["failure"] is None
    assert (tmp_path / "trajectory.png").stat().st_size > 10_000
    assert (tmp_path / "frame.png").stat().st_size > 10_000


def test_an_absent_referent_ends_as_a_safe_no_commit():
    cfg = EpisodeConfig(seed=0, duration_s=8.0, absent=("trash bin",))
    m = run_episode(cfg, backend=make_backend("oracle", params=PERFECT))["metrics"]
    assert m["goals_published"] == 0 and not m["collision"]
    assert m["failure"] == "no_commit_never_visible"
    assert np.hypot(*m["final_position"][:2]) < SUCCESS_RADIUS_M  # held at the take-off point


def _true_region(seed: int) -> str:
    """The cell the bin is in from the take-off hover, as its 3x3 name."""
    layout = layouts.generate("lab", jax.random.split(jax.random.key(seed))[0])
    intr = camera.D435I_COLOUR_640X480.scaled(0.25)
    pose = camera.mounted_pose(
        np.array([0.0, 0.0, 1.2]), np.array([1.0, 0, 0, 0]), camera.VLN_MOUNT
    )
    _, instance, _ = rendering.render_numpy(layout.scene, pose, intr)
    cell, present = true_cell(
        np.asarray(class_mask(layout.scene, instance, "trash bin")), GRID_MODES["3x3"]
    )
    assert bool(present)
    return cell_names(GRID_MODES["3x3"])[int(cell)]


def test_the_runner_flies_on_a_real_vlm_server_over_http():
    region = _true_region(0)
    reply = ScriptedReply(content=json.dumps({"region": region, "confidence": 0.9}))
    with ReplayServer([reply], cycle=True) as server:
        backend = make_backend("openai", url=server.openai_url, timeout_s=5.0)
        out = run_episode(
            EpisodeConfig(seed=0, grounder="openai", duration_s=20.0), backend=backend
        )
        assert len(server.requests) == out["metrics"]["queries"] >= 3
    m = out["metrics"]
    assert m["goals_published"] >= 1 and not m["collision"]
    assert m["last_goal_referent_distance_m"] < 0.5  # the committed goal is the bin's


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"instruction": "go to the sofa"}, "choose from trash bin, chair, fire extinguisher"),
        ({"scene": "kitchen"}, "choose from lab, lab_clutter, forest"),
        ({"grounder": "gpt"}, "choose from"),
        ({"absent": ("sofa",)}, "absent takes referents"),
    ],
)
def test_bad_episode_settings_list_the_choices(kwargs, match):
    with pytest.raises(ValueError, match=match):
        EpisodeConfig(**kwargs)
