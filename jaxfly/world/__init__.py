"""The world the stack flies in: one semantic scene type, scene generators and the RGB-D camera.

On the bottom floor beside :mod:`jaxfly.dynamics` (it imports only jax, numpy and dynamics types):
the planner rasterises its scenes, grounding reads its camera model, the simulator collides with
it and renders it, and MuJoCo loads its MJCF export. See docs/world.md.

Typical use::

    layout = layouts.generate("lab", jax.random.key(0))
    pose = camera.mounted_pose(position, quaternion, camera.VLN_MOUNT)
    frame = jax.jit(rendering.render, static_argnums=(2, 3))(layout.scene, pose, intrinsics, cfg)
    depth = depth_model.sense_depth(key, frame, layout.scene, intrinsics)
"""

from jaxfly.world.camera import (
    D435I_COLOUR_424X240,
    D435I_COLOUR_640X480,
    D435I_DEPTH_424X240,
    D435I_DEPTH_640X480,
    VLN_MOUNT,
    CameraMount,
    CameraPose,
    Intrinsics,
    d435i_colour,
    from_pinhole,
    make_camera_pose,
    mounted_pose,
)
from jaxfly.world.depth_model import DepthModel, sense_depth
from jaxfly.world.geometry import collides, distances, rasterize, raycast, signed_distance
from jaxfly.world.layouts import GENERATORS, LabSpec, Layout, generate, generator
from jaxfly.world.rendering import Frame, RenderConfig, render, render_depth
from jaxfly.world.scene import CLASSES, REFERENTS, Capacity, Scene, class_id, make_scene

__all__ = [
    "CLASSES",
    "D435I_COLOUR_424X240",
    "D435I_COLOUR_640X480",
    "D435I_DEPTH_424X240",
    "D435I_DEPTH_640X480",
    "GENERATORS",
    "REFERENTS",
    "VLN_MOUNT",
    "CameraMount",
    "CameraPose",
    "Capacity",
    "DepthModel",
    "Frame",
    "Intrinsics",
    "LabSpec",
    "Layout",
    "RenderConfig",
    "Scene",
    "class_id",
    "collides",
    "d435i_colour",
    "distances",
    "from_pinhole",
    "generate",
    "generator",
    "make_camera_pose",
    "make_scene",
    "mounted_pose",
    "rasterize",
    "raycast",
    "render",
    "render_depth",
    "sense_depth",
    "signed_distance",
]
