"""The reference closed loop: RAPTOR in foundation-policy (NumPy) flying l2f (C++), vectorised.

Used by the fidelity test/script and by ``jaxfly bench sweep``. The l2f Python bindings compile
domain randomisation out, so the airframes are jaxfly's samples (drawn with l2f's own algorithm,
:func:`jaxfly.dynamics.sample_airframes`) written into l2f through its JSON parameter interface.
The initial states are sampled by l2f itself (``init_90_deg``) and read back, so jaxfly can start
from exactly the same states. l2f's bindings expose neither the disturbance force nor the action
history of a state, so the airframes must carry no disturbance, and the first previous action is
l2f's own (the initial motor state mapped to [-1, 1], which
:data:`jaxfly.policy.raptor.L2F_CONFIG` reproduces).

The loop itself runs in a clean child process (:mod:`jaxfly.bench.l2f_raptor_worker`) that
records the states; episode metrics are then computed here with jaxfly's crash predicates and
accumulation rules on the recorded states, so both sides are judged identically.
"""

from __future__ import annotations

import dataclasses
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

import jaxfly
from jaxfly.dynamics import Airframe, QuadState, index_airframe
from jaxfly.dynamics.l2f_json import airframe_to_l2f, l2f_template
from jaxfly.dynamics.termination import crashed
from jaxfly.policy.attitude import quaternion_from_matrix
from jaxfly.sim.scenarios import Scenario

L2F_RATE_HZ = 100


@dataclasses.dataclass
class ReferenceRun:
    """Result of :func:`run_reference`.

    Attributes:
        initial_states: The states l2f sampled (host NumPy float32 QuadState, leading axis N).
        episodes: Episode metrics, each (N,), with jaxfly's semantics (NaN errors when crashed).
        wall_s: Time of the closed loop (policy + simulation), setup and evaluation excluded [s].
    """

    initial_states: QuadState
    episodes: dict[str, np.ndarray]
    wall_s: float


def _states_from_observation(obs: jax.Array) -> QuadState:
    """QuadStates (batched) rebuilt from l2f's first 18 observation entries (target at origin)."""
    zeros = jnp.zeros((obs.shape[0], 3), obs.dtype)
    return QuadState(
        position=obs[:, 0:3],
        quaternion=jax.vmap(quaternion_from_matrix)(obs[:, 3:12].reshape(-1, 3, 3)),
        velocity=obs[:, 12:15],
        angular_velocity=obs[:, 15:18],
        rotor_state=jnp.zeros((obs.shape[0], 4), obs.dtype),
        disturbance_force=zeros,
        disturbance_torque=zeros,
    )


def _fly(documents: list[dict], seed: int, steps: int) -> dict[str, np.ndarray]:
    """Runs the worker in a child process and loads what it recorded."""
    root = str(Path(jaxfly.__file__).resolve().parents[1])
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([root, os.environ.get("PYTHONPATH", "")]))
    with tempfile.TemporaryDirectory() as tmp:
        job, out = Path(tmp) / "job.json", Path(tmp) / "out.npz"
        job.write_text(json.dumps({"documents": documents, "seed": seed, "steps": steps}))
        cmd = [sys.executable, "-m", "jaxfly.bench.l2f_raptor_worker", str(job), str(out)]
        result = subprocess.run(cmd, capture_output=True, text=True, env=env, check=False)
        if result.returncode != 0:
            raise RuntimeError(f"the l2f reference failed:\n{result.stderr[-3000:]}")
        with np.load(out) as data:
            return {k: np.asarray(data[k]) for k in data.files}


def run_reference(airframes: Airframe, scenario: Scenario, seed: int = 0) -> ReferenceRun:
    """Flies ``airframes`` (host NumPy batch) from l2f-sampled states with foundation-policy.

    Args:
        airframes: Batched airframes without disturbance (see the module docstring).
        scenario: Must start from random states around the origin and hold it (``recover``).
        seed: l2f RNG seed (environment ``i`` of a chunk starting at ``k`` uses ``seed + k + i``).

    Raises:
        ValueError: For another kind of scenario, or airframes with a disturbance force.
        RuntimeError: If the reference process fails (its stderr is included).
    """
    ref0 = scenario.reference(jnp.zeros(()))
    if np.any(np.asarray(ref0.position) != 0) or scenario.initial is None:
        raise ValueError("the l2f reference only flies 'recover'-type scenarios (hold the origin)")
    if np.any(np.asarray(airframes.disturbance_force_std) != 0):
        raise ValueError(
            "l2f's bindings cannot set the disturbance state: use "
            "disturbance_force_std = 0 (jaxfly.bench.fidelity.fidelity_airframes)"
        )
    template = l2f_template()
    n = int(np.shape(airframes.mass)[0])
    documents = [airframe_to_l2f(index_airframe(airframes, i), template) for i in range(n)]
    data = _fly(documents, seed, scenario.n_steps(L2F_RATE_HZ))
    zeros = np.zeros((n, 3), np.float32)
    initial = QuadState(
        position=data["position"],
        quaternion=data["quaternion"],
        velocity=data["velocity"],
        angular_velocity=data["angular_velocity"],
        rotor_state=data["rotor_state"],
        disturbance_force=zeros,
        disturbance_torque=zeros,
    )
    return ReferenceRun(
        initial_states=initial,
        episodes=evaluate(data["observations"], scenario),
        wall_s=float(data["wall_s"]),
    )


def evaluate(observations: np.ndarray, scenario: Scenario) -> dict[str, np.ndarray]:
    """Episode metrics of recorded l2f states (steps, N, 18), with jaxfly's rules.

    Mirrors :mod:`jaxfly.sim.rollout`: sticky crash flag from the scenario's predicates (a NaN
    state is a crash), errors accumulated only while not crashed, NaN errors for crashed episodes.
    """
    judge = jax.jit(
        lambda obs: jax.vmap(lambda s: crashed(s, scenario.limits))(_states_from_observation(obs))
    )
    steps, n, _ = observations.shape
    dt = 1.0 / L2F_RATE_HZ
    is_crashed, nonfinite = np.zeros(n, bool), np.zeros(n, bool)
    crash_step = np.full(n, -1)
    error_sum, error_count, max_error = np.zeros(n), np.zeros(n, int), np.zeros(n)
    for step in range(1, steps + 1):
        obs = observations[step - 1]
        bad = np.asarray(judge(obs))
        newly = bad & ~is_crashed
        is_crashed |= bad
        nonfinite |= newly & ~np.all(np.isfinite(obs), axis=1)
        crash_step = np.where(newly, step, crash_step)
        error = np.linalg.norm(obs[:, 0:3].astype(np.float64), axis=1)
        counted = ~is_crashed & (step * dt >= scenario.track_from_s - 0.5 * dt)
        error_sum += np.where(counted, error, 0.0)
        error_count += counted
        max_error = np.where(is_crashed, max_error, np.maximum(max_error, np.nan_to_num(error)))
    final = np.linalg.norm(observations[-1][:, 0:3].astype(np.float64), axis=1)
    return {
        "crashed": is_crashed,
        "nonfinite": nonfinite,
        "crash_time_s": np.where(is_crashed, crash_step * dt, np.nan),
        "final_error_m": np.where(is_crashed, np.nan, final),
        "track_error_m": np.where(is_crashed, np.nan, error_sum / np.maximum(error_count, 1)),
        "max_error_m": max_error,
    }


__all__ = ["ReferenceRun", "evaluate", "run_reference"]
