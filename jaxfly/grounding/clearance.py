"""Goal clearance: keep the back-projected goal off the surfaces its own frame observed.

The paper's goal (eq. 1) is a point *on* a surface: the cell's median depth, back-projected, with
the altitude held at the flight altitude. For a referent lower than the flight altitude (a bin, a
chair, an extinguisher) that point lies above the object and is free. For anything that reaches
the flight altitude (a tripod's mast and head, a shelf, a wall the median fell on) it is a point
inside the obstacle, and the map cannot be relied on to say so: a thin or dark object is exactly
what the depth sensor drops most and what ray-cast fusion clears again (the rays that pass beside
a 4 cm mast outnumber the ones that hit it). The frame's own depth readings are the most direct
evidence there is, so the goal is checked against them: all of the frame's, not only the cell's,
because the goal sits at the flight altitude, which the cell's rows need not see (a cell holding
a tripod's legs, its mast in the row above).

Rule: the goal must be at least ``clearance_m`` from every valid reading of the frame
(back-projected to the world). If it is not, it backs off horizontally towards the camera, along
``CANDIDATES`` evenly spaced points up to ``max_standoff_m`` (never past the camera), and takes the
first clear one; if none is clear the projection fails (``NO_CLEARANCE``): fail closed, no goal.

Everything is fixed-shape and jittable; ``clearance_m = 0`` turns the check off (every goal is at
distance >= 0 from every reading), which is the paper's rule.
"""

from __future__ import annotations

import jax.numpy as jnp
from flax import struct

CANDIDATES = 11  # the goal itself and 10 back-off points: 0.1 m apart at a 1 m standoff


@struct.dataclass
class Clearance:
    """Where the goal ended up after the clearance check.

    Attributes:
        goal: (3,) the first clear candidate (the unmoved goal when it was clear); NaN if none.
        clear: True when a candidate was clear of every reading.
        standoff_m: How far the goal backed off [m] (NaN if none was clear).
    """

    goal: jnp.ndarray
    clear: jnp.ndarray
    standoff_m: jnp.ndarray


def back_off(
    points: jnp.ndarray,
    valid: jnp.ndarray,
    goal: jnp.ndarray,
    camera_position: jnp.ndarray,
    clearance_m: jnp.ndarray,
    max_standoff_m: jnp.ndarray,
) -> Clearance:
    """The first goal on the way back towards the camera that keeps ``clearance_m`` from the points.

    Args:
        points: (N, 3) observed surface points [m].
        valid: (N,) which points take part.
        goal: (3,) the projected goal.
        camera_position: (3,) where the frame was taken; the back-off is horizontal, towards it.
        clearance_m: Least distance from every point [m].
        max_standoff_m: Farthest back-off [m]; at most the goal's horizontal distance to the
            camera.

    Returns:
        A Clearance.
    """
    to_camera = (camera_position - goal).at[2].set(0.0)
    distance = jnp.linalg.norm(to_camera)
    direction = jnp.where(distance > 1e-6, to_camera / jnp.maximum(distance, 1e-6), 0.0)
    reach = jnp.minimum(max_standoff_m, distance)
    steps = reach * jnp.linspace(0.0, 1.0, CANDIDATES)
    candidates = goal + steps[:, None] * direction  # (K, 3)
    gaps = jnp.linalg.norm(candidates[:, None, :] - points[None, :, :], axis=-1)  # (K, N)
    nearest = jnp.min(jnp.where(valid[None, :], gaps, jnp.inf), axis=1)  # (K,)
    ok = nearest >= clearance_m
    first = jnp.argmax(ok)  # the first clear candidate (0 when none: masked below)
    clear = jnp.any(ok) & jnp.all(jnp.isfinite(goal))
    return Clearance(
        goal=jnp.where(clear, candidates[first], jnp.nan),
        clear=clear,
        standoff_m=jnp.where(clear, steps[first], jnp.nan),
    )
