"""Camera sources of the onboard runtime: simulated, recorded (replay), or a RealSense D435i.

Every source returns :class:`Frame`: RGB, depth in metres aligned to the RGB image (NaN = no data),
the colour intrinsics and the capture time. The runtime pairs each frame with the vehicle pose
from the bridge at that time.

- ``sim``: the JAX camera and D435i depth model of :mod:`jaxfly.world`, rendered from the
  vehicle's pose (from telemetry). It returns the referent's segmentation as well (the oracle
  grounder needs it), and optionally the D435i's depth defects.
- ``replay:DIR``: ``DIR/frames.jsonl``, one JSON object per frame (``t``, ``rgb``, ``depth``,
  ``intrinsics`` ``[fx, fy, cx, cy]``, optional ``segmentation``), with files relative to DIR. This
  is the format :class:`FrameRecorder` writes, so every flight can be replayed.
- ``realsense``: pyrealsense2 with depth aligned to colour (640 x 480 at 30 Hz; the intrinsics and
  depth scale are read from the device). pyrealsense2 is imported only here.
"""

from __future__ import annotations

import json
import os
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any, NamedTuple

import cv2
import jax
import numpy as np

from jaxfly.grounding.imageio import load_depth, load_rgb, save_depth_png
from jaxfly.world.camera import camera_extrinsic, d435i_colour, from_pinhole, make_camera_pose
from jaxfly.world.depth_model import IDEAL, DepthModel, sensed_numpy
from jaxfly.world.rooms import Upright, cylinder_room
from jaxfly.world.scene import Scene, class_id, class_mask

PoseFn = Callable[[], tuple[np.ndarray, np.ndarray]]  # () -> (position ENU, quaternion wxyz)


class Frame(NamedTuple):
    """One RGB-D frame.

    Attributes:
        t: Capture time (``time.monotonic``) [s].
        rgb: (H, W, 3) uint8.
        depth: (H, W) float32 metres aligned to ``rgb``, NaN where there is no data.
        intrinsics: ``jaxfly.world.camera.Intrinsics`` of the colour image.
        segmentation: (H, W) bool mask of the referent (simulation and labelled replays only).
    """

    t: float
    rgb: np.ndarray
    depth: np.ndarray
    intrinsics: Any
    segmentation: np.ndarray | None = None


class SimCamera:
    """The simulated D435i over a :class:`jaxfly.world.scene.Scene`, from the vehicle's pose."""

    def __init__(
        self,
        pose_fn: PoseFn,
        scene: Scene | None = None,
        width: int = 320,
        height: int = 240,
        defects: bool = True,
        seed: int = 0,
        extrinsic: tuple[np.ndarray, np.ndarray] | None = None,
        referent: str = "trash bin",
    ) -> None:
        """Sets up the camera.

        Args:
            pose_fn: Returns the vehicle pose (ENU position, body-to-world quaternion) now.
            scene: The scene (default: :func:`default_scene`, a trash bin 2.6 m ahead).
            width: Image width [px] (the D435i's 640 x 480 field of view at half resolution by
                default: grounding uses 3 x 3 cells, the map 0.1 m voxels, neither needs more).
            height: Image height [px].
            defects: Apply the D435i's depth model (holes, noise, shadows).
            seed: Seed of the depth model's random stream.
            extrinsic: (camera->body rotation, translation); default a forward camera.
            referent: Class whose pixels form the segmentation (for the oracle grounder).
        """
        self.scene = scene if scene is not None else default_scene()
        self.width, self.height = width, height
        self.intrinsics = d435i_colour(width, height)
        self.extrinsic = extrinsic if extrinsic is not None else camera_extrinsic()
        self._pose_fn = pose_fn
        self._model = DepthModel() if defects else IDEAL
        self._key = jax.random.key(seed)
        class_id(referent)  # an unknown class name fails here, listing the known ones
        self._referent = referent
        # Compile the renderer now, not in the first read: a frame must not age while it compiles.
        sensed_numpy(self._key, self.scene, make_camera_pose(), self.intrinsics, self._model)

    def read(self) -> Frame | None:
        """Renders the view from the current pose."""
        t = time.monotonic()
        position, quaternion = self._pose_fn()
        pose = make_camera_pose(position, quaternion, *self.extrinsic)
        self._key, key = jax.random.split(self._key)
        depth, instance, rgb = sensed_numpy(key, self.scene, pose, self.intrinsics, self._model)
        depth = np.where(np.isfinite(depth) & (depth > 0), depth, np.nan).astype(np.float32)
        segmentation = np.asarray(class_mask(self.scene, instance, self._referent))
        return Frame(t, rgb, depth, self.intrinsics, segmentation)

    def close(self) -> None:
        """Nothing to release."""


def default_scene() -> Scene:
    """The simulated flight volume: a trash bin (the referent) and a chair, 2-3 m ahead."""
    return cylinder_room(
        [
            Upright(2.6, 0.4, 0.22, 0.7, "trash bin", (0.16, 0.55, 0.24)),
            Upright(2.2, -1.0, 0.3, 0.9, "chair", (0.59, 0.24, 0.16)),
        ]
    )


class ReplayCamera:
    """Frames recorded in ``DIR/frames.jsonl`` (the :class:`FrameRecorder` format)."""

    def __init__(self, directory: str | os.PathLike, realtime: bool = True) -> None:
        """Opens a recording.

        Args:
            directory: The recording.
            realtime: Pace frames by their recorded time stamps (else as fast as read).

        Raises:
            FileNotFoundError: If ``DIR/frames.jsonl`` is missing.
            ValueError: If it holds no frame or a line is malformed.
        """
        self.directory = Path(directory)
        index = self.directory / "frames.jsonl"
        if not index.is_file():
            raise FileNotFoundError(
                f"no frames.jsonl in {self.directory}: a replay needs a recording made by "
                "`jaxfly onboard --record-frames` (or the same format)"
            )
        self._entries = [_parse_entry(line, n) for n, line in enumerate(index.open(), 1)
                         if line.strip()]  # fmt: skip
        if not self._entries:
            raise ValueError(f"{index} holds no frame")
        self._next = 0
        self._realtime = realtime
        self._start: tuple[float, float] | None = None

    def read(self) -> Frame | None:
        """The next frame, or None at the end of the recording."""
        if self._next >= len(self._entries):
            return None
        entry = self._entries[self._next]
        self._next += 1
        now = time.monotonic()
        if self._start is None:
            self._start = (now, entry["t"])
        elif self._realtime:
            delay = (entry["t"] - self._start[1]) - (now - self._start[0])
            if delay > 0:
                time.sleep(min(delay, 5.0))
        rgb = load_rgb(self.directory / entry["rgb"])
        depth = load_depth(self.directory / entry["depth"])
        seg = None
        if entry.get("segmentation"):
            seg = np.load(self.directory / entry["segmentation"], allow_pickle=False).astype(bool)
        return Frame(
            time.monotonic(),
            rgb,
            depth,
            from_pinhole(depth.shape[1], depth.shape[0], *entry["intrinsics"]),
            seg,
        )

    def close(self) -> None:
        """Nothing to release."""


def _parse_entry(line: str, number: int) -> dict[str, Any]:
    try:
        entry = json.loads(line)
        float(entry["t"])
        str(entry["rgb"]), str(entry["depth"])
        if len(entry["intrinsics"]) != 4:
            raise ValueError("intrinsics must be [fx, fy, cx, cy]")
    except (ValueError, KeyError, TypeError) as err:
        raise ValueError(f"frames.jsonl line {number}: {err}") from err
    return entry


class FrameRecorder:
    """Writes frames as a replayable recording (PNG colour, 16-bit PNG depth in mm)."""

    def __init__(self, directory: str | os.PathLike) -> None:
        self.directory = Path(directory)
        self.directory.mkdir(parents=True, exist_ok=True)
        self._index = (self.directory / "frames.jsonl").open("a")
        self._count = 0
        self._lock = threading.Lock()

    def write(self, frame: Frame) -> None:
        """Appends one frame."""
        with self._lock:
            n = self._count
            self._count += 1
        rgb_name, depth_name = f"rgb_{n:06d}.png", f"depth_{n:06d}.png"
        cv2.imwrite(str(self.directory / rgb_name), cv2.cvtColor(frame.rgb, cv2.COLOR_RGB2BGR))
        save_depth_png(self.directory / depth_name, frame.depth)
        entry: dict[str, Any] = {
            "t": frame.t,
            "rgb": rgb_name,
            "depth": depth_name,
            "intrinsics": [float(np.asarray(getattr(frame.intrinsics, k))) for k in
                           ("fx", "fy", "cx", "cy")],
        }  # fmt: skip
        if frame.segmentation is not None:
            entry["segmentation"] = f"seg_{n:06d}.npy"
            np.save(self.directory / entry["segmentation"], frame.segmentation)
        with self._lock:
            self._index.write(json.dumps(entry) + "\n")
            self._index.flush()

    def close(self) -> None:
        """Closes the index."""
        self._index.close()


class RealSenseCamera:
    """An Intel RealSense (D435i) through pyrealsense2, depth aligned to colour."""

    def __init__(self, width: int = 640, height: int = 480, fps: int = 30) -> None:
        """Starts the pipeline.

        Raises:
            ValueError: If pyrealsense2 is missing or no device starts.
        """
        try:
            import pyrealsense2 as rs  # optional: only with a RealSense attached
        except ImportError as err:
            raise ValueError(
                "--camera realsense needs pyrealsense2: `pip install pyrealsense2` (x86/arm64), "
                "or on a Jetson a build with the RSUSB backend"
            ) from err
        self._rs = rs
        self._pipeline = rs.pipeline()
        config = rs.config()
        config.enable_stream(rs.stream.depth, width, height, rs.format.z16, fps)
        config.enable_stream(rs.stream.color, width, height, rs.format.rgb8, fps)
        try:
            profile = self._pipeline.start(config)
        except RuntimeError as err:
            raise ValueError(f"no RealSense camera could be started: {err}") from err
        self._depth_scale = profile.get_device().first_depth_sensor().get_depth_scale()
        self._align = rs.align(rs.stream.color)
        color = profile.get_stream(rs.stream.color).as_video_stream_profile().get_intrinsics()
        self.intrinsics = from_pinhole(
            color.width, color.height, color.fx, color.fy, color.ppx, color.ppy
        )

    def read(self) -> Frame | None:
        """The next aligned frame pair (None if the camera stopped delivering)."""
        try:
            frames = self._align.process(self._pipeline.wait_for_frames(timeout_ms=1000))
        except RuntimeError:
            return None
        depth_frame, color_frame = frames.get_depth_frame(), frames.get_color_frame()
        if not depth_frame or not color_frame:
            return None
        raw = np.asanyarray(depth_frame.get_data())
        depth = np.where(raw > 0, raw * np.float32(self._depth_scale), np.nan).astype(np.float32)
        rgb = np.ascontiguousarray(np.asanyarray(color_frame.get_data()))
        return Frame(time.monotonic(), rgb, depth, self.intrinsics)

    def close(self) -> None:
        """Stops the pipeline."""
        self._pipeline.stop()


def open_camera(
    spec: str, pose_fn: PoseFn, seed: int = 0
) -> SimCamera | ReplayCamera | RealSenseCamera:
    """Opens ``sim``, ``realsense`` or ``replay:DIR``.

    Raises:
        ValueError: For an unknown spec (or a source that cannot start).
    """
    if spec == "sim":
        return SimCamera(pose_fn, seed=seed)
    if spec == "realsense":
        return RealSenseCamera()
    if spec.startswith("replay:") and len(spec) > len("replay:"):
        return ReplayCamera(spec.removeprefix("replay:"))
    raise ValueError(f"unknown camera {spec!r}; use sim, realsense or replay:DIR")
