"""EGO-Planner's optimiser rounds (``initControlPoints``, ``rebound_optimize``, ``refineTrajAlgo``).

Every round runs one L-BFGS (a single compiled solver for both stages, the stage selecting
weights and tolerance):

* REBOUND round: add pairs for the pending segments, minimise ``ls Js + lc Jc + ld Jd``; stopped
  by a new obstacle -> rebound (pending = its segments); converged and the curve hits -> restart
  (pending = polyline segments, lc doubled); converged and clear -> done if feasible, else
  stretch time and go to REFINE.
* REFINE round: minimise ``ls Js + lf Jf + ld Jd``; a hit fails the plan; limits still exceeded:
  stretch all intervals (the requested end states re-imposed exactly) and refine again, at most
  ``max_refines`` rounds in all, then INFEASIBLE.

Each round's solver starts at its objective's Newton point (:func:`newton_start`). A round is
three pure functions, :func:`begin_round` (pairs, solver start), the solver's
:func:`~jaxfly.planner.lbfgs.trial_step` with :func:`objective`, and :func:`end_round` (the
decisions above), so one problem runs them as nested loops (:func:`optimize`) and a batch can
interleave lanes that are in different rounds (:mod:`jaxfly.planner.batch`).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax import lax

from jaxfly.planner import bspline, costs, guide, lbfgs, newton, segments
from jaxfly.planner.bspline import Spline
from jaxfly.planner.config import REBOUND_MIN_EVALUATIONS, REBOUND_SMOOTHNESS, EgoConfig, Status
from jaxfly.planner.numerics import branches, masks
from jaxfly.planner.occupancy import OccupancyGrid, is_occupied
from jaxfly.planner.round_state import (  # noqa: F401 - the rounds' types, re-exported
    REBOUND,
    REFINE,
    Problem,
    Rounds,
    initial_rounds,
    make_problem,
)


def first_hit(cfg: EgoConfig, grid: OccupancyGrid, spline: Spline) -> tuple[jax.Array, jax.Array]:
    """Samples ``[0, check_fraction T)`` densely; returns (any hit, time of the first hit)."""
    m = cfg.capacities.check_samples
    times = (
        jnp.arange(m, dtype=spline.dt.dtype) / m * (cfg.parameters.check_fraction * spline.duration)
    )
    occ = is_occupied(grid, bspline.sample(spline, times))
    return jnp.any(occ), times[masks.first_index(occ)]


def _refine_setup(
    cfg: EgoConfig,
    spline: Spline,
    ratio: jax.Array,
    derivs: jax.Array,
    ends: jax.Array,
    first: jax.Array,
) -> tuple:
    """``reparamBspline`` + the reference points of ``refineTrajAlgo``: (ctrl, dt, ref).

    The first reallocation is EGO's; later ones (``first`` False) stretch every interval, since
    EGO's leaves the boundary knots, where short hops violate the limits, untouched. ``ends``
    holds the start and end states, (2, 3, 3).
    """
    stretched = lax.cond(
        first,
        lambda: bspline.reallocate(spline, ratio, *derivs),
        lambda: bspline.stretch_uniformly(spline, ratio, ends[0], ends[1]),
    )
    j = jnp.arange(cfg.capacities.control_points - 2)
    times = jnp.minimum(j, stretched.n - 3).astype(stretched.dt.dtype) * stretched.dt
    return stretched.ctrl, stretched.dt, bspline.sample(stretched, times)


def newton_start(cfg: EgoConfig, n: jax.Array, st: Rounds) -> jax.Array:
    """Where a round's solver starts, (N, 3), its pairs added (:func:`add_round_pairs`).

    :func:`jaxfly.planner.newton.round_start` from ``st.q`` on the round's objective.
    """
    rebound = st.stage == REBOUND
    return newton.round_start(cfg, n, st.q, st.dt, st.pairs[:3], st.lam, st.ref, rebound)


def _feasible(cfg: EgoConfig, spline: Spline) -> tuple[jax.Array, jax.Array]:
    return bspline.check_feasibility(
        spline, cfg.parameters.max_vel, cfg.parameters.max_acc, cfg.parameters.feasibility_tolerance
    )


def objective_layout(st: Rounds) -> tuple:
    """The round's pairs and reference points in the cost's axis-major layout."""
    return costs.axis_major(st.pairs[:3], st.ref)


def objective(cfg: EgoConfig, problem: Problem, st: Rounds, layout: tuple | None = None) -> tuple:
    """This round's ``(value_and_grad, stop_fn)`` for the solver (pairs already added).

    ``layout``: :func:`objective_layout` of ``st`` if the caller keeps it. A batch rebuilds
    each lane's objective at every step (lanes change rounds between steps); without it every
    step would transpose every lane's pairs again.
    """
    n, grid = problem.n, problem.grid
    rebound = st.stage == REBOUND
    pv_t, ref_t = objective_layout(st) if layout is None else layout
    weights = (cfg.parameters.lambda_smooth, cfg.parameters.lambda_feasibility)
    limits = (cfg.parameters.max_vel, cfg.parameters.max_acc)

    def vg(x: jax.Array) -> tuple[tuple[jax.Array, jax.Array], jax.Array]:
        # The stage picks the term: collision (weight lam) or fitness, never both. The fixed
        # points' gradient is left to the solver, which zeroes it with its flat variable mask.
        lams = (st.lam, cfg.parameters.lambda_fitness)
        return costs.combined_value_and_grad(
            x,
            n,
            st.dt,
            pv_t,
            ref_t,
            *lams,
            weights,
            cfg.parameters.clearance,
            limits,
            rebound,
            True,
        )

    def stop(x: jax.Array, smooth: jax.Array, evals: jax.Array) -> jax.Array:
        per_point = smooth / jnp.maximum(n - 6, 1).astype(smooth.dtype)
        ready = rebound & (evals > REBOUND_MIN_EVALUATIONS)
        ready = ready & (per_point < REBOUND_SMOOTHNESS)
        # The map lookups only when the test can pass (one problem skips them; a batch selects).
        return branches.cond(
            cfg.select_branches,
            ready,
            lambda: segments.has_new_obstacle(cfg, x, n, grid, pv_t),
            lambda: ready,
        )

    return vg, stop


def round_searches(st: Rounds) -> tuple[jax.Array, jax.Array, jax.Array]:
    """The guide-path searches :func:`begin_round` runs: ``(segments, spans, real)``.

    Per segment slot (S): the detected segment ``[in_id, out_id]``, its span after
    :func:`jaxfly.planner.segments.separate`, and whether it is searched (a REBOUND round's
    pending segments; no slot otherwise).
    """
    spans = segments.separate(st.pending, st.pending_ok)
    return st.pending, spans, st.pending_ok & _adds_pairs(st)


def _adds_pairs(st: Rounds) -> jax.Array:
    """Whether :func:`begin_round` adds pairs: a REBOUND round with pending segments."""
    return (st.stage == REBOUND) & jnp.any(st.pending_ok)


def add_round_pairs(
    cfg: EgoConfig, problem: Problem, st: Rounds, searched: tuple | None = None
) -> Rounds:
    """A REBOUND round's pairs for its pending segments (other rounds: ``st`` unchanged).

    ``searched``: the per-slot pairs ``(p, v, has)`` of :func:`round_searches`' segments
    (:func:`jaxfly.planner.guide.segment_pairs`, nothing for slots not searched) when the
    caller ran the searches; None runs them here.
    """

    def add(pairs: tuple) -> tuple:
        if searched is None:
            segs, spans, real = round_searches(st)
            p, v, has = guide.pairs_for_segments(
                cfg, problem.grid, st.q, segs, spans, real, st.short, problem.coarse
            )
        else:
            p, v, has = guide.merge_segment_pairs(*searched)
        return guide.append_pairs(pairs, p, v, has)

    pairs = branches.cond(cfg.select_branches, _adds_pairs(st), add, lambda pr: pr, st.pairs)
    return st._replace(pairs=pairs)


def start_round(
    cfg: EgoConfig,
    problem: Problem,
    st: Rounds,
    memory: lbfgs.Memory | None = None,
    start: jax.Array | None = None,
) -> lbfgs.SolverState:
    """The round's solver before its first evaluation (pairs added: :func:`add_round_pairs`).

    ``memory`` is the previous run's L-BFGS memory: kept when that run ended in a rebound
    (``st.short`` False) and ``cfg.solver.rebound_keeps_memory``, emptied otherwise; None
    starts empty.
    ``start``: :func:`newton_start` of ``st`` when the caller computed it; None computes it
    here (when the round's stage takes Newton steps).
    """
    rebound = st.stage == REBOUND
    vg, _ = objective(cfg, problem, st)
    g_eps = jnp.where(rebound, cfg.solver.rebound.g_epsilon, cfg.solver.refine.g_epsilon)
    free = costs.free_mask(problem.n, cfg.capacities.control_points)
    if memory is not None:
        keep = ~st.short & cfg.solver.rebound_keeps_memory
        memory = memory._replace(count=jnp.where(keep, memory.count, 0))
    q0 = st.q
    if newton.takes_steps(cfg):
        if start is None:
            start = newton_start(cfg, problem.n, st)
        q0 = start
    x0 = q0.T  # the solver's variables are axis-major (see costs.combined_value_and_grad)
    return lbfgs.start(vg, x0, cfg.solver.rebound, variables=free, g_epsilon=g_eps, memory=memory)


def begin_round(
    cfg: EgoConfig,
    problem: Problem,
    st: Rounds,
    memory: lbfgs.Memory | None = None,
    searched: tuple | None = None,
    start: jax.Array | None = None,
) -> tuple[Rounds, lbfgs.SolverState]:
    """Adds the pending segments' pairs (REBOUND) and starts the round's solver.

    :func:`add_round_pairs` then :func:`start_round` (arguments as there).
    """
    st = add_round_pairs(cfg, problem, st, searched)
    return st, start_round(cfg, problem, st, memory, start)


def solver_step(
    cfg: EgoConfig,
    round_objective: tuple,
    solver: lbfgs.SolverState,
    active: jax.Array | None = None,
) -> lbfgs.SolverState:
    """One objective evaluation of the round's solver (``round_objective`` from :func:`objective`).

    The objective is built once per round, outside the solver's loop, so that its set-up (the
    pairs in the axis-major layout) is not repeated at every evaluation (~4 % of one).
    ``active`` as :func:`jaxfly.planner.lbfgs.trial_step`.
    """
    vg, stop = round_objective
    shape = (3, solver.x.shape[0] // 3)
    return lbfgs.trial_step(
        vg, solver, cfg.solver.rebound, shape, stop, cfg.solver.gradient_scale, active
    )


def solver_result(solver: lbfgs.SolverState) -> lbfgs.LbfgsResult:
    """The round's solver outcome, ``x`` as control points (N, 3) again."""
    n_points = solver.x.shape[0] // 3
    res = lbfgs.result(solver, (3, n_points))
    return res._replace(x=res.x.T)


def _new_obstacle_stop(
    cfg: EgoConfig, problem: Problem, st: Rounds, res: lbfgs.LbfgsResult
) -> tuple[jax.Array, tuple]:
    """Whether the run counts as stopped by a new obstacle, and that obstacle's segments.

    EGO's stop test (a new obstacle -> rebound) may run only after a run's fourth evaluation;
    from its Newton point a run usually converges at its first, and would then restart (the
    collision weight doubled, at most ``max_restarts`` times) where EGO's run from its own
    start would have rebounded on the way. So a REBOUND run from a Newton start that converged
    with a point in an obstacle no pair handles is taken as stopped by the test (300 mid
    forests: 16 more failed plans without this, ``docs/planner.md``). EGO's rule
    (``rebound_newton_steps`` 0) looks only at stopped runs.

    Returns:
        ``(stopped, (segments, valid, terminal))`` as
        :func:`jaxfly.planner.segments.new_obstacle_segments` gives them (zeros where the run
        is not stopped).
    """
    look = res.stopped
    if cfg.solver.rebound_newton_steps > 0:
        look = look | (st.stage == REBOUND)

    def detect() -> tuple:
        seg, ok, found, terminal = segments.new_obstacle_segments(
            cfg, res.x, problem.n, problem.grid, st.pairs[:3]
        )
        return found, seg, ok, terminal

    def nothing() -> tuple:
        no = jnp.asarray(False)
        return (
            no,
            jnp.zeros((cfg.capacities.max_segments, 2), jnp.int32),
            jnp.zeros(cfg.capacities.max_segments, bool),
            no,
        )

    found, seg, ok, terminal = branches.cond(cfg.select_branches, look, detect, nothing)
    stopped = res.stopped | (look & found)
    return stopped, (seg, ok & stopped, terminal & stopped)


def end_round(cfg: EgoConfig, problem: Problem, st: Rounds, res: lbfgs.LbfgsResult) -> Rounds:
    """EGO's decisions after a solver run: rebound, restart, refine, done (with a status)."""
    n, grid, i32 = problem.n, problem.grid, jnp.int32
    rebound = st.stage == REBOUND
    q = res.x
    current = Spline(q, n, st.dt)
    # A stopped run met an obstacle no pair handles: its segments are the next round's.
    stopped, (seg_r, ok_r, terminal) = _new_obstacle_stop(cfg, problem, st, res)

    def after_convergence() -> tuple:
        # A hit means a restart, with pairs along the optimised polygon.
        hit, t_hit = first_hit(cfg, grid, current)
        seg, ok = segments.polyline_segments(cfg, q, n, grid)
        return seg, ok, hit, t_hit

    def stopped_run() -> tuple:
        no = jnp.asarray(False)
        return jnp.zeros_like(seg_r), jnp.zeros_like(ok_r), no, jnp.zeros((), q.dtype)

    # Only one detector's result is used, so one problem runs only that one (a batch: both).
    seg_c, ok_c, hit, t_hit = branches.cond(
        cfg.select_branches, ~stopped, after_convergence, stopped_run
    )
    pending = jnp.where(stopped, seg_r, seg_c)
    pending_ok = jnp.where(stopped, ok_r, ok_c)
    rebounds = st.rebounds + stopped.astype(i32)
    restart = rebound & ~stopped & hit
    restarts = st.restarts + restart.astype(i32)
    rebound_fail = jnp.where(
        stopped,
        terminal | (rebounds > cfg.parameters.max_rebounds),
        hit & ((t_hit <= st.dt) | (restarts >= cfg.parameters.max_restarts)),
    )
    clear = rebound & ~stopped & ~hit
    feasible, ratio = _feasible(cfg, current)
    # The fitness term pulls a refined curve back toward its reference, so one refinement
    # can leave the limits exceeded (short hops: up to 2.5x a_max); reallocate again from
    # the refined curve, a bounded number of times, before calling the plan infeasible.
    again = ~rebound & ~hit & ~feasible & (st.refines < cfg.solver.max_refines)
    to_refine = (clear & ~feasible) | again
    ctrl_r, dt_r, ref_r = lax.cond(
        to_refine,
        lambda _: _refine_setup(cfg, current, ratio, problem.derivs, problem.ends, st.refines == 0),
        lambda _: (q, st.dt, st.ref),
        None,
    )
    refine_status = jnp.where(hit, Status.FAILED, jnp.where(feasible, Status.OK, Status.INFEASIBLE))
    status = jnp.where(rebound, jnp.where(clear, Status.OK, Status.FAILED), refine_status)
    done = jnp.where(rebound, rebound_fail | (clear & feasible), ~again)
    return st._replace(
        q=ctrl_r,
        dt=dt_r,
        ref=ref_r,
        lam=jnp.where(restart, 2.0 * st.lam, st.lam),
        stage=jnp.where(to_refine, REFINE, st.stage).astype(i32),
        rebounds=rebounds,
        restarts=restarts,
        pending=pending,
        pending_ok=pending_ok & ~to_refine,
        short=~stopped,
        iterations=st.iterations + res.iterations,
        evaluations=st.evaluations + res.evaluations,
        rounds=st.rounds + 1,
        refined=st.refined | to_refine,
        refines=st.refines + to_refine.astype(i32),
        done=done,
        status=status.astype(i32),
    )


def outcome(problem: Problem, st: Rounds) -> tuple[Spline, jax.Array, tuple, jax.Array]:
    """``(spline, status, counts, refined)`` of finished rounds (see :func:`optimize`)."""
    out = Spline(bspline.pad_after(st.q, problem.n), problem.n, st.dt)
    counts = (st.rebounds, st.restarts, st.iterations, st.evaluations, st.rounds)
    return out, st.status, counts, st.refined


def optimize(
    cfg: EgoConfig, grid: OccupancyGrid, spline: Spline, derivs: jax.Array, ends: jax.Array
) -> tuple[Spline, jax.Array, tuple, jax.Array]:
    """All rounds of one problem: a ``while_loop`` of rounds, each a ``while_loop`` of steps.

    ``ends`` holds the requested start and end states (rows position, velocity, acceleration),
    shape (2, 3, 3).

    Returns:
        ``(spline, status, counts, refined)`` with counts ``(rebounds, restarts, L-BFGS
        iterations, cost evaluations, rounds)``.
    """
    return optimize_problem(cfg, make_problem(cfg, grid, spline.n, derivs, ends), spline)


def optimize_problem(cfg: EgoConfig, problem: Problem, spline: Spline) -> tuple:
    """:func:`optimize` for a :class:`Problem` (the same nested loops)."""

    def one_round(carry: tuple) -> tuple:
        st, mem = carry
        st, solver = begin_round(cfg, problem, st, mem)
        fns = objective(cfg, problem, st)
        solver = lax.while_loop(lambda s: ~s.done, lambda s: solver_step(cfg, fns, s), solver)
        return end_round(cfg, problem, st, solver_result(solver)), solver.mem

    mem0 = lbfgs.empty_memory(cfg.solver.rebound.memory, spline.ctrl.size, spline.ctrl.dtype)
    st, _ = lax.while_loop(
        lambda c: ~c[0].done, one_round, (initial_rounds(cfg, problem, spline), mem0)
    )
    return outcome(problem, st)
