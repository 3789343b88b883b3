"""The camera model: pinhole intrinsics with square pixels, the mount, and the camera pose.

Frames: the camera optical frame is x right, y down, z forward (RealSense/OpenCV); the body frame
is FLU (x forward, y left, z up); the world frame is ENU (z up). Grounding, the occupancy map and
the renderer all take the camera through these types, so they agree on every pixel.

Intrinsics are static (a frozen dataclass: the image size shapes every compiled program); the pose
is a pytree of arrays (it changes every frame and batches with ``vmap``).
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from jaxfly.dynamics.state import rotation_matrix

D435I_DEPTH_SCALE_M = 0.001  # z16 units of the D4xx family: 1 mm, 0 = no data
# Intel's datasheet range for D435/D435i stereo depth: ideal 0.3 m to 3 m. Beyond 3 m the RMS error
# (about 2 % at 2 m) grows with the square of the distance, so farther readings are not trusted.
D435I_DEPTH_MIN_M = 0.3
D435I_DEPTH_MAX_M = 3.0

# Optical (x right, y down, z forward) -> body FLU for a camera looking along the body's +x.
FORWARD_CAMERA_ROTATION = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])


@struct.dataclass
class Intrinsics:
    """Pinhole intrinsics in pixels, square pixels (one focal length).

    A pytree without leaves: every field is static, so a jitted function taking intrinsics
    compiles once per camera and the image size can shape its arrays.

    Attributes:
        width: Image width [px].
        height: Image height [px].
        focal: Focal length [px] (fx = fy).
        cx: Principal point, column [px].
        cy: Principal point, row [px].
    """

    width: int = struct.field(pytree_node=False)
    height: int = struct.field(pytree_node=False)
    focal: float = struct.field(pytree_node=False)
    cx: float = struct.field(pytree_node=False)
    cy: float = struct.field(pytree_node=False)

    def __post_init__(self) -> None:
        if not (isinstance(self.width, int) and isinstance(self.height, int)):
            raise ValueError(
                f"intrinsics width and height must be ints, got {self.width}, {self.height}"
            )
        if self.width <= 0 or self.height <= 0:
            raise ValueError(
                f"intrinsics width and height must be > 0, got {self.width}x{self.height}"
            )
        values = (self.focal, self.cx, self.cy)
        if not all(math.isfinite(float(v)) for v in values) or not self.focal > 0:
            raise ValueError(f"intrinsics need finite values and focal > 0, got {values}")

    @property
    def fx(self) -> float:
        """Horizontal focal length [px] (equal to ``fy``)."""
        return self.focal

    @property
    def fy(self) -> float:
        """Vertical focal length [px] (equal to ``fx``)."""
        return self.focal

    @property
    def hfov_deg(self) -> float:
        """Horizontal field of view [deg]."""
        return math.degrees(2.0 * math.atan(0.5 * self.width / self.focal))

    def scaled(self, factor: float) -> Intrinsics:
        """The same camera at ``factor`` times the resolution: same field of view, square pixels.

        Pixel centres map as ``u' = (u + 0.5) * factor - 0.5``, as a resize of the image does.
        """
        if not factor > 0:
            raise ValueError(f"scale factor must be > 0, got {factor}")
        return Intrinsics(
            width=int(round(self.width * factor)),
            height=int(round(self.height * factor)),
            focal=self.focal * factor,
            cx=(self.cx + 0.5) * factor - 0.5,
            cy=(self.cy + 0.5) * factor - 0.5,
        )

    def strided(self, step: int, margin: int = 0) -> Intrinsics:
        """The camera of every ``step``-th pixel from ``margin`` on: ``u = margin + step * u'``.

        A consumer that reads only those pixels of a frame (EGO's depth fusion reads every
        second one inside a one-pixel margin) sees the same rays in a frame of this camera.

        Raises:
            ValueError: If ``step`` < 1, ``margin`` < 0, or no pixel is left.
        """
        width = len(range(margin, self.width - margin, step)) if step >= 1 else 0
        height = len(range(margin, self.height - margin, step)) if step >= 1 else 0
        if step < 1 or margin < 0 or not (width and height):
            raise ValueError(f"step {step} and margin {margin} leave no pixel of {self}")
        return Intrinsics(
            width=width,
            height=height,
            focal=self.focal / step,
            cx=(self.cx - margin) / step,
            cy=(self.cy - margin) / step,
        )

    def resized(self, width: int, height: int) -> Intrinsics:
        """This camera resized to ``width`` x ``height``; the aspect ratio must be kept.

        Raises:
            ValueError: If the new size changes the aspect ratio (pixels would stop being square:
                use the camera's own mode of that size, e.g. ``D435I_COLOUR_424X240``).
        """
        factor = width / self.width
        if abs(self.height * factor - height) > 1.0:
            raise ValueError(
                f"{width}x{height} changes the aspect ratio of {self.width}x{self.height}; "
                "pick the camera's own mode of that size (see jaxfly.world.camera.PRESETS)"
            )
        return dataclasses.replace(self.scaled(factor), width=width, height=height)


# The D435i's colour and depth streams (values read from one unit: colour 640x480 fx 613.8,
# fy 613.9, principal
# point (317.1, 248.8); depth 640x480 f 382.6, (319.0, 246.3); colour 1280x720 f 920.7; depth
# 848x480 f 424). The 424x240 modes are the 1280x720 colour and 848x480 depth streams at a third
# and a half of their size (their field of view; the principal point at the image centre).
D435I_COLOUR_640X480 = Intrinsics(640, 480, 613.85, 317.1, 248.8)
D435I_DEPTH_640X480 = Intrinsics(640, 480, 382.6, 319.0, 246.3)
D435I_COLOUR_424X240 = Intrinsics(424, 240, 920.7 * 424 / 1280, 211.5, 119.5)
D435I_DEPTH_424X240 = Intrinsics(424, 240, 212.0, 211.5, 119.5)
# The depth camera of EGO-Planner's simulator (its default for the occupancy map).
EGO_DEPTH_640X480 = Intrinsics(640, 480, 387.229248046875, 321.04638671875, 243.44969177246094)
PRESETS: dict[str, Intrinsics] = {
    "d435i_colour_640x480": D435I_COLOUR_640X480,
    "d435i_depth_640x480": D435I_DEPTH_640X480,
    "d435i_colour_424x240": D435I_COLOUR_424X240,
    "d435i_depth_424x240": D435I_DEPTH_424X240,
    "ego_depth_640x480": EGO_DEPTH_640X480,
}


def from_pinhole(width: int, height: int, fx: float, fy: float, cx: float, cy: float) -> Intrinsics:
    """Intrinsics from a camera's reported pinhole model (fx and fy may differ by rounding).

    Raises:
        ValueError: If a value is not finite, a focal length is not positive, or fx and fy differ
            by more than 1 % (non-square pixels: resample the image first).
    """
    values = np.asarray([fx, fy, cx, cy], np.float64)
    if not np.all(np.isfinite(values)) or fx <= 0 or fy <= 0:
        raise ValueError(f"intrinsics need finite values and positive fx, fy; got {values}")
    if abs(fx - fy) > 0.01 * max(fx, fy):
        raise ValueError(
            f"fx {fx} and fy {fy} differ by more than 1 %: jaxfly assumes square pixels; "
            "resample the image to square pixels or use the camera's native mode"
        )
    return Intrinsics(int(width), int(height), float(0.5 * (fx + fy)), float(cx), float(cy))


def d435i_colour(width: int = 640, height: int = 480) -> Intrinsics:
    """The D435i colour camera at ``width`` x ``height``: its 640x480 or 424x240 mode, resized.

    Raises:
        ValueError: If the size is neither 4:3 nor the 424x240 mode's aspect ratio.
    """
    for mode in (D435I_COLOUR_640X480, D435I_COLOUR_424X240):
        if abs(mode.height * width / mode.width - height) <= 1.0:
            return (
                mode
                if (width, height) == (mode.width, mode.height)
                else mode.resized(width, height)
            )
    raise ValueError(
        f"the D435i has no colour mode of the aspect ratio of {width}x{height}; "
        "use 640x480 (4:3) or 424x240 and their multiples"
    )


@dataclasses.dataclass(frozen=True)
class CameraMount:
    """Where the camera sits on the body: an offset (FLU) and a downward pitch.

    Attributes:
        translation: Camera origin in the body frame [m].
        pitch_down_rad: Downward tilt about the body's y axis (positive looks at the floor).
    """

    translation: tuple[float, float, float] = (0.0, 0.0, 0.0)
    pitch_down_rad: float = 0.0

    def rotation(self) -> np.ndarray:
        """Rotation optical -> body (3, 3)."""
        c, s = np.cos(self.pitch_down_rad), np.sin(self.pitch_down_rad)
        # Pitching the nose down is a positive rotation about body +y (FLU: y points left).
        pitch = np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])
        return pitch @ FORWARD_CAMERA_ROTATION


# The mount of the paper's flights as simulated here: the D435i 10 cm ahead of the centre of mass,
# looking 15 degrees down so that referents on the floor 2-4 m ahead are in view at 1.2 m altitude.
VLN_MOUNT = CameraMount(translation=(0.10, 0.0, 0.0), pitch_down_rad=math.radians(15.0))


def camera_extrinsic(
    translation: tuple[float, float, float] = (0.0, 0.0, 0.0), pitch_down_rad: float = 0.0
) -> tuple[np.ndarray, np.ndarray]:
    """Camera->body rotation and translation of a forward camera pitched down by an angle."""
    mount = CameraMount(tuple(float(v) for v in translation), float(pitch_down_rad))
    return mount.rotation(), np.asarray(mount.translation, dtype=np.float64)


@struct.dataclass
class CameraPose:
    """Where the camera is: vehicle pose (world ENU) and the camera->body extrinsic.

    Attributes:
        position: (3,) body origin in the world frame [m].
        quaternion: (4,) body->world rotation, (w, x, y, z).
        cam_rotation: (3, 3) rotation taking camera-optical vectors to the body frame.
        cam_translation: (3,) camera origin in the body frame [m].
    """

    position: jax.Array
    quaternion: jax.Array
    cam_rotation: jax.Array
    cam_translation: jax.Array


def make_camera_pose(
    position: tuple[float, ...] | np.ndarray = (0.0, 0.0, 0.0),
    quaternion: tuple[float, ...] | np.ndarray = (1.0, 0.0, 0.0, 0.0),
    cam_rotation: np.ndarray | None = None,
    cam_translation: tuple[float, ...] | np.ndarray = (0.0, 0.0, 0.0),
) -> CameraPose:
    """A CameraPose from plain arrays; the default is a forward camera at the world origin.

    Non-finite values are kept (a lost odometry fix): grounding rejects such a pose with a reason,
    and :func:`check_pose` refuses it where a frame must be rendered.

    Raises:
        ValueError: If an array has the wrong shape (the message names it).
    """
    rotation = FORWARD_CAMERA_ROTATION if cam_rotation is None else np.asarray(cam_rotation)
    fields = {
        "position": (position, (3,)),
        "quaternion": (quaternion, (4,)),
        "cam_rotation": (rotation, (3, 3)),
        "cam_translation": (cam_translation, (3,)),
    }
    for name, (value, want) in fields.items():
        got = np.shape(value)
        if got != want:
            raise ValueError(f"{name} must have shape {want}, got {got}")
    return CameraPose(
        position=jnp.asarray(position, jnp.float32),
        quaternion=jnp.asarray(quaternion, jnp.float32),
        cam_rotation=jnp.asarray(rotation, jnp.float32),
        cam_translation=jnp.asarray(cam_translation, jnp.float32),
    )


def check_pose(pose: CameraPose) -> CameraPose:
    """Returns ``pose`` if every field is finite and the quaternion is not degenerate.

    Raises:
        ValueError: Naming the first field that is not finite, or a zero quaternion.
    """
    for name in ("position", "quaternion", "cam_rotation", "cam_translation"):
        value = np.asarray(getattr(pose, name), np.float64)
        if not np.all(np.isfinite(value)):
            raise ValueError(f"camera pose {name} is not finite: {value.tolist()}")
    if np.linalg.norm(np.asarray(pose.quaternion, np.float64)) < 1e-6:
        raise ValueError("camera pose quaternion is zero")
    return pose


def mounted_pose(position: jax.Array, quaternion: jax.Array, mount: CameraMount) -> CameraPose:
    """The pose of a mounted camera on a vehicle at ``position``, ``quaternion`` (traceable)."""
    return CameraPose(
        position=jnp.asarray(position, jnp.float32),
        quaternion=jnp.asarray(quaternion, jnp.float32),
        cam_rotation=jnp.asarray(mount.rotation(), jnp.float32),
        cam_translation=jnp.asarray(mount.translation, jnp.float32),
    )


def camera_frame(pose: CameraPose) -> tuple[jax.Array, jax.Array]:
    """Camera origin in the world (3,) and the rotation optical -> world (3, 3)."""
    r_wb = rotation_matrix(pose.quaternion / jnp.linalg.norm(pose.quaternion))
    return pose.position + r_wb @ pose.cam_translation, r_wb @ pose.cam_rotation


def pixel_rays(intrinsics: Intrinsics, dtype: jnp.dtype = jnp.float32) -> jax.Array:
    """Ray of every pixel centre in the optical frame with unit z, shape (H, W, 3).

    With unit optical z the ray parameter of a hit is its z-depth (the RealSense z16 meaning).
    """
    v, u = jnp.meshgrid(
        jnp.arange(intrinsics.height, dtype=dtype),
        jnp.arange(intrinsics.width, dtype=dtype),
        indexing="ij",
    )
    return jnp.stack(
        [
            (u - intrinsics.cx) / intrinsics.focal,
            (v - intrinsics.cy) / intrinsics.focal,
            jnp.ones_like(u),
        ],
        axis=-1,
    )
