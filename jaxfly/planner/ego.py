"""EGO-Planner's optimisation as the C++ runs it, in one jit-able, vmap-able function.

:func:`plan` takes one request (start state, local target, how to initialise) and one inflated
occupancy grid and returns a B-spline and a :class:`~jaxfly.planner.config.Status`:

1. initial path (``init.py``) and its B-spline fit, control points about ``ctrl_pt_dist`` apart;
2. colliding segments of the control polygon, a wavefront guide path around each and the {p, v}
   pairs it yields (``segments.py``, ``guide.py``);
3. L-BFGS on ``ls Js + lc Jc + ld Jd`` (``costs.py``, ``lbfgs.py``); a run stops early when a
   control point enters an obstacle no pair handles (a *rebound*: new pairs, restart, at most
   20), and after a converged run the first ``check_fraction`` of the curve is sampled: a hit
   adds pairs along the optimised polygon, doubles lc and restarts (at most 3 runs);
4. if velocity or acceleration exceed the limits, time is stretched by
   ``max(V/v_max, sqrt(A/a_max))``, the curve refitted and refined on ``ls Js + lf Jf + ld Jd``.

Fixed shapes throughout (``EgoConfig.capacity`` control points, masks), so ``jax.vmap(plan)``
plans thousands of problems at once; each loop is a ``lax.while_loop`` with a done flag.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
from flax import struct
from jax import lax

from jaxfly.planner import bspline, costs, guide, init, lbfgs, segments
from jaxfly.planner.bspline import Spline
from jaxfly.planner.config import EgoConfig, InitMode, Status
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


@struct.dataclass
class PlanResult:
    """Outcome of :func:`plan`.

    Attributes:
        spline: The trajectory (valid when ``status == OK``; otherwise the best attempt).
        status: :class:`Status` (int32 scalar).
        rebounds: Rebounds used.
        restarts: Restarts used.
        iterations: L-BFGS iterations over all runs (refinement included).
        refined: Whether time reallocation and refinement ran.
    """

    spline: Spline
    status: jax.Array
    rebounds: jax.Array
    restarts: jax.Array
    iterations: jax.Array
    refined: jax.Array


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
        previous = bspline.hover_spline(start_pos, cfg.capacity)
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
    """The fitted initial B-spline and its boundary derivatives (4, 3)."""
    poly = init.polynomial(cfg, req.start, req.target)
    rand = init.random_polynomial(cfg, req.start, req.target, req.key, req.failures)
    prev = init.from_previous(
        cfg, req.previous, req.previous_time, req.target, cfg.planning_horizon
    )
    use_prev = (req.mode == InitMode.PREVIOUS) & prev.ok
    use_rand = req.mode == InitMode.RANDOM_POLYNOMIAL
    path = jax.tree_util.tree_map(
        lambda a, b, c: jnp.where(use_prev, a, jnp.where(use_rand, b, c)), prev, rand, poly
    )
    ctrl = bspline.fit_waypoints(path.points, path.count, path.ts, *path.derivatives)
    return Spline(ctrl=ctrl, n=path.count + 2, dt=path.ts), path.derivatives


def first_hit(cfg: EgoConfig, grid: OccupancyGrid, spline: Spline) -> tuple[jax.Array, jax.Array]:
    """Samples ``[0, check_fraction T)`` densely; returns (any hit, time of the first hit)."""
    m = cfg.check_samples
    times = jnp.arange(m, dtype=spline.dt.dtype) / m * (cfg.check_fraction * spline.duration)
    occ = is_occupied(grid, bspline.sample(spline, times))
    return jnp.any(occ), times[jnp.argmax(occ)]


REBOUND, REFINE = 0, 1  # optimisation stages of the loop below


class _Loop(NamedTuple):
    q: jax.Array  # control points
    dt: jax.Array  # knot interval (changes when time is reallocated)
    ref: jax.Array  # refinement reference points
    pairs: tuple  # {p, v} pairs: anchors, directions, valid, per-point count
    lam: jax.Array  # current collision weight (doubled on restarts)
    stage: jax.Array  # REBOUND or REFINE
    rebounds: jax.Array
    restarts: jax.Array
    pending: jax.Array  # segments whose pairs the next round adds
    pending_ok: jax.Array
    short: jax.Array  # apply EGO's one-index-segment corner case (initControlPoints only)
    iterations: jax.Array
    refined: jax.Array
    refines: jax.Array  # refinement rounds so far
    done: jax.Array
    status: jax.Array


def _empty_pairs(cfg: EgoConfig, dtype: jnp.dtype) -> tuple:
    cap, k = cfg.capacity, cfg.pairs_per_point
    return (
        jnp.zeros((cap, k, 3), dtype),
        jnp.zeros((cap, k, 3), dtype),
        jnp.zeros((cap, k), bool),
        jnp.zeros((cap,), jnp.int32),
    )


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
    j = jnp.arange(cfg.capacity - 2)
    times = jnp.minimum(j, stretched.n - 3).astype(stretched.dt.dtype) * stretched.dt
    return stretched.ctrl, stretched.dt, bspline.sample(stretched, times)


def _feasible(cfg: EgoConfig, spline: Spline) -> tuple[jax.Array, jax.Array]:
    return bspline.check_feasibility(spline, cfg.max_vel, cfg.max_acc, cfg.feasibility_tolerance)


def optimize(
    cfg: EgoConfig, grid: OccupancyGrid, spline: Spline, derivs: jax.Array, ends: jax.Array
) -> tuple[Spline, jax.Array, jax.Array, jax.Array, jax.Array, jax.Array]:
    """``initControlPoints`` + ``rebound_optimize`` + (if needed) ``refineTrajAlgo``.

    One ``while_loop`` whose every round runs one L-BFGS (a single compiled solver for both
    stages, with the stage selecting weights and tolerance):

    * REBOUND round: add pairs for the pending segments, minimise ``ls Js + lc Jc + ld Jd``;
      stopped by a new obstacle -> rebound (pending = its segments); converged and the curve
      hits -> restart (pending = polyline segments, lc doubled); converged and clear -> done if
      feasible, else stretch time and go to REFINE.
    * REFINE round: minimise ``ls Js + lf Jf + ld Jd``; a hit fails the plan; limits still
      exceeded: stretch all intervals (``ends`` re-imposed exactly) and refine again, at most
      ``max_refines`` rounds in all, then INFEASIBLE.

    ``ends`` holds the requested start and end states (rows position, velocity, acceleration),
    shape (2, 3, 3).

    Returns:
        (spline, status, rebounds, restarts, L-BFGS iterations, refined).
    """
    n = spline.n
    free = costs.free_mask(n, cfg.capacity)
    seg0, ok0 = segments.polyline_segments(cfg, spline.ctrl, n, grid)
    weights = (cfg.lambda_smooth, cfg.lambda_feasibility)
    limits = (cfg.max_vel, cfg.max_acc)
    i32 = jnp.int32
    dtype = spline.ctrl.dtype

    def body(st: _Loop) -> _Loop:
        rebound = st.stage == REBOUND

        def add(pairs: tuple) -> tuple:
            spans = segments.separate(st.pending, st.pending_ok)
            p, v, has = guide.pairs_for_segments(
                cfg, grid, st.q, st.pending, spans, st.pending_ok, st.short
            )
            return guide.append_pairs(pairs, p, v, has)

        pairs = lax.cond(rebound & jnp.any(st.pending_ok), add, lambda pr: pr, st.pairs)
        pv = pairs[:3]
        lam_c = jnp.where(rebound, st.lam, 0.0)
        lam_f = jnp.where(rebound, 0.0, cfg.lambda_fitness)

        def vg(x: jax.Array) -> tuple[tuple[jax.Array, jax.Array], jax.Array]:
            value, grad = costs.combined_value_and_grad(
                x, n, st.dt, pv, st.ref, lam_c, lam_f, weights, cfg.clearance, limits
            )
            return value, jnp.where(free[:, None], grad, 0.0)

        def stop(x: jax.Array, smooth: jax.Array, evals: jax.Array) -> jax.Array:
            per_point = smooth / jnp.maximum(n - 6, 1).astype(smooth.dtype)
            ready = rebound & (evals > cfg.rebound_min_evaluations)
            ready = ready & (per_point < cfg.rebound_smoothness)
            return ready & segments.has_new_obstacle(cfg, x, n, grid, pv)

        g_eps = jnp.where(rebound, cfg.rebound.g_epsilon, cfg.refine.g_epsilon)
        res = lbfgs.minimize(
            vg,
            st.q,
            cfg.rebound,
            stop,
            variables=free[:, None],
            g_epsilon=g_eps,
            x_scale=cfg.gradient_scale,
        )
        q = res.x
        current = Spline(q, n, st.dt)
        hit, t_hit = first_hit(cfg, grid, current)
        # Rebound: the run met an obstacle no pair handles.
        seg_r, ok_r, _, terminal = segments.new_obstacle_segments(cfg, q, n, grid, pv)
        rebounds = st.rebounds + res.stopped.astype(i32)
        # Restart: converged, but the curve hits; add pairs along the optimised polygon.
        seg_p, ok_p = segments.polyline_segments(cfg, q, n, grid)
        restart = rebound & ~res.stopped & hit
        restarts = st.restarts + restart.astype(i32)
        rebound_fail = jnp.where(
            res.stopped,
            terminal | (rebounds > cfg.max_rebounds),
            hit & ((t_hit <= st.dt) | (restarts >= cfg.max_restarts)),
        )
        clear = rebound & ~res.stopped & ~hit
        feasible, ratio = _feasible(cfg, current)
        # The fitness term pulls a refined curve back toward its reference, so one refinement
        # can leave the limits exceeded (short hops: up to 2.5x a_max); reallocate again from
        # the refined curve, a bounded number of times, before calling the plan infeasible.
        again = ~rebound & ~hit & ~feasible & (st.refines < cfg.max_refines)
        to_refine = (clear & ~feasible) | again
        ctrl_r, dt_r, ref_r = lax.cond(
            to_refine,
            lambda _: _refine_setup(cfg, current, ratio, derivs, ends, st.refines == 0),
            lambda _: (q, st.dt, st.ref),
            None,
        )
        refine_status = jnp.where(
            hit, Status.FAILED, jnp.where(feasible, Status.OK, Status.INFEASIBLE)
        )
        status = jnp.where(rebound, jnp.where(clear, Status.OK, Status.FAILED), refine_status)
        done = jnp.where(rebound, rebound_fail | (clear & feasible), ~again)
        return _Loop(
            q=ctrl_r,
            dt=dt_r,
            ref=ref_r,
            pairs=pairs,
            lam=jnp.where(restart, 2.0 * st.lam, st.lam),
            stage=jnp.where(to_refine, REFINE, st.stage).astype(i32),
            rebounds=rebounds,
            restarts=restarts,
            pending=jnp.where(res.stopped, seg_r, seg_p),
            pending_ok=jnp.where(res.stopped, ok_r, ok_p) & ~to_refine,
            short=~res.stopped,
            iterations=st.iterations + res.iterations,
            refined=st.refined | to_refine,
            refines=st.refines + to_refine.astype(i32),
            done=done,
            status=status.astype(i32),
        )

    st = _Loop(
        q=spline.ctrl,
        dt=spline.dt,
        ref=jnp.zeros((cfg.capacity - 2, 3), dtype),
        pairs=_empty_pairs(cfg, dtype),
        lam=jnp.asarray(cfg.lambda_collision, dtype),
        stage=jnp.asarray(REBOUND, i32),
        rebounds=jnp.asarray(0, i32),
        restarts=jnp.asarray(0, i32),
        pending=seg0,
        pending_ok=ok0,
        short=jnp.asarray(True),
        iterations=jnp.asarray(0, i32),
        refined=jnp.asarray(False),
        refines=jnp.asarray(0, i32),
        done=jnp.asarray(False),
        status=jnp.asarray(Status.FAILED, i32),
    )
    st = lax.while_loop(lambda s: ~s.done, body, st)
    out = Spline(bspline.pad_after(st.q, n), n, st.dt)
    return out, st.status, st.rebounds, st.restarts, st.iterations, st.refined


def _validity(cfg: EgoConfig, grid: OccupancyGrid, req: PlanRequest) -> jax.Array:
    """Status of the request before any optimisation (OK when it may be planned)."""
    finite = jnp.all(jnp.isfinite(req.start)) & jnp.all(jnp.isfinite(req.target))
    close = jnp.linalg.norm(req.target[0] - req.start[0]) < cfg.min_distance
    start_blocked = is_occupied(grid, req.start[0])
    goal_blocked = is_occupied(grid, req.target[0])
    status = jnp.where(goal_blocked, Status.GOAL_IN_OBSTACLE, Status.OK)
    status = jnp.where(close | start_blocked | ~finite, Status.INFEASIBLE, status)
    return status.astype(jnp.int32)


def plan(cfg: EgoConfig, grid: OccupancyGrid, req: PlanRequest) -> PlanResult:
    """Plans one trajectory (jit with ``cfg`` static; vmap over ``grid`` and/or ``req``).

    Raises:
        ValueError: At trace time, for settings the fixed shapes cannot hold.
    """
    cfg.validate()
    i32 = jnp.int32
    pre = _validity(cfg, grid, req)
    # Rejected requests still flow through the (vmapped) optimiser; keep them finite and
    # non-degenerate so they cost nothing unusual, then discard the result.
    start = jnp.where(jnp.isfinite(req.start), req.start, 0.0)
    offset = jnp.zeros_like(req.target).at[0, 0].set(1.0)
    target = jnp.where(pre == Status.OK, req.target, start[:2] + offset)
    spline0, derivs = initial_spline(cfg, req.replace(start=start, target=target))

    def run(_: None) -> tuple:
        goal_state = jnp.concatenate([target, jnp.zeros((1, 3), target.dtype)])
        return optimize(cfg, grid, spline0, derivs, jnp.stack([start, goal_state]))

    def skip(_: None) -> tuple:
        zero = jnp.asarray(0, i32)
        hover = bspline.hover_spline(start[0], cfg.capacity).replace(dt=spline0.dt * 0 + 1.0)
        return hover, pre, zero, zero, zero, jnp.asarray(False)

    sp, status, rebounds, restarts, iters, refined = lax.cond(pre == Status.OK, run, skip, None)
    return PlanResult(
        spline=sp,
        status=status,
        rebounds=rebounds,
        restarts=restarts,
        iterations=iters,
        refined=refined,
    )
