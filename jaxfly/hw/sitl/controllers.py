"""Controllers the simulated vehicle can fly with: adapters from the policy registry.

Each entry builds a :class:`~jaxfly.hw.sitl.physics.Controller` for an airframe. The step and
init functions are module-level (not closures) so that :func:`~jaxfly.hw.sitl.physics.make_stepper`
caches one compiled function per controller kind across vehicles; weights and gains travel in
``Controller.params``.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp

from jaxfly.dynamics import Airframe, QuadState
from jaxfly.hw.sitl.physics import Controller, Reference


def _policy_setpoint(ref: Reference) -> Any:
    from jaxfly.policy.setpoint import Setpoint  # noqa: PLC0415 - policy is imported lazily

    zeros = jnp.zeros_like(ref.position)
    return Setpoint(position=ref.position, velocity=ref.velocity, acceleration=zeros, yaw=ref.yaw)


def _raptor_config() -> Any:
    from jaxfly.policy import raptor  # noqa: PLC0415

    return raptor.PX4_CONFIG  # 100 Hz native steps, PX4's +-0.5 m / +-1 m/s observation clips


def _raptor_init(params: Any, airframe: Airframe, state: QuadState) -> Any:
    from jaxfly.policy import raptor  # noqa: PLC0415

    return raptor.init_carry(_raptor_config(), params, airframe, state)


def _raptor_step(
    params: Any, carry: Any, state: QuadState, ref: Reference
) -> tuple[Any, jax.Array]:
    from jaxfly.policy import raptor  # noqa: PLC0415

    return raptor.control_step(_raptor_config(), params, carry, state, _policy_setpoint(ref))


def raptor_controller(airframe: Airframe) -> Controller:
    """RAPTOR with the official weights (what PX4's ``mc_raptor`` runs)."""
    del airframe  # one policy for every airframe: that is RAPTOR's point
    from jaxfly.policy import raptor  # noqa: PLC0415

    return Controller("raptor", raptor.load_params(), _raptor_init, _raptor_step)


def _cascade_config() -> Any:
    from jaxfly.policy import cascade  # noqa: PLC0415

    return cascade.CascadeConfig()


def _cascade_init(params: Any, airframe: Airframe, state: QuadState) -> Any:
    from jaxfly.policy import cascade  # noqa: PLC0415

    del airframe
    return cascade.init_carry(_cascade_config(), params, state)


def _cascade_step(
    params: Any, carry: Any, state: QuadState, ref: Reference
) -> tuple[Any, jax.Array]:
    from jaxfly.policy import cascade  # noqa: PLC0415

    return cascade.control_step(_cascade_config(), params, carry, state, _policy_setpoint(ref))


def cascade_controller(airframe: Airframe) -> Controller:
    """The PX4-style position/attitude/rate cascade with gains from the airframe."""
    from jaxfly.policy import cascade  # noqa: PLC0415

    return Controller(
        "cascade", cascade.derive_gains(_cascade_config(), airframe), _cascade_init, _cascade_step
    )


# One plain registry: controller name -> factory(airframe) -> Controller.
CONTROLLERS: dict[str, Callable[[Airframe], Controller]] = {
    "raptor": raptor_controller,
    "cascade": cascade_controller,
}


def get_controller(name: str, airframe: Airframe) -> Controller:
    """Builds the named controller for ``airframe``.

    Raises:
        ValueError: For an unknown name, or a controller whose policy module is not installed.
    """
    if name not in CONTROLLERS:
        raise ValueError(f"unknown controller {name!r}; known: {', '.join(CONTROLLERS)}")
    try:
        return CONTROLLERS[name](airframe)
    except ImportError as err:
        raise ValueError(f"controller {name!r} is not available: {err}") from err
