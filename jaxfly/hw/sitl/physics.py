"""The simulated vehicle's physics: a controller and jaxfly's analytic dynamics in one jitted call.

One call of :func:`make_stepper`'s function runs ``substeps`` x (controller step + 10 ms dynamics
step + ground contact) in a ``lax.scan``, so a real-time loop at 100 Hz pays one dispatch (~65 us on
CPU) per 10 ms. The controller is a parameter: a :class:`Controller` of two pure functions (the
policy registry's RAPTOR or cascade, adapted by :mod:`jaxfly.hw.sitl.controllers`); its weights or
gains travel as an argument, never closed over, so one compiled function serves every vehicle.

Ground: the dynamics have no ground, so after each step a vehicle at or below z = 0 is put back on
it at rest, level at its heading (a flat, infinitely stiff floor with full friction). That is what
lets the vehicle sit disarmed, take off, and touch down.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from jaxfly.dynamics import Airframe, QuadState, step
from jaxfly.dynamics.state import yaw_quaternion


class Reference(NamedTuple):
    """What the controller tracks (world ENU): position, velocity feed-forward, yaw."""

    position: jax.Array
    velocity: jax.Array
    yaw: jax.Array


InitCarry = Callable[[Any, Airframe, QuadState], Any]
ControlStep = Callable[[Any, Any, QuadState, Reference], tuple[Any, jax.Array]]


class Controller(NamedTuple):
    """A low-level controller for the simulated vehicle.

    Attributes:
        name: Registry name (``raptor``, ``cascade``, ...).
        params: Weights or gains (a pytree; passed to the jitted step as an argument).
        init_carry: ``(params, airframe, state) -> carry``, pure: the carry at activation.
        step: ``(params, carry, state, reference) -> (carry, action in [-1, 1] FR, BR, BL, FL)``.
    """

    name: str
    params: Any
    init_carry: InitCarry
    step: ControlStep


def heading(q: jax.Array) -> jax.Array:
    """Yaw [rad] of a (w, x, y, z) body-to-world quaternion (ENU)."""
    w, x, y, z = q[0], q[1], q[2], q[3]
    return jnp.arctan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


def ground_contact(state: QuadState) -> QuadState:
    """Puts a vehicle at or below the floor (z = 0) back on it, at rest and level."""
    on_floor = state.position[2] <= 0.0
    level = yaw_quaternion(heading(state.quaternion)).astype(state.quaternion.dtype)
    zeros = jnp.zeros_like(state.velocity)
    return state.replace(
        position=state.position.at[2].set(jnp.where(on_floor, 0.0, state.position[2])),
        velocity=jnp.where(on_floor, zeros, state.velocity),
        angular_velocity=jnp.where(on_floor, zeros, state.angular_velocity),
        quaternion=jnp.where(on_floor, level, state.quaternion),
    )


def _select(flag: jax.Array, a: Any, b: Any) -> Any:
    return jax.tree_util.tree_map(lambda x, y: jnp.where(flag, x, y), a, b)


@functools.lru_cache(maxsize=16)
def make_stepper(
    init_carry: InitCarry, control_step: ControlStep, dt: float = 0.01, substeps: int = 1
) -> Callable[..., tuple[Any, QuadState, jax.Array]]:
    """The jitted ``advance(airframe, params, carry, state, reference, active)``.

    While ``active`` is False (disarmed, or idling on the ground) the motors get the minimum
    command and the carry is held at ``init_carry``, so the controller starts fresh whenever it is
    engaged, as PX4 resets RAPTOR's recurrent state on activation.

    Cached on the controller's functions: vehicles with the same controller share one compile.

    Returns:
        ``advance -> (carry, state, last_action)`` after ``substeps`` steps of ``dt``.
    """

    def advance(
        airframe: Airframe,
        params: Any,
        carry: Any,
        state: QuadState,
        reference: Reference,
        active: jax.Array,
    ) -> tuple[Any, QuadState, jax.Array]:
        def one(loop: tuple[Any, QuadState], _: None) -> tuple[tuple[Any, QuadState], jax.Array]:
            carry, state = loop
            next_carry, action = control_step(params, carry, state, reference)
            idle = -jnp.ones_like(action)
            action = jnp.where(active, action, idle)
            next_carry = _select(active, next_carry, init_carry(params, airframe, state))
            next_state = ground_contact(step(airframe, state, action, dt))
            return (next_carry, next_state), action

        (carry, state), actions = jax.lax.scan(one, (carry, state), None, length=substeps)
        return carry, state, actions[-1]

    return jax.jit(advance)
