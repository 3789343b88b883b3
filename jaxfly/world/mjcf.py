"""MJCF export of a scene, so MuJoCo (its renderer, ``mj_ray``, ``mjx.ray``) sees the same world.

Every real primitive becomes a static geom of the world body with its instance's colour as a
material (one per instance); masked rows are left out. ``geom_instance`` maps MuJoCo geom ids back
to instance ids (for segmentation from ``mj_ray`` or the renderer's segmentation mode). A fixed
camera named ``camera`` is added for :mod:`jaxfly.world.mj_render`; move it by writing the model's
``cam_pos``/``cam_quat``.

``mjx.ray`` skips cylinder geoms; :func:`scene_mjcf` can write vertical cylinders as boxes'
circumscribing capsules instead (``cylinders_as="capsule"``), which MJX casts.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax
import numpy as np

from jaxfly.dynamics.geometry import Geometry, layout_from_rows
from jaxfly.world.scene import CLASSES, Scene


class Export(NamedTuple):
    """An MJCF document and the instance id of each geom it defines (in geom id order)."""

    xml: str
    geom_instance: np.ndarray


def _f(values: np.ndarray | list[float]) -> str:
    return " ".join(f"{float(v):.6g}" for v in values)


def scene_mjcf(
    scene: Scene,
    fovy_deg: float = 45.0,
    cylinders_as: str = "cylinder",
    model_name: str = "jaxfly_scene",
) -> Export:
    """The MJCF of one scene (not batched).

    Args:
        scene: The scene.
        fovy_deg: Vertical field of view of the camera named ``camera``.
        cylinders_as: ``"cylinder"`` (exact) or ``"capsule"`` (for ``mjx.ray``, which skips
            cylinders; the capsule's hemispheres end at the cylinder's flat ends).
        model_name: The model's name.

    Raises:
        ValueError: For a batched scene or an unknown ``cylinders_as``.
    """
    if scene.cylinders.ndim != 2:
        raise ValueError("scene_mjcf takes one scene; index a batched scene first")
    if cylinders_as not in ("cylinder", "capsule"):
        raise ValueError(f"cylinders_as must be 'cylinder' or 'capsule', got {cylinders_as!r}")
    s = jax.device_get(scene)
    materials, geoms, owners = [], [], []
    for i in np.nonzero(np.asarray(s.instance_mask))[0]:
        rgb = np.asarray(s.instance_colour[i])
        materials.append(f'    <material name="inst{i}" rgba="{_f(rgb)} 1" specular="0.1"/>')
    for k in np.nonzero(np.asarray(s.cylinder_mask))[0]:
        x, y, r, z0, z1 = np.asarray(s.cylinders[k], np.float64)
        inst = int(s.cylinder_instance[k])
        centre = _f([x, y, 0.5 * (z0 + z1)])
        if cylinders_as == "capsule":
            # A capsule inside the same height: end spheres of radius r centred r inside the ends.
            size = _f([r, max(0.5 * (z1 - z0) - r, 1e-4)])
            geoms.append((f'type="capsule" pos="{centre}" size="{size}"', inst))
        else:
            size = _f([r, 0.5 * (z1 - z0)])
            geoms.append((f'type="cylinder" pos="{centre}" size="{size}"', inst))
    for k in np.nonzero(np.asarray(s.box_mask))[0]:
        cx, cy, cz, hx, hy, hz, yaw = np.asarray(s.boxes[k], np.float64)
        quat = [math.cos(0.5 * yaw), 0.0, 0.0, math.sin(0.5 * yaw)]
        geoms.append(
            (
                f'type="box" pos="{_f([cx, cy, cz])}" size="{_f([hx, hy, hz])}" quat="{_f(quat)}"',
                int(s.box_instance[k]),
            )
        )
    for k in np.nonzero(np.asarray(s.capsule_mask))[0]:
        row = np.asarray(s.capsules[k], np.float64)
        geoms.append(
            (
                f'type="capsule" fromto="{_f(row[:6])}" size="{_f([row[6]])}"',
                int(s.capsule_instance[k]),
            )
        )
    lines = []
    for n, (body, inst) in enumerate(geoms):
        cls = CLASSES[int(s.instance_class[inst])].replace(" ", "_")
        name = f"g{n}_{cls}_i{inst}"
        lines.append(f'    <geom name="{name}" {body} material="inst{inst}" contype="1"/>')
        owners.append(inst)
    xml = "\n".join(
        [
            f'<mujoco model="{model_name}">',
            '  <visual><global offwidth="1280" offheight="960"/>',
            '    <headlight ambient="0.35 0.35 0.35" diffuse="0.6 0.6 0.6"/></visual>',
            "  <asset>",
            *materials,
            "  </asset>",
            "  <worldbody>",
            '    <light directional="true" pos="0 0 3" dir="0.35 -0.25 -0.9"/>',
            f'    <camera name="camera" pos="0 0 1" quat="1 0 0 0" fovy="{fovy_deg:.6g}"/>',
            *lines,
            "  </worldbody>",
            "</mujoco>",
        ]
    )
    return Export(xml, np.asarray(owners, np.int32))


def mujoco_camera_quat(r_world_optical: np.ndarray) -> np.ndarray:
    """MuJoCo camera quaternion (w, x, y, z) for an optical frame (x right, y down, z forward).

    A MuJoCo camera looks along its -z with y up, so its frame is the optical one with y and z
    flipped.
    """
    r = np.asarray(r_world_optical, np.float64) @ np.diag([1.0, -1.0, -1.0])
    w = math.sqrt(max(0.0, 1.0 + r[0, 0] + r[1, 1] + r[2, 2])) / 2.0
    if w > 1e-6:
        return np.array(
            [
                w,
                (r[2, 1] - r[1, 2]) / (4 * w),
                (r[0, 2] - r[2, 0]) / (4 * w),
                (r[1, 0] - r[0, 1]) / (4 * w),
            ]
        )
    # 180-degree rotations: take the largest diagonal term.
    i = int(np.argmax(np.diag(r)))
    j, k = (i + 1) % 3, (i + 2) % 3
    v = math.sqrt(max(0.0, 1.0 + r[i, i] - r[j, j] - r[k, k])) / 2.0
    q = np.zeros(4)
    q[1 + i] = v
    q[0] = (r[k, j] - r[j, k]) / (4 * v)
    q[1 + j] = (r[j, i] + r[i, j]) / (4 * v)
    q[1 + k] = (r[k, i] + r[i, k]) / (4 * v)
    return q


def dynamics_geometry(scene: Scene, floor_z: float | None = None) -> Geometry:
    """The scene as the MJX backend's obstacle layout (one per world for a batched scene).

    Every primitive row and mask carries over (the room's floor, walls and ceiling are boxes);
    ``floor_z`` adds MuJoCo's floor plane as well.
    """
    s = jax.device_get(scene)
    return layout_from_rows(
        s.cylinders, s.cylinder_mask, s.boxes, s.box_mask, s.capsules, s.capsule_mask, floor_z
    )
