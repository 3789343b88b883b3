"""MJCF generation: one quadrotor free body (from an :class:`Airframe`) among obstacle slots.

The four rotors are site actuators (``<motor site=... gear=...>``) whose sites sit at the rotor
hubs with the body's orientation, so each actuator applies its thrust along the rotor's thrust
direction *in the body frame* and its reaction torque ``k * torque_direction``; MuJoCo adds the
moment arm ``r x f`` itself. ``ctrl`` is therefore the rotor thrust in newtons. Motor lag and the
thrust curve live outside MuJoCo (see :mod:`jaxfly.dynamics.mjx_backend`), since MuJoCo's
actuator gains are affine and its filters symmetric.

The obstacles are the slots of a :class:`~jaxfly.dynamics.geometry.Geometry` (floor, cylinders as
capsules, yawed boxes, capsules), written with their first world's values; a batch's per-world
values go into the compiled model's batched fields afterwards.
"""

from __future__ import annotations

import numpy as np

from jaxfly.dynamics.airframe import N_ROTORS, Airframe
from jaxfly.dynamics.geometry import EMPTY, Geometry, mujoco_geoms, slot_names

QUAD_BODY = "quad"
HULL_GEOM = "hull"


def _fmt(values: object) -> str:
    return " ".join(f"{float(v):.17g}" for v in np.ravel(np.asarray(values)))


def hull_half_extents(airframe: Airframe) -> np.ndarray:
    """Half-extents [m] of the collision box standing in for the frame and props, (..., 3)."""
    arm = np.max(np.abs(np.asarray(airframe.rotor_positions)[..., :2]), axis=(-2, -1))
    return np.stack([arm, arm, 0.25 * arm], axis=-1)


def rotor_gears(airframe: Airframe) -> np.ndarray:
    """Actuator gear rows (force direction, torque per newton) per rotor, shape (..., 4, 6)."""
    torque = (
        np.asarray(airframe.rotor_torque_directions)
        * np.asarray(airframe.torque_constant)[..., None]
    )
    return np.concatenate([np.asarray(airframe.rotor_thrust_directions), torque], axis=-1)


def _geometry_xml(layout: Geometry) -> list[str]:
    """One geom per slot, with the first world's values (parked where masked)."""
    if not layout.has_geometry:
        return []
    first = layout
    while first.batch_shape:
        first = world(first, 0)
    values = mujoco_geoms(first)
    lines = []
    for i, (name, kind) in enumerate(slot_names(layout)):
        size = values["size"][i] if kind != "plane" else np.array([0.0, 0.0, 0.05])
        size = size[:2] if kind == "capsule" else size
        lines.append(
            f'<geom name="{name}" type="{kind}" pos="{_fmt(values["pos"][i])}" '
            f'quat="{_fmt(values["quat"][i])}" size="{_fmt(size)}"/>'
        )
    return lines


def world(layout: Geometry, i: int) -> Geometry:
    """World ``i`` of a batched layout (host NumPy)."""
    return Geometry(
        *(np.asarray(getattr(layout, f))[i] for f in _ROW_FIELDS), has_floor=layout.has_floor
    )


_ROW_FIELDS = (
    "cylinders",
    "cylinder_mask",
    "boxes",
    "box_mask",
    "capsules",
    "capsule_mask",
    "floor_z",
)


def build_mjcf(airframe: Airframe, layout: Geometry = EMPTY, dt: float = 0.01) -> str:
    """MJCF text of one quadrotor among the layout's obstacle slots.

    Args:
        airframe: A single airframe (a batch's per-world values are written into the compiled
            model later; this one shapes the template).
        layout: Obstacle slots (their first world's values); contacts are disabled when it has
            none.
        dt: Integration step [s] (RK4).

    Returns:
        The MJCF XML string.
    """
    if airframe.batch_shape:
        raise ValueError("build_mjcf needs a single airframe; batch values are set per world")
    # Free flight: no contacts, and none of the constraint, spring, damper and sensor stages
    # (each costs MJX kernels per RK4 stage; docs/benchmarks.md, MJX at scale).
    free_flight = (
        'contact="disable" constraint="disable" spring="disable" damper="disable" '
        'frictionloss="disable" limit="disable" equality="disable" sensor="disable"'
    )
    flags = 'contact="enable"' if layout.has_geometry else free_flight
    sites = "\n      ".join(
        f'<site name="rotor{i}" pos="{_fmt(airframe.rotor_positions[i])}" size="0.005"/>'
        for i in range(N_ROTORS)
    )
    gears = rotor_gears(airframe)
    motors = "\n    ".join(
        f'<motor name="motor{i}" site="rotor{i}" gear="{_fmt(gears[i])}"/>' for i in range(N_ROTORS)
    )
    scene_geoms = "\n    ".join(_geometry_xml(layout))
    return f"""<mujoco model="jaxfly_quadrotor">
  <option timestep="{dt}" integrator="RK4" gravity="{_fmt(airframe.gravity)}">
    <flag {flags}/>
  </option>
  <worldbody>
    {scene_geoms}
    <body name="{QUAD_BODY}" pos="0 0 0">
      <freejoint name="root"/>
      <inertial pos="0 0 0" mass="{float(airframe.mass):.17g}"
                diaginertia="{_fmt(airframe.inertia)}"/>
      <geom name="{HULL_GEOM}" type="box" size="{_fmt(hull_half_extents(airframe))}" mass="0"/>
      {sites}
    </body>
  </worldbody>
  <actuator>
    {motors}
  </actuator>
</mujoco>
"""
