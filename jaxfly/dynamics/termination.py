"""Termination and crash predicates as pure functions of one state.

Each predicate returns a boolean scalar (vmap for batches). A NaN anywhere in the state is a crash:
every predicate is written so that NaN compares as "violated", never as "fine".
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from jaxfly.dynamics.state import QuadState


@dataclasses.dataclass(frozen=True)
class CrashLimits:
    """Limits whose violation ends an episode as a crash.

    Attributes:
        floor_z: Height of the floor [m]; ``None`` disables the floor check.
        max_tilt: Largest allowed angle between body z and world z [rad]; ``None`` disables it.
        max_speed: Largest allowed linear speed [m/s]; ``None`` disables it.
        max_angular_speed: Largest allowed body-rate norm [rad/s]; ``None`` disables it.
        bounds_half_extent: Half-extent of the allowed box around ``bounds_center`` [m], per axis;
            ``None`` disables it.
        bounds_center: Centre of the allowed box [m].
    """

    floor_z: float | None = None
    max_tilt: float | None = None
    max_speed: float | None = None
    max_angular_speed: float | None = 35.0
    bounds_half_extent: tuple[float, float, float] | None = None
    bounds_center: tuple[float, float, float] = (0.0, 0.0, 0.0)


def is_nan(state: QuadState) -> jax.Array:
    """True if any leaf of the state is NaN or infinite."""
    leaves = jax.tree_util.tree_leaves(state)
    return jnp.logical_not(jnp.all(jnp.stack([jnp.all(jnp.isfinite(x)) for x in leaves])))


def below_floor(state: QuadState, floor_z: float) -> jax.Array:
    """True if the centre of mass is at or below the floor."""
    return jnp.logical_not(state.position[2] > floor_z)


def tilt_angle(state: QuadState) -> jax.Array:
    """Angle between the body z axis and world z [rad]."""
    w, x, y, _ = state.quaternion
    body_z_world_z = 1.0 - 2.0 * (x * x + y * y)  # R[2, 2]
    return jnp.arccos(jnp.clip(body_z_world_z, -1.0, 1.0))


def tilted(state: QuadState, max_tilt: float) -> jax.Array:
    """True if the tilt exceeds ``max_tilt``."""
    return jnp.logical_not(tilt_angle(state) <= max_tilt)


def too_fast(state: QuadState, max_speed: float) -> jax.Array:
    """True if the linear speed exceeds ``max_speed``."""
    return jnp.logical_not(jnp.linalg.norm(state.velocity) <= max_speed)


def spinning(state: QuadState, max_angular_speed: float) -> jax.Array:
    """True if the body-rate norm exceeds ``max_angular_speed``."""
    return jnp.logical_not(jnp.linalg.norm(state.angular_velocity) <= max_angular_speed)


def out_of_bounds(
    state: QuadState,
    half_extent: tuple[float, float, float],
    center: tuple[float, float, float] = (0.0, 0.0, 0.0),
) -> jax.Array:
    """True if the position leaves the axis-aligned box ``|p - center| <= half_extent``."""
    offset = jnp.abs(state.position - jnp.asarray(center, state.position.dtype))
    return jnp.logical_not(jnp.all(offset <= jnp.asarray(half_extent, state.position.dtype)))


def crashed(state: QuadState, limits: CrashLimits) -> jax.Array:
    """True if the state is NaN or violates any enabled limit.

    Args:
        state: One state.
        limits: Static limits (a frozen dataclass; disabled checks cost nothing).

    Returns:
        Boolean scalar.
    """
    verdict = is_nan(state)
    if limits.floor_z is not None:
        verdict = verdict | below_floor(state, limits.floor_z)
    if limits.max_tilt is not None:
        verdict = verdict | tilted(state, limits.max_tilt)
    if limits.max_speed is not None:
        verdict = verdict | too_fast(state, limits.max_speed)
    if limits.max_angular_speed is not None:
        verdict = verdict | spinning(state, limits.max_angular_speed)
    if limits.bounds_half_extent is not None:
        verdict = verdict | out_of_bounds(state, limits.bounds_half_extent, limits.bounds_center)
    return verdict
