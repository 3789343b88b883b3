"""The batched VLN runner: one jitted program over a batch, against the single-episode runner.

One batch of three short lab episodes (one program, compiled once): seed 0 with a perfect
oracle, seed 0 with the trash bin left out, and seed 1.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxfly.grounding.backends import make_backend
from jaxfly.grounding.oracle import OracleParams
from jaxfly.planner.replan import fsm_apply, fsm_decide
from jaxfly.sim import vln
from jaxfly.sim.episode import EpisodeConfig, run_episode
from jaxfly.sim.vln_program import VlnProgram

PERFECT = OracleParams(p_not_visible_present=0.0, p_modal_region=1.0)
CFG = vln.VlnConfig(duration_s=10.0, plan_lanes=8, log_queries=2)  # no lane waits for a plan
SEEDS, ABSENT = [0, 0, 1], [(), ("trash bin",), ()]


PROGRESS: list[tuple[int, int]] = []


@pytest.fixture(scope="module")
def batch() -> dict:
    episodes = vln.make_episodes(SEEDS, absent=ABSENT)
    return vln.run_vln(CFG, episodes, PERFECT, progress=lambda *a: PROGRESS.append(a))


def test_a_lab_episode_reaches_the_bin_as_the_single_episode_runner_does(batch):
    row = vln.records(batch)[0]
    assert row["success"] and not row["collision"], row
    assert row["goal_error_m"] < 0.2 and row["failure"] is None
    assert row["plans"] >= 1 and row["time_to_goal_s"] is not None
    single = run_episode(
        EpisodeConfig(seed=0, duration_s=CFG.duration_s),
        backend=make_backend("oracle", params=PERFECT),
    )["metrics"]
    assert (row["success"], row["goals_published"]) == (
        single["success"],
        single["goals_published"],
    )


def test_an_absent_referent_ends_as_a_safe_no_commit(batch):
    row = vln.records(batch)[1]
    assert not row["success"] and not row["collision"]
    assert row["goals_published"] == 0 and row["plans"] == 0
    assert row["referent_visible_queries"] == 0
    assert row["failure"] == "no_commit_never_visible"
    assert row["flight_time_s"] == pytest.approx(CFG.duration_s)


def test_the_batch_equals_its_episodes_flown_one_by_one(batch):
    # An episode alone: a batch of copies of it (the same program), against its row of the batch.
    for i in (2,):
        alone = vln.run_vln(CFG, vln.make_episodes([SEEDS[i]] * 3, absent=[ABSENT[i]] * 3), PERFECT)
        for name, value in batch.items():
            if name in ("periods", "ended", "compile_s", "run_s", "programs_loaded", "frames"):
                continue
            np.testing.assert_allclose(
                np.asarray(alone[name][0], float), np.asarray(value[i], float), atol=1e-5,
                err_msg=name,
            )  # fmt: skip


def test_progress_segments_cover_the_run_and_a_second_call_compiles_nothing(batch):
    total = CFG.periods
    done = [k for k, n in PROGRESS if n == total]
    assert done == sorted(done) and done[-1] == int(batch["periods"]) <= total
    assert batch["compile_s"] > 0 and batch["run_s"] > 0
    again = vln.run_vln(CFG, vln.make_episodes(SEEDS, absent=ABSENT), PERFECT)
    assert again["compile_s"] == 0.0
    np.testing.assert_array_equal(again["goal_error_m"], batch["goal_error_m"])


def test_the_frame_log_holds_the_first_grounding_frames(batch):
    f = batch["frames"]
    n, slots, h, w = f["depth"].shape
    assert (n, slots) == (3, 2) and f["instance"].shape == (n, slots, h, w)
    assert f["logged"].all()  # queries at 0 s and 2 s, before any episode ended
    referent = f["referent"]
    bin_pixels = (f["instance"] == referent[:, None, None, None]).sum(axis=(2, 3))
    assert (bin_pixels[[0, 2]] > 20).all()  # the bin in view from take-off
    assert referent[1] == -1 and (f["depth"][f["depth"] > 0] < 10).all()
    assert f["pose"].position.shape == (n, slots, 3)


def test_configs_that_differ_only_in_the_timeout_share_their_programs():
    # The host ends the run at the timeout, so the loop's program (and its entry in the compile
    # cache) is the same for every duration; the trace's arrays are sized by it and do differ.
    # jaxfly.sim.vln_compile keys the kept programs on it: start and finish do not depend on
    # the duration either.
    def texts(cfg: vln.VlnConfig) -> tuple[str, str, str]:
        program, episodes = VlnProgram(cfg), vln.make_episodes([0, 1])
        spec, state = jax.eval_shape(program._start, episodes)
        k_end = jax.ShapeDtypeStruct((), jnp.int32)
        loop = jax.jit(program._advance).lower(vln._normalised(None), spec, state, k_end)
        start, finish = jax.jit(program._start).lower(episodes), jax.jit(program._finish)
        return loop.as_text(), start.as_text(), finish.lower(spec, state).as_text()

    short, long = (vln.VlnConfig(duration_s=d, plan_lanes=2) for d in (4.0, 30.0))
    assert short.periods != long.periods
    assert texts(short) == texts(long)


def test_the_fsm_halves_are_importable_for_other_batched_callers():
    assert callable(fsm_decide) and callable(fsm_apply)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"latency_periods": 10}, "latency_periods"),
        ({"camera_hz": 7.0}, "camera_hz"),
        ({"scene": "moon"}, "unknown scene"),
        ({"plan_lanes": 0}, "plan_lanes"),
        ({"log_queries": -1}, "log_queries"),
    ],
)
def test_bad_batch_settings_say_what_to_change(kwargs, match):
    with pytest.raises(ValueError, match=match):
        vln.VlnConfig(**kwargs)


def test_episodes_need_a_referent_and_known_absentees():
    with pytest.raises(ValueError, match="must name one referent"):
        vln.make_episodes([0], instructions="go somewhere")
    with pytest.raises(ValueError, match="absent"):
        vln.make_episodes([0], absent=("piano",))
