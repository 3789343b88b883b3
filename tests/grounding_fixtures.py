"""Shared helpers for the grounding tests (kept out of conftest.py, which belongs to the lead)."""

from __future__ import annotations

import numpy as np

from jaxfly.world.camera import camera_extrinsic, d435i_colour, make_camera_pose
from jaxfly.world.rendering import render_numpy
from jaxfly.world.rooms import FIRST_OBJECT, Upright, cylinder_room


def bin_frame(width: int = 160, height: int = 120, x: float = 2.5, y: float = 0.0):
    """A trash bin on the floor in front of a forward camera 1 m up, pitched down 15 deg."""
    intrinsics = d435i_colour(width, height)
    rotation, translation = camera_extrinsic((0.0, 0.0, 0.0), np.deg2rad(15.0))
    pose = make_camera_pose((0.0, 0.0, 1.0), (1, 0, 0, 0), rotation, translation)
    depth, instance, rgb = render_numpy(cylinder_room([Upright(x, y, 0.2, 0.6)]), pose, intrinsics)
    label = instance - FIRST_OBJECT  # 0 on the bin
    return rgb, depth, label, intrinsics, pose
