"""MuJoCo's renderer for single episodes: an RGB a VLM can read, from the same pose and intrinsics.

MuJoCo reads ``MUJOCO_GL`` once, when it is first imported: start the process with
``MUJOCO_GL=egl`` (GPU or Mesa's EGL) or ``MUJOCO_GL=osmesa`` (software) where there is no display.
Where no OpenGL context can be made, :class:`MujocoCamera` raises :class:`GLUnavailable` with what
to install, and :func:`vlm_rgb` falls back to the JAX camera's RGB (:mod:`jaxfly.world.rendering`).

The camera's vertical field of view is the intrinsics'; MuJoCo centres the principal point, so
the image is shifted from the pinhole model by ``cx - (width - 1) / 2`` pixels (a few pixels on
the D435i presets).
"""

from __future__ import annotations

import math
import os
import warnings

import mujoco
import numpy as np

from jaxfly.world.camera import CameraPose, Intrinsics, camera_frame, check_pose
from jaxfly.world.mjcf import mujoco_camera_quat, scene_mjcf
from jaxfly.world.rendering import RenderConfig, render_numpy
from jaxfly.world.scene import Scene

GL_HELP = (
    "MuJoCo could not create an OpenGL context (MUJOCO_GL={gl!r}: {err}). Without a display, "
    "install EGL (Debian: apt-get install libegl1 libgl1-mesa-dri) and start with MUJOCO_GL=egl, "
    "or OSMesa (apt-get install libosmesa6) with MUJOCO_GL=osmesa; set it before anything imports "
    "mujoco. jaxfly.world.rendering.render gives the JAX camera's RGB meanwhile."
)


class GLUnavailable(RuntimeError):
    """No OpenGL context could be made for MuJoCo's renderer (the message says what to install)."""


class MujocoCamera:
    """MuJoCo's renderer over one scene's MJCF export, posed like the JAX camera (impure I/O)."""

    def __init__(self, scene: Scene, intrinsics: Intrinsics) -> None:
        """Builds the model and the renderer.

        Raises:
            GLUnavailable: If no OpenGL context can be made.
        """
        self.intrinsics = intrinsics
        fovy = math.degrees(2.0 * math.atan(0.5 * intrinsics.height / intrinsics.focal))
        self.export = scene_mjcf(scene, fovy_deg=fovy)
        self.model = mujoco.MjModel.from_xml_string(self.export.xml)
        self.model.vis.global_.offwidth = max(intrinsics.width, 1)
        self.model.vis.global_.offheight = max(intrinsics.height, 1)
        self.data = mujoco.MjData(self.model)
        try:
            self.renderer = mujoco.Renderer(self.model, intrinsics.height, intrinsics.width)
        except Exception as err:  # mujoco and PyOpenGL raise several types for one cause
            raise GLUnavailable(
                GL_HELP.format(gl=os.environ.get("MUJOCO_GL", ""), err=err)
            ) from err

    def _pose(self, pose: CameraPose) -> None:
        origin, r_wc = (np.asarray(a, np.float64) for a in camera_frame(check_pose(pose)))
        self.model.cam_pos[0] = origin
        self.model.cam_quat[0] = mujoco_camera_quat(r_wc)
        mujoco.mj_kinematics(self.model, self.data)
        mujoco.mj_camlight(self.model, self.data)

    def rgb(self, pose: CameraPose) -> np.ndarray:
        """The (H, W, 3) uint8 image from ``pose``."""
        self._pose(pose)
        self.renderer.disable_segmentation_rendering()
        self.renderer.update_scene(self.data, camera="camera")
        return self.renderer.render().copy()

    def instances(self, pose: CameraPose) -> np.ndarray:
        """The (H, W) instance id of every pixel (-1 where no geom is seen)."""
        self._pose(pose)
        self.renderer.enable_segmentation_rendering()
        self.renderer.update_scene(self.data, camera="camera")
        ids = self.renderer.render()[..., 0].astype(np.int64)
        self.renderer.disable_segmentation_rendering()
        return np.where(ids >= 0, self.export.geom_instance[np.clip(ids, 0, None)], -1)

    def close(self) -> None:
        """Releases the OpenGL context."""
        self.renderer.close()


def vlm_rgb(scene: Scene, pose: CameraPose, intrinsics: Intrinsics) -> tuple[np.ndarray, str]:
    """An RGB for a VLM: MuJoCo's renderer where OpenGL works, else the JAX camera's (warned).

    Returns:
        (image (H, W, 3) uint8, which renderer made it: ``"mujoco"`` or ``"jax"``).
    """
    try:
        camera = MujocoCamera(scene, intrinsics)
    except GLUnavailable as err:
        warnings.warn(str(err), stacklevel=2)
        return render_numpy(scene, pose, intrinsics, RenderConfig(rgb=True))[2], "jax"
    try:
        return camera.rgb(pose), "mujoco"
    finally:
        camera.close()
