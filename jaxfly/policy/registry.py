"""One registry of low-level policies behind a common, jit-friendly interface.

A :class:`Policy` is hashable (a frozen dataclass of module-level functions and a frozen config),
so it can be a static argument of ``jax.jit``; its weights travel separately as a pytree. For one
drone (vmap for batches):

* ``bind(config, shared_params, airframe) -> params``: per-airframe parameters (RAPTOR: the shared
  weights unchanged, it never sees the airframe; cascade: gains derived from the airframe);
* ``init(config, params, airframe, state) -> carry``;
* ``step(config, params, carry, state, setpoint) -> (carry, action)``, action in [-1, 1] (raw,
  clamped by the dynamics), motor order FR, BR, BL, FL.

Policies read only pose, velocity and body rates from the state (what a flight controller's
estimator provides); RAPTOR's reset additionally reads the motor state, as l2f does.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from pathlib import Path
from typing import Any

from jaxfly.dynamics import Airframe, QuadState
from jaxfly.policy import cascade, raptor


@dataclasses.dataclass(frozen=True)
class Policy:
    """A policy's static description (see the module docstring for the contract)."""

    name: str
    config: Any
    bind: Callable[[Any, Any, Airframe], Any]
    init: Callable[[Any, Any, Airframe, QuadState], Any]
    step: Callable[..., Any]

    @property
    def control_rate_hz(self) -> int:
        """The rate the policy must be called at (the closed loop's step rate)."""
        return int(self.config.control_rate_hz)


def _raptor_bind(config: raptor.RaptorConfig, shared: dict, airframe: Airframe) -> dict:
    del config, airframe  # RAPTOR adapts online; it is never told the airframe.
    return shared


def _raptor_init(
    config: raptor.RaptorConfig, params: dict, airframe: Airframe, state: QuadState
) -> raptor.RaptorCarry:
    return raptor.init_carry(config, params, airframe, state)


def _cascade_bind(
    config: cascade.CascadeConfig, shared: dict, airframe: Airframe
) -> cascade.CascadeGains:
    del shared
    return cascade.derive_gains(config, airframe)


def _cascade_init(
    config: cascade.CascadeConfig, gains: cascade.CascadeGains, airframe: Airframe, state: QuadState
) -> cascade.CascadeCarry:
    del airframe
    return cascade.init_carry(config, gains, state)


def make_raptor(
    checkpoint: str | Path | None = None,
    control_rate_hz: int = 100,
    observation: str = "px4",
) -> tuple[Policy, dict]:
    """RAPTOR with the official weights (or a checkpoint of the same format).

    Args:
        checkpoint: Path to ``checkpoint.h5``; ``None`` uses foundation-policy's.
        control_rate_hz: 100 (native) or 400 (PX4 mode).
        observation: ``"px4"`` (clip errors to 0.5 m / 1 m/s) or ``"l2f"`` (no clipping).
    """
    presets = {"px4": raptor.PX4_CONFIG, "l2f": raptor.L2F_CONFIG}
    if observation not in presets:
        raise ValueError(f"unknown RAPTOR observation mode {observation!r}; known: px4, l2f")
    config = dataclasses.replace(presets[observation], control_rate_hz=control_rate_hz)
    policy = Policy("raptor", config, _raptor_bind, _raptor_init, raptor.control_step)
    return policy, raptor.load_params(checkpoint)


def make_cascade(
    checkpoint: str | Path | None = None, control_rate_hz: int = 100
) -> tuple[Policy, dict]:
    """The PX4-style cascade with gains derived per airframe (no weights to load)."""
    if checkpoint is not None:
        raise ValueError("a checkpoint only applies to --policy raptor; the cascade has no weights")
    config = cascade.CascadeConfig(control_rate_hz=control_rate_hz)
    return Policy("cascade", config, _cascade_bind, _cascade_init, cascade.control_step), {}


POLICIES: dict[str, Callable[..., tuple[Policy, Any]]] = {
    "raptor": make_raptor,
    "cascade": make_cascade,
}


def get_policy(name: str, **options: object) -> tuple[Policy, Any]:
    """Builds the named policy and loads its shared parameters.

    Args:
        name: A key of :data:`POLICIES`.
        **options: Passed to the factory (``checkpoint``, ``control_rate_hz``, ...).

    Raises:
        ValueError: For an unknown name, listing the known ones.
    """
    if name not in POLICIES:
        raise ValueError(f"unknown policy {name!r}; choose one of: {', '.join(POLICIES)}")
    return POLICIES[name](**options)
