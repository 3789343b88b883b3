"""Reading RGB and depth images from disk and encoding frames for a VLM request.

Depth files follow the RealSense convention: a 16-bit PNG in depth units (1 mm on the D4xx family)
with 0 = no data, or a ``.npy`` float array in metres (0 or NaN = no data).
"""

from __future__ import annotations

import base64
import os

import cv2
import numpy as np

from jaxfly.world.camera import D435I_DEPTH_SCALE_M


def check_rgb(image: np.ndarray) -> np.ndarray:
    """Returns ``image`` if it is an (H, W, 3) uint8 array, else raises ValueError."""
    image = np.asarray(image)
    if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
        raise ValueError(f"an RGB frame must be (H, W, 3) uint8, got {image.shape} {image.dtype}")
    return image


def load_rgb(path: str | os.PathLike) -> np.ndarray:
    """Reads a colour image file (any format OpenCV reads) as (H, W, 3) uint8 RGB."""
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise FileNotFoundError(f"no image at {path}")
    bgr = cv2.imread(path, cv2.IMREAD_COLOR)
    if bgr is None:
        raise ValueError(f"{path} is not an image OpenCV can read")
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


def load_depth(path: str | os.PathLike, depth_scale_m: float = D435I_DEPTH_SCALE_M) -> np.ndarray:
    """Reads a depth image as float32 metres with NaN where there is no data.

    Args:
        path: a 16-bit single-channel PNG in depth units (0 = invalid), or a ``.npy`` in metres.
        depth_scale_m: metres per PNG unit (RealSense D4xx: 0.001).

    Returns:
        (H, W) float32 depth [m].
    """
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise FileNotFoundError(f"no depth image at {path}")
    if path.endswith(".npy"):
        depth = np.load(path, allow_pickle=False).astype(np.float32)
        if depth.ndim != 2:
            raise ValueError(f"{path}: depth .npy must be 2-D metres, got shape {depth.shape}")
        return np.where(depth > 0, depth, np.nan).astype(np.float32)
    raw = cv2.imread(path, cv2.IMREAD_UNCHANGED)
    if raw is None:
        raise ValueError(f"{path} is not an image OpenCV can read")
    if raw.ndim != 2 or raw.dtype != np.uint16:
        raise ValueError(
            f"{path}: depth PNG must be 16-bit single channel (RealSense z16), got "
            f"{raw.dtype} with shape {raw.shape}; save metres as .npy instead"
        )
    depth = raw.astype(np.float32) * np.float32(depth_scale_m)
    return np.where(raw > 0, depth, np.nan).astype(np.float32)


def save_depth_png(
    path: str | os.PathLike, depth_m: np.ndarray, depth_scale_m: float = 0.001
) -> None:
    """Writes metres as a RealSense-style 16-bit PNG (NaN and <= 0 become 0 = invalid)."""
    units = np.where(np.isfinite(depth_m) & (depth_m > 0), depth_m / depth_scale_m, 0.0)
    if not cv2.imwrite(os.fspath(path), np.clip(np.round(units), 0, 65535).astype(np.uint16)):
        raise ValueError(f"could not write {path}")


def encode_jpeg(image: np.ndarray, quality: int = 90, max_side: int | None = None) -> bytes:
    """JPEG bytes of an RGB frame, optionally downscaled so its long side is ``max_side``.

    Downscaling is the main latency knob of a VLM query (fewer image tokens to prefill).
    """
    image = check_rgb(image)
    if max_side is not None and max(image.shape[:2]) > max_side:
        scale = max_side / max(image.shape[:2])
        size = (max(1, round(image.shape[1] * scale)), max(1, round(image.shape[0] * scale)))
        # INTER_AREA avoids aliasing for strong reductions but is ~6x slower than bilinear on
        # non-integer ratios; down to half size bilinear loses nothing a VLM would notice.
        interpolation = cv2.INTER_AREA if scale < 0.5 else cv2.INTER_LINEAR
        image = cv2.resize(image, size, interpolation=interpolation)
    ok, buffer = cv2.imencode(
        ".jpg", cv2.cvtColor(image, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, int(quality)]
    )
    if not ok:
        raise ValueError("JPEG encoding failed")
    return buffer.tobytes()


def jpeg_base64(image: np.ndarray, quality: int = 90, max_side: int | None = None) -> str:
    """Base64 text of the JPEG of an RGB frame (Ollama's ``images`` entries)."""
    return base64.b64encode(encode_jpeg(image, quality, max_side)).decode("ascii")
