"""Controllers the simulated vehicle can fly with, taken from the policy registry.

:func:`get_controller` turns a registry policy (``jaxfly.policy.registry``: RAPTOR, the cascade)
into the vehicle's :class:`~jaxfly.hw.sitl.physics.Controller`: the per-airframe parameters are
bound once, and the two pure functions are adapted to the vehicle's :class:`Reference`. The adapters
are cached per (hashable) policy, so :func:`~jaxfly.hw.sitl.physics.make_stepper` compiles once per
policy across vehicles; weights and gains travel in ``Controller.params``.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp

from jaxfly.dynamics import Airframe, QuadState
from jaxfly.dynamics.setpoint import Setpoint
from jaxfly.hw.sitl.physics import Controller, Reference
from jaxfly.policy.registry import POLICIES, get_policy


@functools.lru_cache(maxsize=16)
def _adapters(policy: Any) -> tuple[Callable[..., Any], Callable[..., Any]]:
    def init_carry(params: Any, airframe: Airframe, state: QuadState) -> Any:
        return policy.init(policy.config, params, airframe, state)

    def step(params: Any, carry: Any, state: QuadState, ref: Reference) -> tuple[Any, jax.Array]:
        zeros = jnp.zeros_like(ref.position)
        setpoint = Setpoint(
            position=ref.position, velocity=ref.velocity, acceleration=zeros, yaw=ref.yaw
        )
        return policy.step(policy.config, params, carry, state, setpoint)

    return init_carry, step


def controller_from_policy(policy: Any, shared_params: Any, airframe: Airframe) -> Controller:
    """Adapts a registry policy (``bind``/``init``/``step``) to the vehicle's controller."""
    if int(policy.control_rate_hz) != 100:
        raise ValueError(
            f"the sitl vehicle steps at 100 Hz; policy {policy.name} runs at "
            f"{policy.control_rate_hz} Hz"
        )
    init_carry, step = _adapters(policy)
    params = policy.bind(policy.config, shared_params, airframe)
    return Controller(policy.name, params, init_carry, step)


def controller_names() -> list[str]:
    """Names the registry offers."""
    return list(POLICIES)


def get_controller(name: str, airframe: Airframe, checkpoint: str | None = None) -> Controller:
    """Builds the named registry controller for ``airframe`` at 100 Hz.

    Args:
        name: A policy name (``raptor``, ``cascade``).
        airframe: The simulated airframe (the cascade derives its gains from it).
        checkpoint: RAPTOR checkpoint path (None: foundation-policy's).

    Raises:
        ValueError: For an unknown name.
    """
    options: dict[str, Any] = {"control_rate_hz": 100}
    if checkpoint is not None:
        options["checkpoint"] = checkpoint
    policy, shared = get_policy(name, **options)
    return controller_from_policy(policy, shared, airframe)
