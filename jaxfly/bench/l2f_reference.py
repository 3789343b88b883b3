"""The reference closed loop: RAPTOR in foundation-policy (NumPy) flying l2f (C++), vectorised.

Used by the fidelity test/script and by ``jaxfly bench sweep``. The l2f Python bindings compile
domain randomisation out, so the airframes are jaxfly's samples (drawn with l2f's own algorithm,
:func:`jaxfly.dynamics.sample_airframes`) written into l2f through its JSON parameter interface
(:class:`jaxfly.dynamics.l2f_reference.L2FBatch`). The initial states are sampled by l2f itself
(``init_90_deg``) and read back, so jaxfly can start from exactly the same states. l2f's bindings
expose neither the disturbance force nor the action history of a state, so the airframes should
carry no disturbance, and the first previous action is l2f's own (the initial motor state mapped
to [-1, 1], which :data:`jaxfly.policy.raptor.L2F_CONFIG` reproduces).

Episode metrics use jaxfly's crash predicates and accumulation rules on states rebuilt from l2f's
observation (position, rotation, velocity, body rates), so both sides are judged identically.
"""

from __future__ import annotations

import dataclasses
import time
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from jaxfly.dynamics import Airframe, QuadState
from jaxfly.dynamics.l2f_reference import L2F_BATCH_SIZES, L2FBatch
from jaxfly.dynamics.termination import crashed
from jaxfly.policy.attitude import quaternion_from_matrix
from jaxfly.sim.scenarios import Scenario

OBS_DIM_POLICY = 22  # l2f's observation: 18 state entries, then the action history, newest first
L2F_RATE_HZ = 100


def _import_foundation_policy() -> Any:
    try:
        import foundation_policy
    except ImportError as err:
        raise ImportError(
            f"the reference policy needs the package foundation-policy ({err}); "
            "install it with `pip install foundation-policy`"
        ) from err
    return foundation_policy


def _chunks(n: int) -> list[int]:
    """Splits ``n`` into l2f's compiled vector sizes (powers of two), largest first."""
    out = []
    while n > 0:
        size = max(s for s in L2F_BATCH_SIZES if s <= n)
        out.append(size)
        n -= size
    return out


def _states_from_observation(obs: np.ndarray) -> QuadState:
    """QuadStates (batched) rebuilt from l2f observations (target at the origin, yaw 0)."""
    obs = jnp.asarray(obs[:, :18])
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


@dataclasses.dataclass
class ReferenceRun:
    """Result of :func:`run_reference`.

    Attributes:
        initial_states: The states l2f sampled (host NumPy float32 QuadState, leading axis N).
        episodes: Episode metrics, each (N,), with jaxfly's semantics (NaN errors when crashed).
        wall_s: Time of the closed loop (policy + simulation + metrics), setup excluded [s].
    """

    initial_states: QuadState
    episodes: dict[str, np.ndarray]
    wall_s: float


def run_reference(
    airframes: Airframe, scenario: Scenario, seed: int = 0, metrics: bool = True
) -> ReferenceRun:
    """Flies ``airframes`` (host NumPy batch) from l2f-sampled states with foundation-policy.

    Args:
        airframes: Batched airframes (their disturbance std should be 0, see the module doc).
        scenario: Must hold the origin (l2f's target); its limits and success rule are used.
        seed: l2f RNG seed (environment ``i`` of a chunk starting at ``k`` uses ``seed + k + i``).
        metrics: Evaluate crash predicates and errors every step (off: only the initial states).

    Raises:
        ValueError: If the scenario does not start from random states around the origin.
    """
    ref0 = scenario.reference(jnp.zeros(()))
    if np.any(np.asarray(ref0.position) != 0) or scenario.initial is None:
        raise ValueError("the l2f reference only flies 'recover'-type scenarios (hold the origin)")
    foundation_policy = _import_foundation_policy()
    n = int(np.shape(airframes.mass)[0])
    n_steps = scenario.n_steps(L2F_RATE_HZ) if metrics else 0
    # One compiled call per step: rebuild the states from the observation and judge them.
    judge = jax.jit(lambda obs: jax.vmap(lambda s: crashed(s, scenario.limits))(
        _states_from_observation(obs)))
    policy = foundation_policy.QuadrotorPolicy()

    initial, episodes, wall, offset = [], [], 0.0, 0
    for size in _chunks(n):
        chunk = jax.tree_util.tree_map(lambda x, o=offset, s=size: np.asarray(x)[o:o + s],
                                       airframes)
        batch = L2FBatch(size, seed=seed + offset)
        batch.set_airframes(chunk)
        batch.sample_initial_states()
        initial.append(jax.tree_util.tree_map(lambda x: np.asarray(x, np.float32),
                                              batch.get_states()))
        t0 = time.perf_counter()
        policy.reset()
        acc = _Accumulator(size, scenario, judge)
        obs = batch.observe()
        for step in range(n_steps):
            batch.step(np.asarray(policy.evaluate_step(obs[:, :OBS_DIM_POLICY])))
            obs = batch.observe()
            acc.update(obs, step + 1)
        wall += time.perf_counter() - t0
        episodes.append(acc.finish(obs))
        offset += size
    merged = {k: np.concatenate([e[k] for e in episodes]) for k in episodes[0]}
    initial_states = jax.tree_util.tree_map(lambda *x: np.concatenate(x), *initial)
    return ReferenceRun(initial_states=initial_states, episodes=merged, wall_s=wall)


class _Accumulator:
    """jaxfly's episode bookkeeping (:mod:`jaxfly.sim.rollout`) on l2f observations."""

    def __init__(self, n: int, scenario: Scenario, judge: Any) -> None:
        self.scenario, self.judge = scenario, judge
        self.crashed = np.zeros(n, bool)
        self.nonfinite = np.zeros(n, bool)
        self.crash_step = np.full(n, -1)
        self.error_sum = np.zeros(n)
        self.error_count = np.zeros(n, int)
        self.max_error = np.zeros(n)

    def update(self, obs: np.ndarray, step: int) -> None:
        """Books the state after ``step`` steps."""
        bad = np.asarray(self.judge(obs))
        newly = bad & ~self.crashed
        self.crashed |= bad
        self.nonfinite |= newly & ~np.all(np.isfinite(obs[:, :18]), axis=1)
        self.crash_step = np.where(newly, step, self.crash_step)
        error = np.linalg.norm(obs[:, 0:3].astype(np.float64), axis=1)
        dt = 1.0 / L2F_RATE_HZ
        counted = ~self.crashed & (step * dt >= self.scenario.track_from_s - 0.5 * dt)
        self.error_sum += np.where(counted, error, 0.0)
        self.error_count += counted
        self.max_error = np.where(self.crashed, self.max_error,
                                  np.maximum(self.max_error, np.nan_to_num(error)))

    def finish(self, obs: np.ndarray) -> dict[str, np.ndarray]:
        """Episode metrics from the final observation."""
        final = np.linalg.norm(obs[:, 0:3].astype(np.float64), axis=1)
        track = self.error_sum / np.maximum(self.error_count, 1)
        return {
            "crashed": self.crashed.copy(),
            "nonfinite": self.nonfinite.copy(),
            "crash_time_s": np.where(self.crashed, self.crash_step / L2F_RATE_HZ, np.nan),
            "final_error_m": np.where(self.crashed, np.nan, final),
            "track_error_m": np.where(self.crashed, np.nan, track),
            "max_error_m": self.max_error,
        }
