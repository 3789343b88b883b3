"""The safety supervisor's codes: modes, actions, reasons, event kinds, stages, consensus rules.

One definition for the plain-Python supervisor (:mod:`jaxfly.stack.supervisor`) and its JAX port
(:mod:`jaxfly.stack.supervisor_jax`): both emit these integers, logs write their lower-case names
(:func:`code_name`). The planner's verdicts are :class:`jaxfly.planner.Report` (``DONE``,
``REJECTED``, ``FAILED``), the same integers the planner's FSM emits.
"""

from __future__ import annotations

import enum
import numbers

from jaxfly.planner import Report


class Mode(enum.IntEnum):
    """Supervisor modes."""

    WAITING = 0  # no goal; building consensus
    ACTIVE = 1  # one goal handed to the planner
    ABORTED = 2  # terminal: nothing is ever published again


class Action(enum.IntEnum):
    """What one step did with its event."""

    PUBLISH = 0  # a goal goes to the planner (a first goal or a refinement of the active one)
    HOLD = 1  # counted towards consensus; not enough yet
    SKIP = 2  # not counted and the run kept (paper rule: a prediction without a projected goal)
    REJECT = 3  # not counted and the run broken
    SUPPRESS = 4  # consensus reached but withheld (rapid update, nearby proposal, small refinement)
    CLEAR = 5  # the planner's verdict ended the active goal
    IGNORE = 6  # recorded, no effect (goal active, aborted, report without a goal)
    ABORT = 7  # stop for good


class Reason(enum.IntEnum):
    """Why a step did what it did (a stable code for logs and tests)."""

    PUBLISHED = 0
    REFINED = 1
    CONSENSUS_STARTED = 2
    CONSENSUS_BUILDING = 3
    CELL_CHANGED = 4
    SUPPRESSED_RAPID = 5
    SUPPRESSED_NEARBY = 6
    REFINEMENT_TOO_SMALL = 7
    GOAL_ACTIVE = 8
    ABORTED = 9
    NO_ACTIVE_GOAL = 10
    PLANNER_DONE = 11
    PLANNER_REJECTED = 12
    PLANNER_FAILED = 13
    TIME_NOT_MONOTONIC = 14
    EVENT_MALFORMED = 15
    BACKEND_FAILED = 16
    PARSE_INVALID = 17
    NOT_VISIBLE = 18
    PROJECTION_INVALID = 19
    DEPTH_INVALID = 20
    GOAL_NOT_FINITE = 21
    CELL_OUT_OF_GRID = 22
    LOW_CONFIDENCE = 23
    OUT_OF_BOUNDS = 24


class EventKind(enum.IntEnum):
    """What an event is. ``MALFORMED``: not a well-typed event of the other three kinds."""

    PREDICTION = 0
    PLANNER = 1
    ABORT = 2
    MALFORMED = 3


class Stage(enum.IntEnum):
    """A grounding result's stage (``jaxfly.grounding.pipeline.STAGES``): the first that failed."""

    OK = 0
    BACKEND = 1
    PARSE = 2
    NOT_VISIBLE = 3
    PROJECTION = 4


class ConsensusRule(enum.IntEnum):
    """Which predictions break a consensus run.

    ``PAPER``: "only predictions with a valid projected goal enter the consensus process"; one
    without (not visible, no valid depth, failed parse or backend) neither counts nor breaks it.
    ``RESET``: every prediction that does not count breaks the run.
    """

    PAPER = 0
    RESET = 1


# The reason for a prediction without a valid projected goal, indexed by its ``Stage``; a stage
# ``OK`` result that is not valid is a projection failure.
STAGE_REASONS: tuple[Reason, ...] = (
    Reason.PROJECTION_INVALID,
    Reason.BACKEND_FAILED,
    Reason.PARSE_INVALID,
    Reason.NOT_VISIBLE,
    Reason.PROJECTION_INVALID,
)

# The verdicts a planner report may carry, and the reason of the step that clears the goal,
# indexed by the ``Report`` value (``NONE`` is no report).
PLANNER_VERDICTS: tuple[Report, ...] = (Report.DONE, Report.REJECTED, Report.FAILED)
PLANNER_REASONS: tuple[Reason, ...] = (
    Reason.EVENT_MALFORMED,
    Reason.PLANNER_DONE,
    Reason.PLANNER_REJECTED,
    Reason.PLANNER_FAILED,
)


def code_name(code: enum.IntEnum) -> str:
    """The lower-case name logs write for a code (``Reason.OUT_OF_BOUNDS`` -> ``out_of_bounds``)."""
    return code.name.lower()


def parse_code(enum_type: type[enum.IntEnum], value: object) -> enum.IntEnum:
    """A member of ``enum_type`` from itself, its integer or its (case-insensitive) name.

    Args:
        enum_type: the code's type, e.g. ``ConsensusRule`` or ``Report``.
        value: a member, an int (not a bool) or a name.

    Returns:
        The member.

    Raises:
        ValueError: ``value`` names no member; the message lists the choices.
    """
    choices = [code_name(m) for m in enum_type]
    if isinstance(value, str) and value.upper() in enum_type.__members__:
        return enum_type[value.upper()]
    if isinstance(value, numbers.Integral) and not isinstance(value, bool):
        try:
            return enum_type(int(value))
        except ValueError:
            pass
    raise ValueError(f"{enum_type.__name__} {value!r}; choose one of {choices}")
