"""Child process of the l2f reference: RAPTOR in foundation-policy flying l2f, nothing else.

l2f parallelises with OpenMP, whose barriers degrade badly when XLA's thread pool competes for the
same cores, so the reference loop runs in a clean process that never starts a JAX backend. It
receives full l2f parameter documents, lets l2f sample the initial states, flies every environment
for the given number of 10 ms steps and records the first 18 observation entries (position error,
rotation matrix, velocity, body rates) after every step; the parent evaluates them.

Usage: ``python -m jaxfly.bench.l2f_raptor_worker IN.json OUT.npz`` with IN.json holding
``{"documents": [...], "seed": int, "steps": int}``.
"""

from __future__ import annotations

import json
import sys
import time

import foundation_policy  # the reference policy (NumPy; it never starts JAX)
import numpy as np

from jaxfly.dynamics.l2f_reference import L2F_BATCH_SIZES, L2FBatch

OBS_DIM_POLICY = 22  # l2f's observation: 18 state entries, then the action history, newest first
STATE_DIM = 18


def chunks(n: int) -> list[int]:
    """Splits ``n`` into l2f's compiled vector sizes (powers of two), largest first."""
    out = []
    while n > 0:
        size = max(s for s in L2F_BATCH_SIZES if s <= n)
        out.append(size)
        n -= size
    return out


def fly(documents: list[dict], seed: int, steps: int) -> dict[str, np.ndarray]:
    """Runs the reference loop; see the module docstring.

    Returns:
        ``position, quaternion, velocity, angular_velocity, rotor_state`` (initial states, (N, .)),
        ``observations`` (steps, N, 18) and ``wall_s`` (the closed loop only, setup excluded).
    """
    policy = foundation_policy.QuadrotorPolicy()
    initial, recorded, wall, offset = [], [], 0.0, 0
    for size in chunks(len(documents)):
        batch = L2FBatch(size, seed=seed + offset)
        batch.set_parameter_documents(documents[offset : offset + size])
        batch.sample_initial_states()
        initial.append(batch.get_states())
        trajectory = np.empty((steps, size, STATE_DIM), np.float32)
        start = time.perf_counter()
        policy.reset()
        obs = batch.observe()
        for step in range(steps):
            batch.step(np.asarray(policy.evaluate_step(obs[:, :OBS_DIM_POLICY])))
            obs = batch.observe()
            trajectory[step] = obs[:, :STATE_DIM]
        wall += time.perf_counter() - start
        recorded.append(trajectory)
        offset += size
    fields = ("position", "quaternion", "velocity", "angular_velocity", "rotor_state")
    out = {
        name: np.concatenate([np.asarray(getattr(s, name), np.float32) for s in initial])
        for name in fields
    }
    out["observations"] = np.concatenate(recorded, axis=1)
    out["wall_s"] = np.asarray(wall)
    return out


def main(argv: list[str]) -> int:
    """Reads IN.json, flies, writes OUT.npz."""
    with open(argv[0]) as f:
        job = json.load(f)
    np.savez(argv[1], **fly(job["documents"], int(job["seed"]), int(job["steps"])))
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
