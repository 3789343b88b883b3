"""External pose (motion capture, VIO) for PX4's EKF2: ODOMETRY or VISION_POSITION_ESTIMATE.

Built from jaxfly's ENU/FLU values through :mod:`jaxfly.hw.frames`. ODOMETRY carries the frame
``frame_id``: ``MAV_FRAME_LOCAL_FRD`` for vision, whose heading need not be north, or
``MAV_FRAME_LOCAL_NED`` for a north-aligned mocap. Its child frame is ``MAV_FRAME_BODY_FRD``, and
its velocity is in the body frame, as MAVLink defines it. Unknown velocity, rates and covariances
are NaN, MAVLink's "unknown". VISION_POSITION_ESTIMATE has position and Euler angles only. Stream
either at 30-50 Hz.
"""

from __future__ import annotations

import math
import time
from typing import Any

import numpy as np

from jaxfly.hw import frames, px4
from jaxfly.hw.endpoint import MavEndpoint
from jaxfly.hw.telemetry import rotation_matrix

UNKNOWN_COVARIANCE = [math.nan] + [0.0] * 20
POSE_MESSAGES = ("odometry", "vision")


def encode_external_pose(
    endpoint: MavEndpoint,
    position: Any,
    quaternion: Any,
    velocity: Any | None = None,
    angular_velocity: Any | None = None,
    message: str = "odometry",
    frame_id: int = px4.MAV_FRAME_LOCAL_FRD,
) -> Any:
    """The pymavlink message for an ENU/FLU pose (see the module docstring).

    Raises:
        ValueError: For a non-finite position or an unknown message.
    """
    if message not in POSE_MESSAGES:
        raise ValueError(f"unknown external pose message {message!r}; use odometry or vision")
    p = frames.enu_to_ned(position)
    if not np.all(np.isfinite(p)):
        raise ValueError(f"external pose must be finite, got {position}")
    q = frames.quaternion_enu_flu_to_ned_frd(quaternion)
    usec = int(time.monotonic() * 1e6)
    if message == "vision":
        return endpoint.encode("vision_position_estimate", usec, *p, *frames.quaternion_to_euler(q))
    nan3 = np.full(3, np.nan)
    v_world = nan3 if velocity is None else frames.enu_to_ned(velocity)
    v_body = rotation_matrix(q).T @ v_world
    w = nan3 if angular_velocity is None else frames.flu_to_frd(angular_velocity)
    cov = UNKNOWN_COVARIANCE
    return endpoint.encode(
        "odometry", usec, frame_id, px4.MAV_FRAME_BODY_FRD, *p, q, *v_body, *w, cov, cov
    )
