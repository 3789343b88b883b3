"""Full traces of chosen episodes of a VLN batch, and the profiled flight that eval flies once.

One batch of three short lab episodes with a perfect oracle (one program, compiled once),
episodes 0 and 2 traced. The traces are checked against the batch's own per-episode metrics
(final position, goals published, queries, least clearance), and the profiled flight
(:func:`jaxfly.sim.vln_profile.profiled_run`, one blocking call per period) against
:func:`jaxfly.sim.vln.run_vln` flying the same program in segments.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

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
        if name in ("compile_s", "run_s"):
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
