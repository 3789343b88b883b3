"""The closed-loop fault campaign: batched VLN episodes, each flying one injected fault.

``jaxfly bench faults --fuzz --campaigns closed_loop --episodes 10000`` flies lab episodes through
:func:`jaxfly.sim.vln.run_vln` with ``VlnConfig(faults=FaultConfig())``
(:mod:`jaxfly.sim.vln_faults`): the fault kinds in turn, seeded onsets and sizes, in batches of
one shape (one compiled program). Findings: a published goal that fails the independent check
(an unsafe commit), and any collision (the report says whether it came after a commit). The
report counts the episodes by fault and outcome (success, hold, land, no_commit, timeout,
collision), and the landings that touched down on an object's top rather than on the floor.
"""

from __future__ import annotations

from typing import Any

import jax

from jaxfly.bench.common import campaign_result
from jaxfly.sim import vln, vln_failsafe, vln_faults

SAFE_ENDS = ("success", "hold", "land", "no_commit")
OUTCOMES = vln_failsafe.OUTCOMES


def _batches(episodes: int, batch: int) -> list[tuple[int, int]]:
    """``(first seed, size)`` of each batch; the last one is padded to the same size."""
    return [(first, min(batch, episodes - first)) for first in range(0, episodes, batch)]


def campaign(
    episodes: int, seed: int, batch: int, duration_s: float, kinds: tuple[str, ...]
) -> dict[str, Any]:
    """Flies ``episodes`` faulted episodes; the campaign's report (see the module docstring).

    Raises:
        ValueError: For ``episodes`` or ``batch`` < 1, or an unknown fault kind.
    """
    if episodes < 1 or batch < 1:
        raise ValueError(f"episodes and batch must be >= 1, got {episodes} and {batch}")
    cfg = vln.VlnConfig(duration_s=duration_s, faults=vln_faults.FaultConfig())
    size = min(batch, episodes)
    counts = {k: dict.fromkeys(vln_failsafe.OUTCOMES, 0) for k in kinds}
    findings: list[str] = []
    totals = {
        "unsafe_commits": 0,
        "collisions": 0,
        "collisions_after_commit": 0,
        "landings_on_objects": 0,
    }
    compile_s = run_s = 0.0
    for first, n in _batches(episodes, size):
        seeds = [seed * 1_000_003 + first + i for i in range(size)]
        key = jax.random.fold_in(jax.random.key(seed), first)
        faults = vln_faults.sample_faults(key, size, kinds, duration_s)
        out = vln.run_vln(cfg, vln.make_episodes(seeds, faults=faults))
        compile_s, run_s = compile_s + out["compile_s"], run_s + out["run_s"]
        for i in range(n):  # the padding of the last batch is not counted
            fault = vln_faults.FaultKind(int(out["fault"][i])).name.lower()
            ending = vln_failsafe.OUTCOMES[int(out["outcome"][i])]
            counts[fault][ending] += 1
            unsafe = int(out["unsafe_commits"][i])
            collided = bool(out["collision"][i])
            after = bool(out["collision_after_commit"][i])
            totals["unsafe_commits"] += unsafe
            totals["collisions"] += int(collided)
            totals["collisions_after_commit"] += int(after)
            totals["landings_on_objects"] += int(out["landed_on_object"][i])
            if unsafe or collided:
                what = f"{unsafe} unsafe commits" if unsafe else "a collision"
                when = " after a commit" if after else ""
                findings.append(f"seed {seeds[i]}: {fault}: {what}{when} (ended {ending})")
    unsafe_ends = sum(v for c in counts.values() for o, v in c.items() if o not in SAFE_ENDS)
    return campaign_result(
        episodes,
        findings,
        duration_s=duration_s,
        batch=size,
        by_fault=counts,
        **totals,
        ends_outside_safe=unsafe_ends,
        compile_s=compile_s,
        run_s=run_s,
        episodes_per_s=episodes / run_s if run_s > 0 else None,
    )


def outcome_table(result: dict[str, Any]) -> list[dict[str, Any]]:
    """One row per fault kind: its episodes by outcome."""
    return [{"fault": k, **v, "episodes": sum(v.values())} for k, v in result["by_fault"].items()]
