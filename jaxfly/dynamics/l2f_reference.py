"""A thin driver of the l2f simulator (PyPI ``l2f``), the independent reference for jaxfly.

Used by the tests (l2f is the oracle of the analytic model) and by ``jaxfly bench sim`` (l2f is
the throughput reference). l2f is C++ in float32 with one compiled module per batch size
(``l2f.vector1`` ... ``l2f.vector8192``, powers of two); its Python lists of states and parameters
are copies, so this driver always writes whole lists back.

l2f 2.0.18's ``parameters_to_json`` prints every number with six fixed decimals
(``std::to_string``), so reading parameters *back* from l2f loses digits (a Crazyflie's
J_xx = 9.4e-6 prints as 0.000009). Airframes are therefore only ever written into l2f
(``parameters_from_json`` parses full precision); what l2f then simulates with is the float32
rounding of what we wrote.
"""

from __future__ import annotations

import json
from typing import Any

import numpy as np

from jaxfly.dynamics.airframe import Airframe, index_airframe
from jaxfly.dynamics.l2f_json import airframe_to_l2f
from jaxfly.dynamics.l2f_json import l2f_template as airframe_to_l2f_template
from jaxfly.dynamics.state import QuadState

L2F_BATCH_SIZES = tuple(2**k for k in range(14))  # 1 ... 8192


def import_l2f() -> Any:
    """Imports l2f or raises an ImportError saying how to install it."""
    try:
        import l2f
    except ImportError as err:  # pragma: no cover - depends on the environment
        raise ImportError(
            "the l2f reference simulator is not installed: "
            "pip install 'jaxfly[test]' (or l2f==2.0.18)"
        ) from err
    return l2f


class L2FBatch:
    """N l2f environments stepped together (N a power of two up to 8192)."""

    def __init__(self, n: int, seed: int = 0) -> None:
        if n not in L2F_BATCH_SIZES:
            raise ValueError(f"l2f is compiled for batch sizes {L2F_BATCH_SIZES}, not {n}")
        l2f = import_l2f()
        self.n = n
        self.vector = getattr(l2f, f"vector{n}")
        self.l2f = l2f
        self.device = l2f.Device()
        self.env = self.vector.VectorEnvironment()
        self.params = self.vector.VectorParameters()
        self.state = self.vector.VectorState()
        self.next_state = self.vector.VectorState()
        self.rng = self.vector.VectorRng()
        self.vector.initialize_rng(self.device, self.rng, seed)
        self.vector.initialize_environment(self.device, self.env)
        self.vector.initial_parameters(self.device, self.env, self.params)
        self.vector.initial_state(self.device, self.env, self.params, self.state)

    def default_parameters_json(self) -> dict[str, Any]:
        """The first environment's parameter document as l2f writes it."""
        text = self.l2f.parameters_to_json(
            self.device, self.env.environments[0], self.params.parameters[0]
        )
        return json.loads(text)

    def set_airframes(self, airframes: Airframe, start: int = 0) -> None:
        """Loads a batch of airframes (leading axis) into environments ``start, start + 1, ...``.

        Environments not written keep l2f's own nominal parameters (the Crazyflie).
        """
        template = airframe_to_l2f_template()
        count = airframes.batch_shape[0]
        docs = [airframe_to_l2f(index_airframe(airframes, i), template) for i in range(count)]
        self.set_parameter_documents(docs, start)

    def set_parameter_documents(self, docs: list[dict[str, Any]], start: int = 0) -> None:
        """Loads full l2f parameter documents into environments ``start, start + 1, ...``."""
        if start < 0 or start + len(docs) > self.n:
            raise ValueError(
                f"{len(docs)} documents from index {start} do not fit {self.n} environments"
            )
        params = self.params.parameters
        envs = self.env.environments
        for i, doc in enumerate(docs):
            text = json.dumps(doc)
            self.l2f.parameters_from_json(self.device, envs[start + i], text, params[start + i])
        self.params.parameters = params

    def sample_initial_states(self) -> None:
        """Draws initial states with l2f's own initial-state distribution."""
        self.vector.sample_initial_state(self.device, self.env, self.params, self.state, self.rng)

    def set_states(self, states: QuadState) -> None:
        """Writes a batch of N kinematic states (rotor states included).

        Raises:
            ValueError: If a state carries a disturbance: l2f's bindings cannot set its
                disturbance state (load airframes with ``disturbance_force_std = 0`` instead).
        """
        if np.any(np.asarray(states.disturbance_force) != 0) or np.any(
            np.asarray(states.disturbance_torque) != 0
        ):
            raise ValueError(
                "l2f's Python bindings do not expose the disturbance state; "
                "use airframes with disturbance_force_std = 0 for comparisons"
            )
        items = self.state.states
        for i, s in enumerate(items):
            s.position = np.asarray(states.position[i], np.float32).tolist()
            s.orientation = np.asarray(states.quaternion[i], np.float32).tolist()
            s.linear_velocity = np.asarray(states.velocity[i], np.float32).tolist()
            s.angular_velocity = np.asarray(states.angular_velocity[i], np.float32).tolist()
            s.rpm = np.asarray(states.rotor_state[i], np.float32).tolist()
        self.state.states = items

    def get_states(self) -> QuadState:
        """The current states as a batched :class:`QuadState` of float64 numpy arrays."""
        items = self.state.states
        stack = lambda attr: np.array([np.asarray(getattr(s, attr), np.float64) for s in items])  # noqa: E731
        zeros = np.zeros((self.n, 3))
        return QuadState(
            position=stack("position"),
            quaternion=stack("orientation"),
            velocity=stack("linear_velocity"),
            angular_velocity=stack("angular_velocity"),
            rotor_state=stack("rpm"),
            disturbance_force=zeros,
            disturbance_torque=zeros,
        )

    def step(self, actions: np.ndarray) -> None:
        """Steps every environment once with raw actions, shape (N, 4)."""
        actions = np.ascontiguousarray(actions, dtype=np.float32)
        self.vector.step(
            self.device, self.env, self.params, self.state, actions, self.next_state, self.rng
        )
        self.state.assign(self.next_state)

    def observe(self) -> np.ndarray:
        """l2f's observation of every environment, shape (N, OBSERVATION_DIM)."""
        obs = np.zeros((self.n, self.env.OBSERVATION_DIM), dtype=np.float32)
        self.vector.observe(self.device, self.env, self.params, self.state, obs, self.rng)
        return obs
