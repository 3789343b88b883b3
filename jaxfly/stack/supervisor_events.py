"""The safety supervisor's settings and events, and the typed boundary both versions share.

Events are grounding results (:class:`jaxfly.grounding.pipeline.GroundingResult`), planner
reports (:class:`PlannerReport`) and aborts (:class:`Abort`). :func:`classify` decides what an
arbitrary Python object is; anything that is not a well-typed event of one of the three kinds (a
string, None, a boolean or a string confidence, a float cell, an unknown stage, ...) is
``EventKind.MALFORMED``, which the supervisor rejects with a reason instead of raising.
"""

from __future__ import annotations

import dataclasses
import math
import numbers
from typing import NamedTuple

import numpy as np

from jaxfly.grounding.pipeline import GroundingResult
from jaxfly.planner import Report
from jaxfly.stack.supervisor_codes import (
    PLANNER_VERDICTS,
    ConsensusRule,
    EventKind,
    Stage,
    code_name,
    parse_code,
)

Vec3 = tuple[float, float, float]
_STAGES = {code_name(stage): stage for stage in Stage}  # the pipeline's names ("ok", ...)


@dataclasses.dataclass(frozen=True)
class SupervisorConfig:
    """Settings of the supervisor.

    Attributes:
        bounds_m: half-extents (b_x, b_y, b_z) of the operating box around the take-off position.
        consensus_k: consecutive same-cell valid predictions needed to publish (paper: 3).
        confidence_threshold: minimum reported confidence of each of them.
        min_goal_separation_m: a goal closer than this to the previous goal is suppressed.
        min_publish_interval_s: no goal is published sooner than this after the previous one.
        n_cells: cells of the grid the VLM answers in (9 for 3x3); other cells are rejected.
        consensus_rule: ``ConsensusRule.PAPER`` (predictions without a valid projected goal
            neither count nor break a run) or ``ConsensusRule.RESET`` (they break it); a name
            (``"paper"``, ``"reset"``) is accepted.
        refine: while a goal is active, a new consensus may replace it (a refinement).
        refine_distance_m: a refinement is published only if it moves the goal by more than this.
    """

    bounds_m: tuple[float, float, float] = (2.0, 2.0, 1.0)
    consensus_k: int = 3
    confidence_threshold: float = 0.5
    min_goal_separation_m: float = 0.3
    min_publish_interval_s: float = 2.0
    n_cells: int = 9
    consensus_rule: ConsensusRule = ConsensusRule.PAPER
    refine: bool = True
    refine_distance_m: float = 0.5

    def __post_init__(self) -> None:
        # Normalised on construction (plain floats and ints), so both versions read the same.
        object.__setattr__(self, "consensus_rule", parse_code(ConsensusRule, self.consensus_rule))
        bounds = as_vec3(self.bounds_m)
        if bounds is None or not all(math.isfinite(b) and b > 0 for b in bounds):
            raise ValueError(f"bounds_m must be three positive numbers, got {self.bounds_m!r}")
        object.__setattr__(self, "bounds_m", bounds)
        for name in ("consensus_k", "n_cells"):
            value = as_real(getattr(self, name))
            if value is None or not value.is_integer() or value < 1:
                raise ValueError(f"{name} must be an integer >= 1, got {getattr(self, name)!r}")
            object.__setattr__(self, name, int(value))
        for name, high in _LIMITS.items():
            value = as_real(getattr(self, name))
            if value is None or not 0.0 <= value <= high:  # NaN fails too
                raise ValueError(f"{name} must be in [0, {high}], got {getattr(self, name)!r}")
            object.__setattr__(self, name, value)
        if not isinstance(self.refine, bool):
            raise ValueError(f"refine must be True or False, got {self.refine!r}")


# Upper limits of the real-valued settings (inf: ``refine_distance_m=inf`` never refines).
_LIMITS = {
    "confidence_threshold": 1.0,
    "min_goal_separation_m": math.inf,
    "min_publish_interval_s": math.inf,
    "refine_distance_m": math.inf,
}


@dataclasses.dataclass(frozen=True)
class PlannerReport:
    """The planner's verdict on the active goal.

    Attributes:
        t: time [s].
        status: ``Report.DONE``, ``REJECTED`` or ``FAILED`` (its int or name is accepted).
        detail: free text for the log.
    """

    t: float
    status: Report
    detail: str = ""

    def __post_init__(self) -> None:
        status = parse_code(Report, self.status)
        if status not in PLANNER_VERDICTS:
            raise ValueError(f"planner status {self.status!r}; choose one of {PLANNER_VERDICTS}")
        object.__setattr__(self, "status", status)


@dataclasses.dataclass(frozen=True)
class Abort:
    """Stop for good (operator, failsafe or link loss)."""

    t: float
    reason: str


def is_real(x: object) -> bool:
    """A real number (Python or numpy), not a boolean: what a time or a confidence must be."""
    if type(x) is float or type(x) is int:  # the common case, without the slower ABC check
        return True
    return isinstance(x, numbers.Real) and not isinstance(x, bool | np.bool_)


def is_integer(x: object) -> bool:
    """An integer (Python or numpy), not a boolean: what a cell must be."""
    if type(x) is int:
        return True
    return isinstance(x, numbers.Integral) and not isinstance(x, bool | np.bool_)


def as_real(x: object) -> float | None:
    """``x`` as a float if it is a real number, else None (an int beyond float range is +-inf)."""
    if not is_real(x):
        return None
    try:
        return float(x)
    except OverflowError:
        return math.copysign(math.inf, x)


def as_vec3(x: object) -> Vec3 | None:
    """Three real numbers as floats (non-finite ones kept), or None if ``x`` is not that."""
    if isinstance(x, np.ndarray):
        x = x.tolist() if x.shape == (3,) else None
    if not isinstance(x, tuple | list) or len(x) != 3:
        return None
    values = tuple(as_real(v) for v in x)
    return None if None in values else values


class Prediction(NamedTuple):
    """A well-typed grounding result, reduced to what the supervisor reads (floats, not numpy)."""

    t: float
    cell: int
    confidence: float
    goal: Vec3 | None
    depth_m: float | None
    stage: Stage
    valid: bool
    region: str
    reason: str


def _prediction(r: GroundingResult) -> Prediction | None:
    """The typed prediction, or None when a field the supervisor reads has the wrong type."""
    t, confidence = as_real(r.t), as_real(r.confidence)
    goal = None if r.goal is None else as_vec3(r.goal)
    depth = None if r.depth_m is None else as_real(r.depth_m)
    typed = (
        t is not None
        and is_integer(r.cell)
        and confidence is not None
        and isinstance(r.valid, bool | np.bool_)
        and isinstance(r.stage, str)
        and r.stage in _STAGES
        and (r.goal is None or goal is not None)
        and (r.depth_m is None or depth is not None)
    )
    if not typed:
        return None
    return Prediction(
        t,
        int(r.cell),
        confidence,
        goal,
        depth,
        _STAGES[r.stage],
        bool(r.valid),
        str(r.region),
        str(r.reason),
    )


TypedEvent = Prediction | PlannerReport | Abort | None


def classify(event: object) -> tuple[EventKind, TypedEvent]:
    """What ``event`` is to the supervisor, and its typed form (None when ``MALFORMED``).

    Anything that is not a well-typed event of the three kinds is ``MALFORMED``. Values are not
    judged here (a NaN confidence, a cell outside the grid or a goal out of bounds are well typed
    and get their own reasons); an abort is honoured whatever its fields hold (its time is NaN
    if not a number).
    """
    if isinstance(event, Abort):
        t = as_real(event.t)
        return EventKind.ABORT, Abort(math.nan if t is None else t, str(event.reason))
    if isinstance(event, PlannerReport):
        t, status = as_real(event.t), event.status
        if t is None or not isinstance(status, Report) or status not in PLANNER_VERDICTS:
            return EventKind.MALFORMED, None
        return EventKind.PLANNER, PlannerReport(t, status, str(event.detail))
    if isinstance(event, GroundingResult):
        typed = _prediction(event)
        if typed is not None:
            return EventKind.PREDICTION, typed
    return EventKind.MALFORMED, None
