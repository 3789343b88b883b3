"""Fidelity of jaxfly's RAPTOR closed loop against foundation-policy + l2f on the same problems.

Same airframes (jaxfly's l2f-algorithm samples for the seed, disturbances off because l2f's
bindings cannot set the force per episode), same initial states (sampled by l2f, read back), same
observation (l2f's: no PX4 clipping), same crash predicates and success rule (``recover``).
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from jaxfly.bench.l2f_reference import run_reference
from jaxfly.dynamics import Airframe, sample_airframes
from jaxfly.dynamics.backends import get_backend
from jaxfly.policy.registry import get_policy
from jaxfly.sim.metrics import success_mask, summarize
from jaxfly.sim.scenarios import get_scenario
from jaxfly.sim.sweep import run_episodes


def fidelity_airframes(n: int, seed: int) -> Airframe:
    """The sweep's airframes for ``seed`` (host NumPy) with the disturbance disabled."""
    key_airframes, _ = jax.random.split(jax.random.key(seed))
    airframes = sample_airframes(key_airframes, n)
    airframes = airframes.replace(disturbance_force_std=jnp.zeros_like(airframes.mass))
    return jax.tree_util.tree_map(np.asarray, airframes)


def compare(
    n: int, seed: int = 0, checkpoint: str | None = None, devices: str = "1"
) -> dict[str, Any]:
    """Runs both loops on ``n`` airframes and compares their outcomes.

    Returns:
        A JSON-ready dict: success and crash rates of both, their difference in percentage points,
        the per-episode outcome agreement, error statistics and wall times.
    """
    scenario = get_scenario("recover")
    airframes = fidelity_airframes(n, seed)
    reference = run_reference(airframes, scenario, seed)
    policy, shared = get_policy("raptor", checkpoint=checkpoint, observation="l2f")
    states = jax.tree_util.tree_map(lambda x: x[:, None], reference.initial_states)
    run = run_episodes(
        policy, shared, get_backend("analytic"), scenario, airframes, states, devices=devices
    )
    ours = {k: v[:, 0] for k, v in run.episodes.items()}
    s_ours, s_ref = summarize(ours, scenario), summarize(reference.episodes, scenario)
    ok_ours, ok_ref = success_mask(ours, scenario), success_mask(reference.episodes, scenario)
    both = ok_ours & ok_ref
    diff = np.abs(ours["final_error_m"][both] - reference.episodes["final_error_m"][both])
    return {
        "airframes": n,
        "seed": seed,
        "success_rate_jaxfly": s_ours["success_rate"],
        "success_rate_l2f": s_ref["success_rate"],
        "success_rate_difference_pp": 100.0 * abs(s_ours["success_rate"] - s_ref["success_rate"]),
        "crash_rate_jaxfly": s_ours["crash_rate"],
        "crash_rate_l2f": s_ref["crash_rate"],
        "outcome_agreement": float(np.mean(ok_ours == ok_ref)),
        "pos_err_median_m_jaxfly": s_ours["pos_err_median_m"],
        "pos_err_median_m_l2f": s_ref["pos_err_median_m"],
        "final_error_abs_diff_median_m": float(np.median(diff)) if diff.size else None,
        "final_error_abs_diff_max_m": float(np.max(diff)) if diff.size else None,
        "wall_s_jaxfly": run.wall_s,
        "compile_s_jaxfly": run.compile_s,
        "wall_s_l2f": reference.wall_s,
        "device": str(jax.devices()[0]),
    }


__all__ = ["compare", "fidelity_airframes"]
