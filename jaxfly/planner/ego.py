"""EGO-Planner's optimisation as the C++ runs it, in one jit-able, vmap-able function.

:func:`plan` takes one request (start state, local target, how to initialise) and one inflated
occupancy grid and returns a B-spline and a :class:`~jaxfly.planner.config.Status`:

1. initial path (``initial_path.py``), its B-spline fit, control points ``ctrl_pt_dist`` apart;
2. colliding segments of the control polygon, a wavefront guide path around each and the {p, v}
   pairs it yields (``segments.py``, ``guide.py``);
3. rounds of L-BFGS (``rounds.py``) on ``ls Js + lc Jc + ld Jd`` (``costs.py``, ``lbfgs.py``);
   a run stops early when a
   control point enters an obstacle no pair handles (a *rebound*: new pairs, restart, at most
   20), and after a converged run the first ``check_fraction`` of the curve is sampled: a hit
   adds pairs along the optimised polygon, doubles lc and restarts (at most 3 runs);
4. if velocity or acceleration exceed the limits, time is stretched by
   ``max(V/v_max, sqrt(A/a_max))``, the curve refitted and refined on ``ls Js + lf Jf + ld Jd``.

Fixed shapes throughout (``Capacities.control_points`` control points, masks), so ``jax.vmap(plan)``
plans thousands of problems at once; each loop is a ``lax.while_loop`` with a done flag.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
from flax import struct
from jax import lax

from jaxfly import xla_cpu
from jaxfly.planner import bspline, initial_path, rounds, wavefront
from jaxfly.planner.bspline import Spline
from jaxfly.planner.config import MIN_DISTANCE_M, EgoConfig, InitMode, Status
from jaxfly.planner.occupancy import OccupancyGrid, is_occupied


@struct.dataclass
class PlanRequest:
    """One planning problem.

    Attributes:
        start: Start state rows (position, velocity, acceleration), shape (3, 3).
        target: Local target rows (position, velocity), shape (2, 3); the end acceleration is 0.
        mode: :class:`InitMode` (int32 scalar).
        key: PRNG key for ``RANDOM_POLYNOMIAL``.
        failures: Consecutive failures so far (scales the random mid point).
        previous: The trajectory being flown (used by ``PREVIOUS``).
        previous_time: Time along ``previous`` where the new plan starts [s].
    """

    start: jax.Array
    target: jax.Array
    mode: jax.Array
    key: jax.Array
    failures: jax.Array
    previous: Spline
    previous_time: jax.Array


# The order of PlanResult.counts (the diagnostics of one plan, int32).
COUNT_FIELDS = ("rebounds", "restarts", "iterations", "evaluations", "rounds", "refined")


def _count_property(name: str, doc: str) -> property:
    """A read-only view of one column of ``PlanResult.counts``."""
    column = COUNT_FIELDS.index(name)
    return property(lambda self: self.counts[..., column], doc=doc)


@struct.dataclass
class PlanResult:
    """Outcome of :func:`plan`.

    The diagnostics are one int32 array, not a scalar each: every output of a jitted call is
    a buffer XLA allocates and JAX wraps per call, and on one CPU plan the five scalars this
    array replaces cost 2-3 % of the call. Read them by name (the properties below).

    Attributes:
        spline: The trajectory (valid when ``status == OK``; otherwise the best attempt).
        status: :class:`Status` (int32 scalar).
        counts: (..., 6) int32, in :data:`COUNT_FIELDS` order.
    """

    spline: Spline
    status: jax.Array
    counts: jax.Array

    rebounds = _count_property("rebounds", "Rebounds used.")
    restarts = _count_property("restarts", "Restarts used.")
    iterations = _count_property("iterations", "L-BFGS iterations over all runs (refinement too).")
    evaluations = _count_property("evaluations", "Cost evaluations (line-search trials too).")
    rounds = _count_property("rounds", "Optimiser rounds (rebound, restart and refine runs).")

    @property
    def refined(self) -> jax.Array:
        """Whether time reallocation and refinement ran (bool)."""
        return self.counts[..., COUNT_FIELDS.index("refined")] > 0


def make_request(
    cfg: EgoConfig,
    start_pos: jax.Array,
    goal_pos: jax.Array,
    start_vel: jax.Array | None = None,
    start_acc: jax.Array | None = None,
    goal_vel: jax.Array | None = None,
    mode: int = InitMode.POLYNOMIAL,
    key: jax.Array | None = None,
    failures: int = 0,
    previous: Spline | None = None,
    previous_time: float = 0.0,
) -> PlanRequest:
    """A request with zero derivatives and a hovering ``previous`` unless given."""
    start_pos = jnp.asarray(start_pos, jnp.result_type(float))  # float32 unless x64 is on
    zero = jnp.zeros(3, start_pos.dtype)

    def vec(x: jax.Array | None) -> jax.Array:
        return zero if x is None else jnp.asarray(x, start_pos.dtype)

    if previous is None:
        previous = bspline.hover_spline(start_pos, cfg.capacities.control_points)
    return PlanRequest(
        start=jnp.stack([start_pos, vec(start_vel), vec(start_acc)]),
        target=jnp.stack([jnp.asarray(goal_pos, start_pos.dtype), vec(goal_vel)]),
        mode=jnp.asarray(mode, jnp.int32),
        key=jax.random.PRNGKey(0) if key is None else key,
        failures=jnp.asarray(failures, jnp.int32),
        previous=previous,
        previous_time=jnp.asarray(previous_time, start_pos.dtype),
    )


def initial_spline(cfg: EgoConfig, req: PlanRequest) -> tuple[Spline, jax.Array]:
    """The fitted initial B-spline and its boundary derivatives (4, 3).

    The polynomial is always built (it is also PREVIOUS's fallback, and cheap); the other two
    only when requested (``lax.cond``; under ``vmap`` every branch runs and the lanes select).
    Two conditionals after an unconditional polynomial cost a single CPU plan ~20 us less than
    one three-way ``lax.switch``.
    """
    path = initial_path.polynomial(cfg, req.start, req.target)

    def random_polynomial() -> initial_path.InitialPath:
        return initial_path.random_polynomial(cfg, req.start, req.target, req.key, req.failures)

    def previous() -> initial_path.InitialPath:
        prev = initial_path.from_previous(
            cfg, req.previous, req.previous_time, req.target, cfg.parameters.planning_horizon
        )
        # EGO's fallback when the previous path is too long: the polynomial.
        return jax.tree_util.tree_map(lambda a, b: jnp.where(prev.ok, a, b), prev, path)

    path = lax.cond(req.mode == InitMode.RANDOM_POLYNOMIAL, random_polynomial, lambda: path)
    path = lax.cond(req.mode == InitMode.PREVIOUS, previous, lambda: path)
    ctrl = bspline.fit_waypoints(path.points, path.count, path.ts, *path.derivatives)
    return Spline(ctrl=ctrl, n=path.count + 2, dt=path.ts), path.derivatives


def _validity(cfg: EgoConfig, grid: OccupancyGrid, req: PlanRequest) -> jax.Array:
    """Status of the request before any optimisation (OK when it may be planned)."""
    finite = jnp.all(jnp.isfinite(req.start)) & jnp.all(jnp.isfinite(req.target))
    close = jnp.linalg.norm(req.target[0] - req.start[0]) < MIN_DISTANCE_M
    start_blocked = is_occupied(grid, req.start[0])
    goal_blocked = is_occupied(grid, req.target[0])
    status = jnp.where(goal_blocked, Status.GOAL_IN_OBSTACLE, Status.OK)
    status = jnp.where(close | start_blocked | ~finite, Status.INFEASIBLE, status)
    return status.astype(jnp.int32)


class Prepared(NamedTuple):
    """A request checked and turned into a problem for the optimiser (see :func:`prepare`)."""

    pre: jax.Array  # status before optimising (OK: optimise)
    problem: rounds.Problem
    spline: Spline  # the initial fit
    start: jax.Array  # sanitised start state (3, 3)


def prepare(
    cfg: EgoConfig,
    grid: OccupancyGrid,
    req: PlanRequest,
    coarse: wavefront.CoarseMap | None = None,
) -> Prepared:
    """Validity, the initial path and its fit: everything before the optimiser rounds.

    ``coarse``: the grid's search cells when they are built elsewhere (a layer of a shared
    stack, :mod:`jaxfly.planner.batch.shared_maps`); built here by default.
    """
    pre = _validity(cfg, grid, req)
    # Rejected requests still flow through the (vmapped) optimiser; keep them finite and
    # non-degenerate so they cost nothing unusual, then discard the result.
    start = jnp.where(jnp.isfinite(req.start), req.start, 0.0)
    offset = jnp.zeros_like(req.target).at[0, 0].set(1.0)
    target = jnp.where(pre == Status.OK, req.target, start[:2] + offset)
    spline0, derivs = initial_spline(cfg, req.replace(start=start, target=target))
    goal_state = jnp.concatenate([target, jnp.zeros((1, 3), target.dtype)])
    ends = jnp.stack([start, goal_state])
    problem = rounds.make_problem(cfg, grid, spline0.n, derivs, ends, coarse)
    return Prepared(pre, problem, spline0, start)


def rejected_outcome(cfg: EgoConfig, prep: Prepared) -> tuple:
    """The outcome of a request :func:`prepare` rejected: hover at the start, no work done."""
    zero = jnp.asarray(0, jnp.int32)
    hover = bspline.hover_spline(prep.start[0], cfg.capacities.control_points)
    hover = hover.replace(dt=prep.spline.dt * 0 + 1.0)
    return hover, prep.pre, (zero,) * 5, jnp.asarray(False)


def to_result(outcome: tuple) -> PlanResult:
    """A :class:`PlanResult` from ``(spline, status, counts, refined)``."""
    sp, status, counts, refined = outcome
    columns = (*counts, refined)  # counts are (rebounds, restarts, iterations, evaluations, rounds)
    packed = jnp.stack([jnp.asarray(c).astype(jnp.int32) for c in columns], axis=-1)
    return PlanResult(spline=sp, status=status, counts=packed)


def plan(cfg: EgoConfig, grid: OccupancyGrid, req: PlanRequest) -> PlanResult:
    """Plans one trajectory (jit with ``cfg`` static; vmap over ``grid`` and/or ``req``).

    For large batches on a GPU, :func:`jaxfly.planner.batch.plan_batch` gives the same plans
    without running every lane in lock-step.

    Raises:
        ValueError: At trace time, for settings the fixed shapes cannot hold.
    """
    cfg.validate()

    def whole(grid: OccupancyGrid, req: PlanRequest) -> PlanResult:
        prep = prepare(cfg, grid, req)

        def run(_: None) -> tuple:
            return rounds.optimize_problem(cfg, prep.problem, prep.spline)

        def skip(_: None) -> tuple:
            return rejected_outcome(cfg, prep)

        return to_result(lax.cond(prep.pre == Status.OK, run, skip, None))

    # One loop around everything: on XLA:CPU with small-loop hoisting the plan is then one
    # native function, not loops joined by thunks (0.95-1.0x per plan on an idle CPU,
    # 0.89-0.94x on a busy one; see jaxfly.xla_cpu).
    return xla_cpu.as_one_loop(whole)(grid, req)
