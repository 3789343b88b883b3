"""Seeded random forests of vertical cylinders (trees, poles) and freestanding walls.

Used by the planner benchmark (``jaxfly bench plan``), its tests and the forest demo. Fixed
capacities and rejection sampling in ``lax.scan`` keep everything jit/vmap-able: a forest is a
pure function of its key and a :class:`ForestSpec`.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
from jax import lax

from jaxfly.world.scene import Scene, primitives_scene


@dataclasses.dataclass(frozen=True)
class ForestSpec:
    """Distribution of a random forest (metres).

    Attributes:
        n_cylinders: Cylinder capacity (trees, poles), placed if space allows.
        n_walls: Wall capacity (thin yawed boxes standing on the ground).
        x_range: Obstacle centres along x.
        y_range: Obstacle centres along y.
        radius_range: Cylinder radii.
        height: Cylinder height (from the ground).
        wall_length_range: Wall lengths.
        wall_thickness: Wall thickness.
        wall_height_range: Wall heights (walls lower than the ceiling can be flown over).
        min_gap: Minimum free gap between the bounding circles of two obstacles.
        keepout: Minimum horizontal distance from a keep-out point (start, goal) to any obstacle.
        candidates: Candidate draws per placed obstacle (rejection sampling budget).
    """

    n_cylinders: int = 12
    n_walls: int = 1
    x_range: tuple[float, float] = (1.0, 6.0)
    y_range: tuple[float, float] = (-3.5, 3.5)
    radius_range: tuple[float, float] = (0.15, 0.4)
    height: float = 3.0
    wall_length_range: tuple[float, float] = (0.8, 2.0)
    wall_thickness: float = 0.1
    wall_height_range: tuple[float, float] = (1.2, 3.0)
    min_gap: float = 0.9
    keepout: float = 0.8
    candidates: int = 4


# Benchmark densities (obstacles over the ~5 x 7 m obstacle band).
DENSITIES: dict[str, ForestSpec] = {
    "low": ForestSpec(n_cylinders=6, n_walls=0),
    "mid": ForestSpec(n_cylinders=12, n_walls=1),
    "high": ForestSpec(n_cylinders=20, n_walls=2, min_gap=0.8),
}


def _rect_distance(p: jax.Array, center: jax.Array, half: jax.Array, yaw: jax.Array) -> jax.Array:
    """Horizontal distance from point p (2,) to a yawed rectangle (0 inside)."""
    c, s = jnp.cos(yaw), jnp.sin(yaw)
    d = p - center
    local = jnp.stack([c * d[0] + s * d[1], -s * d[0] + c * d[1]])
    return jnp.linalg.norm(jnp.maximum(jnp.abs(local) - half, 0.0))


def random_forest(key: jax.Array, spec: ForestSpec, keep_out: jax.Array) -> Scene:
    """Samples a forest whose obstacles keep ``spec.keepout`` from the points ``keep_out`` (K, 3).

    Walls are placed first, then cylinders; a candidate is accepted when its bounding circle keeps
    ``min_gap`` from every accepted one and its footprint keeps ``keepout`` from every keep-out
    point. Rows that found no room stay masked out.
    """
    n_c, n_w = spec.n_cylinders, spec.n_walls
    m_c, m_w = spec.candidates * n_c, spec.candidates * n_w
    k_xy, k_r, k_len, k_h, k_yaw = jax.random.split(key, 5)
    lo = jnp.array([spec.x_range[0], spec.y_range[0]])
    hi = jnp.array([spec.x_range[1], spec.y_range[1]])
    xy = jax.random.uniform(k_xy, (m_w + m_c, 2), minval=lo, maxval=hi)
    radius = jax.random.uniform(
        k_r, (m_c,), minval=spec.radius_range[0], maxval=spec.radius_range[1]
    )
    length = jax.random.uniform(
        k_len, (m_w,), minval=spec.wall_length_range[0], maxval=spec.wall_length_range[1]
    )
    w_height = jax.random.uniform(
        k_h, (m_w,), minval=spec.wall_height_range[0], maxval=spec.wall_height_range[1]
    )
    yaw = jax.random.uniform(k_yaw, (m_w,), minval=0.0, maxval=jnp.pi)
    half_t = 0.5 * spec.wall_thickness
    wall_half = jnp.stack([0.5 * length, jnp.full_like(length, half_t)], axis=1)
    bound = jnp.concatenate([jnp.hypot(0.5 * length, half_t), radius])
    is_wall = jnp.arange(m_w + m_c) < m_w
    wall_half_all = jnp.concatenate([wall_half, jnp.zeros((m_c, 2))])
    yaw_all = jnp.concatenate([yaw, jnp.zeros((m_c,))])

    def keepout_ok(i: jax.Array) -> jax.Array:
        def dist(p: jax.Array) -> jax.Array:
            d_wall = _rect_distance(p[:2], xy[i], wall_half_all[i], yaw_all[i])
            d_cyl = jnp.linalg.norm(p[:2] - xy[i]) - bound[i]
            return jnp.where(is_wall[i], d_wall, d_cyl)

        return jnp.all(jax.vmap(dist)(keep_out) >= spec.keepout)

    cap = n_w + n_c

    def place(carry: tuple, i: jax.Array) -> tuple:
        acc_xy, acc_r, acc_ok, n_walls, n_cyls = carry
        gap = jnp.linalg.norm(acc_xy - xy[i], axis=1) - acc_r - bound[i]
        room = jnp.where(is_wall[i], n_walls < n_w, n_cyls < n_c)
        ok = room & jnp.all(jnp.where(acc_ok, gap >= spec.min_gap, True)) & keepout_ok(i)
        slot = jnp.where(is_wall[i], n_walls, n_w + n_cyls)
        acc_xy = jnp.where(ok, acc_xy.at[slot].set(xy[i]), acc_xy)
        acc_r = jnp.where(ok, acc_r.at[slot].set(bound[i]), acc_r)
        acc_ok = jnp.where(ok, acc_ok.at[slot].set(True), acc_ok)
        src = jnp.where(ok, i, -1)
        return (acc_xy, acc_r, acc_ok, n_walls + (ok & is_wall[i]), n_cyls + (ok & ~is_wall[i])), (
            slot,
            src,
        )

    init = (jnp.zeros((cap, 2)), jnp.zeros((cap,)), jnp.zeros((cap,), bool), 0, 0)
    (acc_xy, _, acc_ok, _, _), (slots, srcs) = lax.scan(place, init, jnp.arange(m_w + m_c))
    # Which candidate filled each slot (-1: none).
    filled = jnp.full((cap,), -1).at[jnp.where(srcs >= 0, slots, cap)].set(srcs, mode="drop")
    wall_src = jnp.clip(filled[:n_w], 0, max(m_w - 1, 0))
    cyl_src = jnp.clip(filled[n_w:] - m_w, 0, m_c - 1)
    cylinders = jnp.stack(
        [
            acc_xy[n_w:, 0],
            acc_xy[n_w:, 1],
            radius[cyl_src],
            jnp.zeros(n_c),
            jnp.full(n_c, spec.height),
        ],
        axis=1,
    )
    if n_w:
        h = w_height[wall_src]
        boxes = jnp.stack(
            [
                acc_xy[:n_w, 0],
                acc_xy[:n_w, 1],
                0.5 * h,
                0.5 * length[wall_src],
                jnp.full(n_w, half_t),
                0.5 * h,
                yaw[wall_src],
            ],
            axis=1,
        )
        box_mask = acc_ok[:n_w]
    else:
        boxes, box_mask = jnp.zeros((1, 7)), jnp.zeros((1,), bool)
    return primitives_scene(
        cylinders, acc_ok[n_w:], boxes, box_mask, cylinder_class="pole", box_class="wall"
    )
