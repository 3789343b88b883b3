"""Camera model and camera pose as plain-array pytrees, with D435i defaults.

Frames: the camera optical frame is x right, y down, z forward (RealSense/OpenCV); the body frame
is FLU (x forward, y left, z up); the world frame is ENU (z up). The pose comes in as plain arrays
(position, quaternion wxyz body->world, and a camera->body extrinsic) so that grounding never
depends on who estimates the pose.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
from flax import struct

# One D435i colour stream at 640 x 480 (values read from one unit, see
# ../shared/notes/vln_peers_vlm_mavlink.md section 4); read your own unit's at runtime.
D435I_COLOUR_640X480 = (613.8, 613.9, 317.1, 248.8)
D435I_DEPTH_SCALE_M = 0.001  # z16 units of the D4xx family: 1 mm, 0 = no data
# Intel's datasheet range for D435/D435i stereo depth: ideal 0.3 m to 3 m. Beyond 3 m the RMS error
# (about 2 % at 2 m) grows with the square of the distance, so farther readings are not trusted.
D435I_DEPTH_MIN_M = 0.3
D435I_DEPTH_MAX_M = 3.0

# Optical (x right, y down, z forward) -> body FLU for a camera looking along the body's +x.
FORWARD_CAMERA_ROTATION = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])


@struct.dataclass
class Intrinsics:
    """Pinhole intrinsics in pixels (fx, fy focal lengths; cx, cy principal point)."""

    fx: jnp.ndarray
    fy: jnp.ndarray
    cx: jnp.ndarray
    cy: jnp.ndarray


@struct.dataclass
class CameraPose:
    """Where the camera is: vehicle pose (world ENU) and the camera->body extrinsic.

    Attributes:
        position: (3,) body origin in the world frame [m].
        quaternion: (4,) body->world rotation, (w, x, y, z).
        cam_rotation: (3, 3) rotation taking camera-optical vectors to the body frame.
        cam_translation: (3,) camera origin in the body frame [m].
    """

    position: jnp.ndarray
    quaternion: jnp.ndarray
    cam_rotation: jnp.ndarray
    cam_translation: jnp.ndarray


def make_intrinsics(fx: float, fy: float, cx: float, cy: float) -> Intrinsics:
    """Intrinsics from four numbers; raises ValueError unless the focal lengths are positive."""
    values = np.asarray([fx, fy, cx, cy], dtype=np.float64)
    if not np.all(np.isfinite(values)) or fx <= 0 or fy <= 0:
        raise ValueError(f"intrinsics need finite values and positive fx, fy; got {values}")
    return Intrinsics(*(jnp.float32(x) for x in values))


def d435i_intrinsics(width: int = 640, height: int = 480) -> Intrinsics:
    """The D435i colour intrinsics at 640 x 480, scaled to a ``width`` x ``height`` image.

    Scaling assumes the image is a resize of the 640 x 480 stream (same field of view); for any
    other stream read the intrinsics from the camera.
    """
    fx, fy, cx, cy = D435I_COLOUR_640X480
    sx, sy = width / 640.0, height / 480.0
    return make_intrinsics(fx * sx, fy * sy, (cx + 0.5) * sx - 0.5, (cy + 0.5) * sy - 0.5)


def camera_extrinsic(
    translation: tuple[float, float, float] = (0.0, 0.0, 0.0), pitch_down_rad: float = 0.0
) -> tuple[np.ndarray, np.ndarray]:
    """Camera->body rotation and translation of a forward camera pitched down by an angle.

    Args:
        translation: camera origin in the body frame (FLU) [m].
        pitch_down_rad: downward tilt about the body's y axis (positive looks at the floor).

    Returns:
        (rotation (3, 3), translation (3,)) as float64 numpy arrays.
    """
    c, s = np.cos(pitch_down_rad), np.sin(pitch_down_rad)
    # Pitching the nose down is a positive rotation about body +y (FLU: y points left).
    pitch = np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])
    return pitch @ FORWARD_CAMERA_ROTATION, np.asarray(translation, dtype=np.float64)


def make_camera_pose(
    position: tuple[float, ...] | np.ndarray = (0.0, 0.0, 0.0),
    quaternion: tuple[float, ...] | np.ndarray = (1.0, 0.0, 0.0, 0.0),
    cam_rotation: np.ndarray | None = None,
    cam_translation: tuple[float, ...] | np.ndarray = (0.0, 0.0, 0.0),
) -> CameraPose:
    """A CameraPose from plain arrays; the default is a forward camera at the world origin."""
    rotation = FORWARD_CAMERA_ROTATION if cam_rotation is None else np.asarray(cam_rotation)
    shapes = {
        "position": (np.shape(position), (3,)),
        "quaternion": (np.shape(quaternion), (4,)),
        "cam_rotation": (np.shape(rotation), (3, 3)),
        "cam_translation": (np.shape(cam_translation), (3,)),
    }
    for name, (got, want) in shapes.items():
        if got != want:
            raise ValueError(f"{name} must have shape {want}, got {got}")
    return CameraPose(
        position=jnp.asarray(position, jnp.float32),
        quaternion=jnp.asarray(quaternion, jnp.float32),
        cam_rotation=jnp.asarray(rotation, jnp.float32),
        cam_translation=jnp.asarray(cam_translation, jnp.float32),
    )
