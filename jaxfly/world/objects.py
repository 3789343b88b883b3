"""Objects built from primitives, with their real silhouettes (pure JAX: jit and vmap).

Each template draws its sizes from a key within documented ranges (docs/world.md) and returns its
primitive rows in its own frame (x forward, y left, z up, origin on the floor under its centre) as
a :class:`~jaxfly.world.scene.Part` of fixed row counts; :func:`place` yaws and moves it. The
footprint radius bounds the object's floor print, for placement without overlap.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp

from jaxfly.world.scene import BOX_WIDTH, CAPSULE_WIDTH, CYLINDER_WIDTH, Part


class Template(NamedTuple):
    """One object: its primitives in its own frame and its footprint radius [m]."""

    part: Part
    footprint: jax.Array


def _u(key: jax.Array, lo: float, hi: float) -> jax.Array:
    return jax.random.uniform(key, (), minval=lo, maxval=hi)


def _none(width: int) -> jax.Array:
    return jnp.zeros((0, width), jnp.float32)


def _box(
    cx: jax.Array, cy: jax.Array, cz: jax.Array, hx: jax.Array, hy: jax.Array, hz: jax.Array
) -> jax.Array:
    return jnp.stack([cx, cy, cz, hx, hy, hz, jnp.zeros_like(cx)])


def _legs(half_x: jax.Array, half_y: jax.Array, radius: jax.Array, top: jax.Array) -> jax.Array:
    """Four vertical leg cylinders at the corners of a 2 half_x by 2 half_y rectangle."""
    sx = jnp.asarray([1.0, 1.0, -1.0, -1.0])
    sy = jnp.asarray([1.0, -1.0, 1.0, -1.0])
    return jnp.stack(
        [sx * half_x, sy * half_y, jnp.full(4, radius), jnp.zeros(4), jnp.full(4, top)], axis=1
    )


def trash_bin(key: jax.Array) -> Template:
    """A round bin with a rim: body radius 0.14-0.22 m, height 0.35-0.65 m, rim 1.5 cm proud."""
    k_r, k_h = jax.random.split(key)
    r, h = _u(k_r, 0.14, 0.22), _u(k_h, 0.35, 0.65)
    body = jnp.stack([0.0, 0.0, r, 0.0, h - 0.03])
    rim = jnp.stack([0.0, 0.0, r + 0.015, h - 0.03, h])
    return Template(Part(jnp.stack([body, rim]), _none(BOX_WIDTH), _none(CAPSULE_WIDTH)), r + 0.015)


def chair(key: jax.Array) -> Template:
    """Seat, back and four legs: seat 0.40-0.50 m square at 0.42-0.48 m, back up to 0.80-0.95 m."""
    k_w, k_s, k_b = jax.random.split(key, 3)
    half = 0.5 * _u(k_w, 0.40, 0.50)
    seat_z, back_top = _u(k_s, 0.42, 0.48), _u(k_b, 0.80, 0.95)
    seat = _box(0.0, 0.0, seat_z, half, half, 0.025)
    back_half = 0.5 * (back_top - seat_z)
    back = _box(-half + 0.02, 0.0, seat_z + back_half, 0.02, half, back_half)
    legs = _legs(half - 0.03, half - 0.03, 0.015, seat_z - 0.025)
    footprint = half * jnp.sqrt(2.0)
    return Template(Part(legs, jnp.stack([seat, back]), _none(CAPSULE_WIDTH)), footprint)


def fire_extinguisher(key: jax.Array) -> Template:
    """A tall thin red cylinder (radius 6-9 cm, 0.45-0.65 m) with a valve, handle and hose."""
    k_r, k_h = jax.random.split(key)
    r, h = _u(k_r, 0.06, 0.09), _u(k_h, 0.45, 0.65)
    body = jnp.stack([0.0, 0.0, r, 0.0, h])
    valve = jnp.stack([0.0, 0.0, 0.022, h, h + 0.07])
    handle = _box(-0.03, 0.0, h + 0.075, 0.06, 0.012, 0.006)
    hose = jnp.stack([0.02, 0.0, h + 0.05, r + 0.02, 0.0, 0.55 * h, 0.011])
    part = Part(jnp.stack([body, valve]), handle[None], hose[None])
    return Template(part, r + 0.04)


def table(key: jax.Array) -> Template:
    """Top and four legs: 0.9-1.4 m by 0.6-0.8 m, 0.72-0.76 m high."""
    k_l, k_w, k_h = jax.random.split(key, 3)
    hx, hy, h = 0.5 * _u(k_l, 0.9, 1.4), 0.5 * _u(k_w, 0.6, 0.8), _u(k_h, 0.72, 0.76)
    top = _box(0.0, 0.0, h - 0.015, hx, hy, 0.015)
    legs = _legs(hx - 0.05, hy - 0.05, 0.025, h - 0.03)
    return Template(Part(legs, top[None], _none(CAPSULE_WIDTH)), jnp.hypot(hx, hy))


def tool_case(key: jax.Array) -> Template:
    """A hard case on the floor (0.45-0.60 by 0.30-0.40 by 0.12-0.20 m) with a handle."""
    k_l, k_w, k_h = jax.random.split(key, 3)
    hx, hy, h = 0.5 * _u(k_l, 0.45, 0.60), 0.5 * _u(k_w, 0.30, 0.40), _u(k_h, 0.12, 0.20)
    case = _box(0.0, 0.0, 0.5 * h, hx, hy, 0.5 * h)
    handle = _box(0.0, 0.0, h + 0.02, 0.07, 0.012, 0.02)
    return Template(
        Part(_none(CYLINDER_WIDTH), jnp.stack([case, handle]), _none(CAPSULE_WIDTH)),
        jnp.hypot(hx, hy),
    )


def tripod(key: jax.Array) -> Template:
    """A motion-capture tripod: three splayed legs, a mast and a camera head at 1.3-1.9 m."""
    k_h, k_s, k_y = jax.random.split(key, 3)
    h, spread, yaw0 = _u(k_h, 1.3, 1.9), _u(k_s, 0.30, 0.45), _u(k_y, 0.0, 2.0 * jnp.pi / 3.0)
    hub = 0.55 * h
    angles = yaw0 + jnp.asarray([0.0, 2.0, 4.0]) * jnp.pi / 3.0
    feet = jnp.stack(
        [spread * jnp.cos(angles), spread * jnp.sin(angles), jnp.full(3, 0.015)], axis=1
    )
    tops = jnp.broadcast_to(jnp.stack([0.0, 0.0, hub]), (3, 3))
    legs = jnp.concatenate([feet, tops, jnp.full((3, 1), 0.015)], axis=1)
    mast = jnp.stack([0.0, 0.0, 0.018, hub, h])
    head = _box(0.03, 0.0, h + 0.04, 0.06, 0.05, 0.04)
    return Template(Part(mast[None], head[None], legs), spread + 0.02)


def panel(key: jax.Array) -> Template:
    """A freestanding vertical panel (1.0-1.4 m wide, 1.5-2.0 m high, 3 cm thick) on two feet."""
    k_w, k_h = jax.random.split(key)
    hy, h = 0.5 * _u(k_w, 1.0, 1.4), _u(k_h, 1.5, 2.0)
    board = _box(0.0, 0.0, 0.05 + 0.5 * h, 0.015, hy, 0.5 * h)
    feet = jnp.stack(
        [
            _box(0.0, hy - 0.05, 0.025, 0.2, 0.03, 0.025),
            _box(0.0, -hy + 0.05, 0.025, 0.2, 0.03, 0.025),
        ]
    )
    boxes = jnp.concatenate([board[None], feet])
    return Template(Part(_none(CYLINDER_WIDTH), boxes, _none(CAPSULE_WIDTH)), jnp.hypot(hy, 0.2))


TEMPLATES: dict[str, Callable[[jax.Array], Template]] = {
    "trash bin": trash_bin,
    "chair": chair,
    "fire extinguisher": fire_extinguisher,
    "table": table,
    "tool case": tool_case,
    "tripod": tripod,
    "panel": panel,
}

# Colour ranges (RGB in [0, 1]): a base colour per class, each channel jittered by +-0.08.
BASE_COLOURS: dict[str, tuple[float, float, float]] = {
    "trash bin": (0.25, 0.45, 0.75),
    "chair": (0.15, 0.15, 0.18),
    "fire extinguisher": (0.80, 0.06, 0.05),
    "table": (0.62, 0.45, 0.28),
    "tool case": (0.85, 0.45, 0.10),
    "tripod": (0.10, 0.10, 0.10),
    "panel": (0.88, 0.88, 0.84),
    "wall": (0.86, 0.85, 0.80),
    "floor": (0.42, 0.42, 0.46),
    "ceiling": (0.95, 0.95, 0.95),
}


def colour(key: jax.Array, name: str) -> jax.Array:
    """A colour of class ``name``: its base colour with each channel jittered by +-0.08."""
    base = jnp.asarray(BASE_COLOURS[name], jnp.float32)
    return jnp.clip(base + jax.random.uniform(key, (3,), minval=-0.08, maxval=0.08), 0.0, 1.0)


def place(part: Part, xy: jax.Array, yaw: jax.Array) -> Part:
    """The part yawed by ``yaw`` about its origin and moved to ``xy`` on the floor."""
    c, s = jnp.cos(yaw), jnp.sin(yaw)

    def move(p: jax.Array) -> jax.Array:  # (..., 2) local xy -> world xy
        return jnp.stack([c * p[..., 0] - s * p[..., 1], s * p[..., 0] + c * p[..., 1]], -1) + xy

    cyl = part.cylinders
    cyl = jnp.concatenate([move(cyl[:, :2]), cyl[:, 2:]], axis=1) if cyl.shape[0] else cyl
    box = part.boxes
    if box.shape[0]:
        box = jnp.concatenate([move(box[:, :2]), box[:, 2:6], box[:, 6:7] + yaw], axis=1)
    cap = part.capsules
    if cap.shape[0]:
        cap = jnp.concatenate(
            [move(cap[:, 0:2]), cap[:, 2:3], move(cap[:, 3:5]), cap[:, 5:7]], axis=1
        )
    return Part(cyl, box, cap)
