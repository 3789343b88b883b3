"""MJCF generation: one quadrotor free body (from an :class:`Airframe`) in a :class:`Scene`.

The four rotors are site actuators (``<motor site=... gear=...>``) whose sites sit at the rotor
hubs with the body's orientation, so each actuator applies its thrust along the rotor's thrust
direction *in the body frame* and its reaction torque ``k * torque_direction``; MuJoCo adds the
moment arm ``r x f`` itself. ``ctrl`` is therefore the rotor thrust in newtons. Motor lag and the
thrust curve live outside MuJoCo (see :mod:`jaxfly.dynamics.mjx_backend`), since MuJoCo's
actuator gains are affine and its filters symmetric.
"""

from __future__ import annotations

import numpy as np

from jaxfly.dynamics.airframe import N_ROTORS, Airframe
from jaxfly.dynamics.scene import Scene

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


def _scene_xml(scene: Scene) -> list[str]:
    lines = []
    if scene.floor_z is not None:
        lines.append(f'<geom name="floor" type="plane" size="0 0 0.05" pos="0 0 {scene.floor_z}"/>')
    for i, box in enumerate(scene.boxes):
        lines.append(
            f'<geom name="box{i}" type="box" pos="{_fmt(box.center)}" '
            f'size="{_fmt(box.half_extents)}"/>'
        )
    for i, cap in enumerate(scene.capsules):
        half = 0.5 * cap.height
        x, y, z0 = cap.base
        lines.append(
            f'<geom name="capsule{i}" type="capsule" size="{cap.radius} {half}" '
            f'pos="{_fmt((x, y, z0 + half))}"/>'
        )
    for i, sphere in enumerate(scene.spheres):
        lines.append(
            f'<geom name="sphere{i}" type="sphere" size="{sphere.radius}" '
            f'pos="{_fmt(sphere.center)}"/>'
        )
    return lines


def build_mjcf(airframe: Airframe, scene: Scene, dt: float) -> str:
    """MJCF text of one quadrotor in a scene.

    Args:
        airframe: A single airframe (a batch's per-world values are written into the compiled
            model later; this one shapes the template).
        scene: Static geometry; contacts are disabled when it has none.
        dt: Integration step [s] (RK4).

    Returns:
        The MJCF XML string.
    """
    if airframe.batch_shape:
        raise ValueError("build_mjcf needs a single airframe; batch values are set per world")
    contact = "enable" if scene.has_geometry else "disable"
    sites = "\n      ".join(
        f'<site name="rotor{i}" pos="{_fmt(airframe.rotor_positions[i])}" size="0.005"/>'
        for i in range(N_ROTORS)
    )
    gears = rotor_gears(airframe)
    motors = "\n    ".join(
        f'<motor name="motor{i}" site="rotor{i}" gear="{_fmt(gears[i])}"/>' for i in range(N_ROTORS)
    )
    scene_geoms = "\n    ".join(_scene_xml(scene))
    return f"""<mujoco model="jaxfly_quadrotor">
  <option timestep="{dt}" integrator="RK4" gravity="{_fmt(airframe.gravity)}">
    <flag contact="{contact}"/>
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
