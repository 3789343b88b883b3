"""Planner configuration and status codes (defaults: EGO-Planner's launch files)."""

from __future__ import annotations

import dataclasses
import enum
from typing import ClassVar

from jaxfly.planner.lbfgs import LbfgsConfig
from jaxfly.planner.numerics import banded


class Status(enum.IntEnum):
    """Outcome of one plan.

    OK: collision-free over the checked span and within the limits after reallocation.
    GOAL_IN_OBSTACLE: the target lies in the inflated map, outside it, or beyond ground/ceiling.
    INFEASIBLE: no plan can exist from this request: start within 0.2 m of the target (EGO's
        "close to goal"), the start already in collision (EGO's "first 3 control points in
        obstacles"), non-finite input, or limits still violated after time reallocation.
    FAILED: the optimiser ran out of rebounds/restarts, the end of the trajectory stayed in an
        obstacle, or the refined trajectory collides.
    """

    OK = 0
    GOAL_IN_OBSTACLE = 1
    INFEASIBLE = 2
    FAILED = 3


class InitMode(enum.IntEnum):
    """How the initial control points are built (EGO ``reboundReplan``'s three paths)."""

    POLYNOMIAL = 0
    RANDOM_POLYNOMIAL = 1
    PREVIOUS = 2


@dataclasses.dataclass(frozen=True)
class EgoConfig:
    """Everything the optimiser needs; hashable, so it is a static jit argument.

    Attributes:
        capacity: Control-point capacity N (fixed shapes; padded points are masked).
        pairs_per_point: {p, v} pair slots per control point (oldest overwritten when full).
        max_segments: Colliding segments handled per detection round.
        ctrl_pt_dist: Target spacing of control points [m].
        max_vel: Per-axis velocity limit [m/s].
        max_acc: Per-axis acceleration limit [m/s^2].
        feasibility_tolerance: Slack of the feasibility check (5 %).
        planning_horizon: Local-target distance [m] (also bounds the PREVIOUS initial path).
        lambda_smooth: Weight of the jerk term.
        lambda_collision: Initial weight of the collision term (doubled on each restart).
        lambda_feasibility: Weight of the feasibility term.
        lambda_fitness: Weight of the fitting term (refinement).
        clearance: EGO's ``dist0``, the collision-cost margin [m].
        check_fraction: Fraction of the trajectory checked for collisions (EGO: 2/3).
        max_rebounds: Rebound cap (EGO's ``rebound_times <= 20``).
        max_restarts: Restart cap (EGO's ``MAX_RESART_NUMS_SET``).
        max_refines: Time reallocations + refinements before a plan is INFEASIBLE (EGO runs
            one and flies whatever it gives; more rounds bring short hops within the limits).
        rebound: L-BFGS settings of the rebound stage.
        refine: L-BFGS settings of the refinement (only its g_epsilon differs; one solver runs
            both stages).
        gradient_scale: Convergence is ``|g| < g_epsilon * gradient_scale``. LBFGS-Lite uses
            ``max(1, |x|)`` with x the control points in world coordinates, so the tolerance
            depends on where the origin is; in EGO's simulator (start at x = -18 in a 40 m map)
            ``|x|`` is about 50-90. A fixed 50 keeps that tolerance and makes plans independent
            of the origin; None restores the C++ rule exactly.
        rebound_smoothness: Per-point smoothness below which new obstacles are checked.
        rebound_min_evaluations: Evaluations after which new obstacles are checked (EGO: > 3).
        search_stride: Guide-path grid cell = this many map voxels.
        search_window: Guide-path window in search cells (x, y, z), centred on the segment.
        search_steps: Wavefront step cap (also the guide-path length cap).
        search_unroll: Guarded wavefront (and path read-back) steps per loop iteration; the
            result is the same for any value. 1 suits a CPU; on a GPU a batched loop waits
            for the host at every iteration, and a few steps per iteration pay that less often.
        samples_per_interval: Polyline samples per control-point interval in segment detection.
        enough_interval: EGO's ``ENOUGH_INTERVAL`` debouncing, in samples.
        march_steps: Steps when marching from the guide path back to a control point.
        check_samples: Samples of the final collision check over the checked span.
        min_distance: Start-target distance below which planning is refused (EGO: 0.2 m).
        min_waypoints: Minimum waypoints of the initial path (EGO: 7).
        max_dt_halvings: Cap on the "step too long, divide dt by 1.5" loop.
        rebound_newton_steps: Newton steps on a rebound round's objective before its L-BFGS
            run (:mod:`jaxfly.planner.newton`): the objective is convex, so the run starts at
            (nearly) its minimiser and usually stops at its first evaluation (300 mid forests:
            mean evaluations per plan 239 -> ~25, ``docs/planner.md``). 0 is EGO's start, where
            the previous round stopped.
        refine_newton_steps: The same for a refinement round (a convex piecewise quadratic;
            300 mid forests: mean evaluations per plan 321 -> 239). 0 is EGO's start, the
            refitted curve.
        newton_solve: The Newton step's linear solve (``banded.SOLVES``): ``"banded"``, a loop
            over the unknowns that suits a CPU; ``"dense"``, a batched Cholesky factorisation,
            a few kernels where a GPU pays per kernel; ``"auto"`` picks banded on a CPU and
            dense elsewhere.
        rebound_keeps_memory: After a rebound (new obstacle) the next L-BFGS run keeps the
            correction pairs of the stopped one. EGO restarts with an empty memory; the
            objective has only gained terms for the new obstacle's points, so the old pairs
            still describe it (200 mid forests: mean evaluations per plan 343 -> 323, statuses
            within noise, 179 vs 176 OK; False is EGO's rule).
    """

    capacity: int = 32
    pairs_per_point: int = 4
    max_segments: int = 4
    ctrl_pt_dist: float = 0.4
    max_vel: float = 2.0
    max_acc: float = 3.0
    feasibility_tolerance: float = 0.05
    planning_horizon: float = 7.5
    lambda_smooth: float = 1.0
    lambda_collision: float = 0.5
    lambda_feasibility: float = 0.1
    lambda_fitness: float = 1.0
    clearance: float = 0.5
    check_fraction: float = 2.0 / 3.0
    max_rebounds: int = 20
    max_restarts: int = 3
    max_refines: int = 4
    rebound: LbfgsConfig = LbfgsConfig(memory=16, max_iterations=200, g_epsilon=0.01)
    refine: LbfgsConfig = LbfgsConfig(memory=16, max_iterations=200, g_epsilon=0.001)
    gradient_scale: float | None = 50.0
    rebound_smoothness: float = 0.1
    rebound_min_evaluations: int = 3
    search_stride: int = 2
    search_window: tuple[int, int, int] = (32, 32, 16)
    search_steps: int = 64
    search_unroll: int = 1
    samples_per_interval: int = 12
    enough_interval: int = 2
    march_steps: int = 80
    check_samples: int = 192
    min_distance: float = 0.2
    min_waypoints: int = 7
    max_dt_halvings: int = 8
    rebound_newton_steps: int = 3
    refine_newton_steps: int = 3
    newton_solve: str = "auto"
    rebound_keeps_memory: bool = True
    # Not a setting: plan_batch turns it on for its lanes (SelectingEgoConfig, selecting()).
    select_branches: ClassVar[bool] = False

    @property
    def knot_interval(self) -> float:
        """EGO's initial dt = ctrl_pt_dist / max_vel * 1.2."""
        return self.ctrl_pt_dist / self.max_vel * 1.2

    @property
    def max_waypoints(self) -> int:
        """Waypoint capacity of the initial path (control points = waypoints + 2)."""
        return self.capacity - 2

    def validate(self) -> EgoConfig:
        """Raises ValueError on settings the fixed shapes cannot hold."""
        if self.capacity < 10:
            raise ValueError(f"capacity must be >= 10 control points, got {self.capacity}")
        if self.pairs_per_point < 1 or self.max_segments < 1:
            raise ValueError("pairs_per_point and max_segments must be >= 1")
        if not 0.0 < self.check_fraction <= 1.0:
            raise ValueError(f"check_fraction must be in (0, 1], got {self.check_fraction}")
        if min(self.max_vel, self.max_acc, self.ctrl_pt_dist, self.clearance) <= 0.0:
            raise ValueError("max_vel, max_acc, ctrl_pt_dist and clearance must be positive")
        if min(self.rebound_newton_steps, self.refine_newton_steps) < 0:
            raise ValueError(
                "rebound_newton_steps and refine_newton_steps must be >= 0, got "
                f"{self.rebound_newton_steps} and {self.refine_newton_steps}"
            )
        banded.solve_for(self.newton_solve, "cpu")  # raises for an unknown name
        if self.search_unroll < 1:
            raise ValueError(f"search_unroll must be >= 1, got {self.search_unroll}")
        if self.search_stride < 1 or min(self.search_window) < 3:
            raise ValueError("search_stride must be >= 1 and the search window >= 3 cells")
        if self.search_window[2] > 32:
            raise ValueError(f"search_window z must be <= 32 cells, got {self.search_window[2]}")
        self.rebound.validate()
        self.refine.validate()
        return self


@dataclasses.dataclass(frozen=True)
class SelectingEgoConfig(EgoConfig):
    """An :class:`EgoConfig` whose rounds' conditionals compute both branches and select.

    What ``vmap`` makes of a ``lax.cond`` anyway, without broadcasting the maps that the lanes
    of ``plan_batch`` share (:mod:`jaxfly.planner.numerics.branches`); a single plan keeps
    :class:`EgoConfig` and runs only the branch taken.
    """

    select_branches: ClassVar[bool] = True


def selecting(cfg: EgoConfig) -> SelectingEgoConfig:
    """``cfg``'s settings in a :class:`SelectingEgoConfig` (how ``plan_batch`` plans)."""
    return SelectingEgoConfig(**{f.name: getattr(cfg, f.name) for f in dataclasses.fields(cfg)})
