"""The onboard runtime's grounding stage: one query of the grounding pipeline, then the stand-off.

:class:`GroundingStage` runs one query (``jaxfly.grounding.pipeline``) on a frame and the pose
at capture. It then applies the stand-off: the projected goal lies on the referent's surface,
which the inflated map marks occupied (the planner would reject it). So the goal is pulled back
towards the camera, horizontally, by ``standoff_m`` before the supervisor checks it.
"""

from __future__ import annotations

import dataclasses
import time
from typing import Any

import numpy as np

from jaxfly.grounding.backend_types import GroundingRequest
from jaxfly.grounding.backends import oracle_key
from jaxfly.grounding.pipeline import ground_once
from jaxfly.grounding.project import make_projection_params
from jaxfly.hw.onboard.camera import Frame


@dataclasses.dataclass(frozen=True)
class GroundingConfig:
    """Grounding settings of the runtime.

    Attributes:
        instruction: The operator's instruction.
        standoff_m: Horizontal distance kept from the projected goal [m].
        seed: Seed of the oracle's noise (one key per query).
        max_age_s: An answer that comes back later than this after its frame was captured is
            not used (the scene may have changed since): it becomes "no goal this frame".
    """

    instruction: str = "go to the trash bin"
    standoff_m: float = 0.6
    seed: int = 0
    max_age_s: float = 3.0


class GroundingStage:
    """One grounding query per call (see the module docstring)."""

    def __init__(self, backend: Any, config: GroundingConfig) -> None:
        self.backend, self.config = backend, config
        self.params = make_projection_params()
        self.queries = 0

    def query(self, frame: Frame, pose: Any) -> tuple[Any, Any]:
        """Grounds ``frame`` seen from ``pose`` (a grounding ``CameraPose``).

        Returns:
            ``(result, raw)``: the result with the stand-off applied to its goal, and the
            pipeline's own result.
        """
        request = GroundingRequest(
            image=frame.rgb, instruction=self.config.instruction,
            segmentation=frame.segmentation, key=oracle_key(self.config.seed, self.queries),
        )  # fmt: skip
        self.queries += 1
        raw = ground_once(self.backend, request, frame.depth, frame.intrinsics, pose, self.params,
                          t=frame.t)  # fmt: skip
        age = time.monotonic() - frame.t  # Frame.t is time.monotonic() at capture
        if age > self.config.max_age_s:
            why = f"stale answer: its frame is {age:.1f} s old (limit {self.config.max_age_s:g} s)"
            raw = dataclasses.replace(raw, valid=False, stage="backend", reason=why, goal=None)
        if not raw.valid or raw.goal is None:
            return raw, raw
        camera = np.asarray(pose.position, np.float64)
        goal = np.asarray(raw.goal, np.float64)
        return dataclasses.replace(raw, goal=standoff(goal, camera, self.config.standoff_m)), raw


def standoff(goal: np.ndarray, camera: np.ndarray, distance: float) -> tuple[float, float, float]:
    """``goal`` moved horizontally towards ``camera`` by ``distance`` (not past the camera)."""
    d = goal[:2] - camera[:2]
    horizontal = float(np.linalg.norm(d))
    if horizontal < 1e-6:
        return (float(goal[0]), float(goal[1]), float(goal[2]))
    pulled = goal[:2] - d / horizontal * min(distance, horizontal)
    return (float(pulled[0]), float(pulled[1]), float(goal[2]))
