"""Shared helpers for the grounding tests (kept out of conftest.py, which belongs to the lead)."""

from __future__ import annotations

import math

import numpy as np

from jaxfly.grounding.camera import camera_extrinsic, d435i_intrinsics, make_camera_pose
from jaxfly.grounding.pipeline import GroundingResult
from jaxfly.grounding.synthetic import Cylinder, Scene, render


def prediction(
    t: float,
    cell: int = 4,
    goal=(1.0, 0.0, 1.0),
    confidence: float = 0.9,
    stage: str = "ok",
    valid: bool = True,
    depth_m: float | None = 2.0,
    region: str | None = "center",
) -> GroundingResult:
    """A grounding result as the pipeline would produce it."""
    return GroundingResult(
        t=t,
        region=region,
        cell=cell,
        confidence=confidence,
        valid=valid,
        stage=stage,
        reason="ok" if stage == "ok" else f"scripted {stage}",
        goal=None if goal is None else tuple(goal),
        depth_m=depth_m,
    )


def qualifies(result: GroundingResult, origin, bounds, threshold: float) -> bool:
    """Independent statement of what may count towards consensus (paper, III-B)."""
    if result.stage != "ok" or not result.valid:
        return False
    if not (math.isfinite(result.confidence) and result.confidence >= threshold):
        return False
    if result.depth_m is None or not (math.isfinite(result.depth_m) and result.depth_m > 0):
        return False
    if result.goal is None or not all(math.isfinite(g) for g in result.goal):
        return False
    return all(abs(g - o) <= b for g, o, b in zip(result.goal, origin, bounds, strict=True))


def bin_frame(width: int = 160, height: int = 120, x: float = 2.5, y: float = 0.0):
    """A trash bin on the floor in front of a forward camera 1 m up, pitched down 15 deg."""
    intrinsics = d435i_intrinsics(width, height)
    rotation, translation = camera_extrinsic((0.0, 0.0, 0.0), np.deg2rad(15.0))
    pose = make_camera_pose((0.0, 0.0, 1.0), (1, 0, 0, 0), rotation, translation)
    scene = Scene(objects=(Cylinder(x, y, 0.2, 0.6),))
    depth, label, rgb = render(scene, intrinsics, pose, width, height)
    return rgb, depth, label, intrinsics, pose
