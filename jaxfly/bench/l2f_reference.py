"""The reference closed loop: RAPTOR in foundation-policy (NumPy) flying l2f (C++), vectorised.

Used by the fidelity test/script and by ``jaxfly bench sweep``. The l2f Python bindings compile
domain randomisation out, so the airframes are jaxfly's samples (drawn with l2f's own algorithm,
:func:`jaxfly.dynamics.sample_airframes`) written into l2f through its JSON parameter interface.
The initial states are sampled by l2f itself (``init_90_deg``) and read back, so jaxfly can start
from exactly the same states. l2f's bindings expose neither the disturbance force nor the action
history of a state, so disturbances are disabled here (std 0) and the first previous action is
l2f's own (the initial motor state mapped to [-1, 1]).

Episode metrics use jaxfly's crash predicates and accumulation rules on states rebuilt from l2f's
observation (position, rotation, velocity, body rates), so both sides are judged identically.
"""

from __future__ import annotations

import dataclasses
import json
import time
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from jaxfly.dynamics import Airframe, QuadState
from jaxfly.dynamics.termination import crashed
from jaxfly.policy.attitude import quaternion_from_matrix
from jaxfly.sim.scenarios import Scenario

OBS_DIM_POLICY = 22  # l2f's observation: 18 state entries, then the action history, newest first


def _import_reference() -> tuple[Any, Any]:
    try:
        import foundation_policy
        import l2f
    except ImportError as err:
        raise ImportError(
            f"the l2f reference needs the packages l2f and foundation-policy ({err}); "
            "install them with `pip install l2f==2.0.18 foundation-policy`"
        ) from err
    return l2f, foundation_policy


def l2f_parameters_json(template: dict, airframe: Airframe) -> str:
    """l2f parameter JSON for one host (NumPy) airframe, full float precision, no disturbance."""
    params = json.loads(json.dumps(template))
    d = params["dynamics"]
    a = jax.tree_util.tree_map(lambda x: np.asarray(x, np.float64), airframe)
    d["rotor_positions"] = a.rotor_positions.tolist()
    d["rotor_thrust_directions"] = a.rotor_thrust_directions.tolist()
    d["rotor_torque_directions"] = a.rotor_torque_directions.tolist()
    d["rotor_thrust_coefficients"] = a.thrust_coefficients.tolist()
    d["rotor_torque_constants"] = a.torque_constant.tolist()
    d["rotor_time_constants_rising"] = a.motor_tau_rise.tolist()
    d["rotor_time_constants_falling"] = a.motor_tau_fall.tolist()
    d["mass"] = float(a.mass)
    d["gravity"] = a.gravity.tolist()
    d["J"] = np.diag(a.inertia).tolist()
    d["J_inv"] = np.diag(1.0 / a.inertia).tolist()
    d["action_limit"] = {"min": float(a.action_min), "max": float(a.action_max)}
    d["hovering_throttle_relative"] = float(np.asarray(airframe.hover_command()))
    params["disturbances"] = {"random_force": {"mean": 0.0, "std": 0.0},
                              "random_torque": {"mean": 0.0, "std": 0.0}}
    return json.dumps(params)


def _chunks(n: int, sizes: list[int]) -> list[int]:
    """Splits ``n`` into l2f's compiled vector sizes, largest first."""
    out = []
    while n > 0:
        size = max(s for s in sizes if s <= n)
        out.append(size)
        n -= size
    return out


def _states_from_observation(obs: np.ndarray) -> QuadState:
    """QuadStates (batched) rebuilt from l2f observations (target at the origin, yaw 0)."""
    obs = jnp.asarray(obs[:, :18])
    rot = obs[:, 3:12].reshape(-1, 3, 3)
    zeros = jnp.zeros((obs.shape[0], 3), obs.dtype)
    return QuadState(
        position=obs[:, 0:3],
        quaternion=jax.vmap(quaternion_from_matrix)(rot),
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
        initial_states: The states l2f sampled (host NumPy QuadState, leading axis N).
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
        airframes: Batched airframes.
        scenario: Must hold the origin (l2f's target); its limits and success rule are used.
        seed: l2f RNG seed (environment ``i`` of a chunk starting at ``k`` uses ``seed + k + i``).
        metrics: Evaluate crash predicates and errors every step (off: time the bare loop).

    Raises:
        ValueError: If the scenario does not hold the origin at rest.
    """
    ref0 = scenario.reference(jnp.zeros(()))
    if np.any(np.asarray(ref0.position) != 0) or scenario.initial is None:
        raise ValueError("the l2f reference only flies 'recover'-type scenarios (hold the origin)")
    l2f, foundation_policy = _import_reference()
    n = int(np.shape(airframes.mass)[0])
    n_steps = scenario.n_steps(100)
    device = l2f.Device()
    single = l2f.Environment()
    l2f.initialize_environment(device, single)
    template_params = l2f.Parameters()
    l2f.initial_parameters(device, single, template_params)
    template = json.loads(l2f.parameters_to_json(device, single, template_params))
    judge = jax.jit(jax.vmap(lambda s: crashed(s, scenario.limits)))
    policy = foundation_policy.QuadrotorPolicy()

    initial, episodes, wall = [], [], 0.0
    offset = 0
    for size in _chunks(n, sorted(l2f.vector_selector)):
        chunk = jax.tree_util.tree_map(lambda x, o=offset, s=size: np.asarray(x)[o:o + s],
                                       airframes)
        vec = l2f.vector_selector[size]
        env, params = vec.VectorEnvironment(), vec.VectorParameters()
        state, next_state, rng = vec.VectorState(), vec.VectorState(), vec.VectorRng()
        vec.initialize_environment(device, env)
        vec.initialize_rng(device, rng, seed + offset)
        vec.initial_parameters(device, env, params)
        plist = params.parameters
        for i in range(size):
            one = jax.tree_util.tree_map(lambda x, i=i: x[i], chunk)
            l2f.parameters_from_json(device, single, l2f_parameters_json(template, one), plist[i])
        params.parameters = plist
        vec.sample_initial_state(device, env, params, state, rng)
        initial.append(_read_states(state))
        obs = np.zeros((size, env.OBSERVATION_DIM), np.float32)

        t0 = time.perf_counter()
        policy.reset()
        acc = _Accumulator(size, scenario, judge) if metrics else None
        vec.observe(device, env, params, state, obs, rng)
        for step in range(n_steps):
            action = policy.evaluate_step(obs[:, :OBS_DIM_POLICY])
            vec.step(device, env, params, state, np.asarray(action, np.float32), next_state, rng)
            state.assign(next_state)
            vec.observe(device, env, params, state, obs, rng)
            if acc is not None:
                acc.update(obs, step + 1)
        wall += time.perf_counter() - t0
        if acc is not None:
            episodes.append(acc.finish(obs))
        offset += size
    initial_states = jax.tree_util.tree_map(lambda *x: np.concatenate(x), *initial)
    merged = ({k: np.concatenate([e[k] for e in episodes]) for k in episodes[0]}
              if episodes else {})
    return ReferenceRun(initial_states=initial_states, episodes=merged, wall_s=wall)


def _read_states(state: Any) -> QuadState:
    rows = state.states
    stack = lambda name: np.stack([np.asarray(getattr(s, name), np.float32) for s in rows])  # noqa: E731
    pos = stack("position")
    zeros = np.zeros_like(pos)
    return QuadState(position=pos, quaternion=stack("orientation"),
                     velocity=stack("linear_velocity"), angular_velocity=stack("angular_velocity"),
                     rotor_state=stack("rpm"), disturbance_force=zeros, disturbance_torque=zeros)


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
        self.last_valid = None

    def update(self, obs: np.ndarray, step: int) -> None:
        states = _states_from_observation(obs)
        bad = np.asarray(self.judge(states))
        newly = bad & ~self.crashed
        self.crashed |= bad
        self.nonfinite |= newly & ~np.all(np.isfinite(obs[:, :18]), axis=1)
        self.crash_step = np.where(newly, step, self.crash_step)
        error = np.linalg.norm(obs[:, 0:3].astype(np.float64), axis=1)
        counted = ~self.crashed & (step * 0.01 >= self.scenario.track_from_s - 0.005)
        self.error_sum += np.where(counted, error, 0.0)
        self.error_count += counted
        self.max_error = np.where(self.crashed, self.max_error,
                                  np.maximum(self.max_error, np.nan_to_num(error)))

    def finish(self, obs: np.ndarray) -> dict[str, np.ndarray]:
        final = np.linalg.norm(obs[:, 0:3].astype(np.float64), axis=1)
        track = self.error_sum / np.maximum(self.error_count, 1)
        return {
            "crashed": self.crashed,
            "nonfinite": self.nonfinite,
            "crash_time_s": np.where(self.crashed, self.crash_step * 0.01, np.nan),
            "final_error_m": np.where(self.crashed, np.nan, final),
            "track_error_m": np.where(self.crashed, np.nan, track),
            "max_error_m": self.max_error,
        }
