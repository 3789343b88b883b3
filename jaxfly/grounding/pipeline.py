"""One grounding query end to end: backend -> parse -> back-projection, with every timing.

The result says where a query failed (``stage``) and why (``reason``), so a wrong goal can always be
attributed to the VLM, the parser or the depth, the per-stage attribution the paper relies on.
"""

from __future__ import annotations

import dataclasses
import math
import time

import numpy as np

from jaxfly.grounding.backend_types import Backend, BackendReply, GroundingRequest
from jaxfly.grounding.host import project_cell_host
from jaxfly.grounding.parse import ParsedReply, parse_reply
from jaxfly.grounding.project import Projection, ProjectionParams, reason_text
from jaxfly.world.camera import CameraPose, Intrinsics

STAGES = ("backend", "parse", "not_visible", "projection", "ok")


@dataclasses.dataclass(frozen=True)
class GroundingResult:
    """Outcome of one grounding query.

    Attributes:
        t: time stamp of the frame [s] (the caller's clock, e.g. ``time.monotonic()``).
        region: the canonical region name, or None when the reply was invalid.
        cell: row-major cell index (-1: none).
        confidence: the reported confidence (NaN if unreadable).
        valid: True when ``goal`` is a usable 3D goal.
        stage: the first stage that failed (``STAGES``), ``"ok"`` when valid.
        reason: why (``"ok"`` when valid).
        goal: (x, y, z) in the world frame [m] when valid, else None.
        depth_m: the cell's median valid depth [m] (None if there was none).
        pixel: the back-projected pixel (u, v), when a cell was selected.
        altitude_clamped: True when the altitude band moved the goal.
        standoff_m: how far the clearance check moved the goal towards the camera [m] (None
            unless valid).
        timings: seconds for ``encode``, ``ttft`` (None without streaming), ``total`` (request),
            ``parse``, ``project``.
        text: the backend's raw reply text.
        server_timings: what the server reported about itself.
    """

    t: float
    region: str | None
    cell: int
    confidence: float
    valid: bool
    stage: str
    reason: str
    goal: tuple[float, float, float] | None = None
    depth_m: float | None = None
    pixel: tuple[float, float] | None = None
    altitude_clamped: bool = False
    standoff_m: float | None = None
    timings: dict = dataclasses.field(default_factory=dict)
    text: str | None = None
    server_timings: dict = dataclasses.field(default_factory=dict)

    def to_dict(self) -> dict:
        """A JSON-ready dict (NaN confidence becomes None)."""
        out = dataclasses.asdict(self)
        out["confidence"] = None if math.isnan(self.confidence) else self.confidence
        out["goal"] = None if self.goal is None else list(self.goal)
        out["pixel"] = None if self.pixel is None else list(self.pixel)
        return out


def _finite_or_none(x: float) -> float | None:
    return float(x) if np.isfinite(x) else None


def assemble_result(
    t: float,
    reply: BackendReply,
    parsed: ParsedReply | None,
    projection: Projection | None,
    timings: dict,
) -> GroundingResult:
    """Combines the three stages' outputs into one result with the first failure's reason."""
    base = {"t": t, "timings": timings, "text": reply.text, "server_timings": reply.server_timings}
    if not reply.ok:
        failed = {"region": None, "cell": -1, "confidence": math.nan, "valid": False}
        return GroundingResult(stage="backend", reason=str(reply.error), **failed, **base)
    if not parsed.valid:
        failed = {"region": None, "cell": -1, "confidence": parsed.confidence, "valid": False}
        return GroundingResult(stage="parse", reason=parsed.reason, **failed, **base)
    common = {"region": parsed.region, "cell": parsed.cell, "confidence": parsed.confidence}
    if not parsed.visible:
        reason = "referent not visible"
        return GroundingResult(valid=False, stage="not_visible", reason=reason, **common, **base)
    valid = bool(projection.valid)
    return GroundingResult(
        valid=valid,
        stage="ok" if valid else "projection",
        reason="ok" if valid else reason_text(int(projection.reason)),
        goal=tuple(float(x) for x in np.asarray(projection.goal)) if valid else None,
        depth_m=_finite_or_none(float(projection.depth_m)),
        pixel=tuple(float(x) for x in np.asarray(projection.pixel)),
        altitude_clamped=bool(projection.altitude_clamped),
        standoff_m=_finite_or_none(float(projection.standoff_m)) if valid else None,
        **common,
        **base,
    )


def ground_once(
    backend: Backend,
    request: GroundingRequest,
    depth: np.ndarray,
    intrinsics: Intrinsics,
    pose: CameraPose,
    params: ProjectionParams,
    t: float | None = None,
) -> GroundingResult:
    """Queries the backend, parses the reply and back-projects the cell.

    Args:
        backend: any registered backend.
        request: the frame, instruction and grid.
        depth: (H, W) depth in metres aligned to ``request.image`` (NaN/0 = invalid).
        intrinsics: intrinsics of the colour image.
        pose: camera pose when the frame was taken.
        params: back-projection parameters.
        t: the frame's time stamp (default: ``time.monotonic()`` now).

    Returns:
        The GroundingResult (never raises for backend, parse or depth failures).
    """
    if np.shape(depth) != request.image.shape[:2]:
        raise ValueError(
            f"depth shape {np.shape(depth)} must match the image {request.image.shape[:2]} "
            "(align depth to colour first)"
        )
    t = time.monotonic() if t is None else t
    reply = backend.query(request)
    timings = {"encode": reply.encode_s, "ttft": reply.ttft_s, "total": reply.total_s}
    parsed = projection = None
    if reply.ok:
        t0 = time.perf_counter()
        parsed = parse_reply(reply.text, request.grid)
        timings["parse"] = time.perf_counter() - t0
        if parsed.visible:
            t0 = time.perf_counter()
            projection = project_cell_host(
                params, intrinsics, np.asarray(depth), parsed.cell, pose, request.grid
            )
            projection.valid.block_until_ready()
            timings["project"] = time.perf_counter() - t0
    return assemble_result(t, reply, parsed, projection, timings)
