"""The replanning state machine (EGO ``ego_replan_fsm.cpp``) as a pure, jit-able step.

States: INIT, WAIT_TARGET, GEN_NEW_TRAJ, REPLAN_TRAJ, EXEC_TRAJ, EMERGENCY_STOP. One call of
:func:`fsm_step` is one 100 Hz tick; the safety check runs every ``safety_every`` ticks (20 Hz).

* WAIT_TARGET -> GEN_NEW_TRAJ on a goal; a goal arriving while executing triggers a replan.
* GEN_NEW_TRAJ plans from odometry (acceleration 0) with the polynomial initialisation, then with
  the random one while it keeps failing.
* EXEC_TRAJ: done at the end of a trajectory that ends at the goal; no replanning within
  ``thresh_no_replan`` of the goal; otherwise replan every ``thresh_replan`` metres of travel
  (EGO) or, if ``replan_period > 0``, every ``replan_period`` seconds (EGO-Swarm).
* REPLAN_TRAJ plans from the trajectory's own state at the current time, cycling through the
  PREVIOUS, POLYNOMIAL and RANDOM_POLYNOMIAL initialisations (one per tick; EGO tries all three
  in one call).
* Safety check: the rest of the trajectory (up to 2/3 of it while in its first 2/3) is sampled
  every 10 ms against the current map; on a hit a replan is tried at once; if it fails and the
  hit is less than ``emergency_time`` ahead: EMERGENCY_STOP (hover at the odometry position until
  the speed drops below 0.1 m/s, then GEN_NEW_TRAJ), else REPLAN_TRAJ.

Deviations, all toward failing closed: the global reference is the straight line from where the
goal arrived to the goal (EGO's min-snap through collinear way points is a straight path too); a
goal whose plan reports GOAL_IN_OBSTACLE is rejected; after ``max_failures`` consecutive failed
plans the machine hovers and reports FAILED instead of retrying forever.

Only one planner call per tick, inside ``lax.cond``, so a jitted single-drone loop pays for the
optimiser only on ticks that plan. Under ``vmap`` that ``cond`` becomes a select and every lane
would plan on every tick: batched callers use the two halves, :func:`fsm_decide` (which plan a
tick wants) and :func:`fsm_apply` (its outcome, or a deferral), and plan only the lanes they pick.
"""

from __future__ import annotations

import dataclasses
import enum
from typing import NamedTuple

import jax
import jax.numpy as jnp
from flax import struct
from jax import lax

from jaxfly.planner import bspline
from jaxfly.planner.bspline import Spline
from jaxfly.planner.config import EgoConfig, InitMode, Status
from jaxfly.planner.ego import PlanRequest, plan
from jaxfly.planner.numerics import masks
from jaxfly.planner.occupancy import OccupancyGrid, is_occupied


class Mode(enum.IntEnum):
    """FSM states (EGO's ``FSM_EXEC_STATE``)."""

    INIT = 0
    WAIT_TARGET = 1
    GEN_NEW_TRAJ = 2
    REPLAN_TRAJ = 3
    EXEC_TRAJ = 4
    EMERGENCY_STOP = 5


class Report(enum.IntEnum):
    """What the planner tells the layer above about the active goal.

    One type from end to end: the FSM emits these codes (int32 in traced code), the tick passes
    them through (:func:`jaxfly.stack.tick.tick`), and the supervisor takes them as they are
    (``jaxfly.stack.supervisor_events.PlannerReport``, ``supervisor_jax``'s ``status``); logs write
    the lower-case name.
    """

    NONE = 0
    DONE = 1
    REJECTED = 2
    FAILED = 3


@dataclasses.dataclass(frozen=True)
class FsmConfig:
    """FSM parameters (EGO ``advanced_param.xml``).

    Attributes:
        tick: FSM period [s] (100 Hz).
        safety_every: Ticks between safety checks (20 Hz).
        thresh_replan: Replan after this much travel along the trajectory [m].
        thresh_no_replan: No replanning this close to the goal [m].
        replan_period: If > 0, replan every this many seconds instead (EGO-Swarm's 1.0 s).
        emergency_time: Stop if an unavoidable collision is closer than this [s].
        stop_speed: Speed below which an emergency stop ends [m/s].
        max_failures: Consecutive failed plans before giving up (hover, report FAILED).
        goal_tolerance: A trajectory counts as ending at the goal within this distance [m].
        safety_samples: Samples of the safety check (10 ms apart, capped at this many).
    """

    tick: float = 0.01
    safety_every: int = 5
    thresh_replan: float = 1.5
    thresh_no_replan: float = 2.0
    replan_period: float = 0.0
    emergency_time: float = 1.0
    stop_speed: float = 0.1
    max_failures: int = 100
    goal_tolerance: float = 0.05
    safety_samples: int = 512


@struct.dataclass
class FsmState:
    """Everything the FSM remembers between ticks.

    Attributes:
        mode: :class:`Mode`.
        goal: Final goal (3,).
        line_start: Start of the straight global reference (3,).
        line_param: Arc length of the last local target along the reference [m].
        traj: The trajectory being flown.
        traj_start: Position where ``traj`` starts (3,).
        traj_to_goal: Whether ``traj`` ends at the goal.
        failures: Consecutive failed plans.
        tries: Replan attempts since the last success (selects the initialisation).
        tick: Tick counter (drives the 20 Hz safety check).
        key: PRNG key for the random initialisation.
        stop_sent: Whether the emergency hover trajectory has been issued.
    """

    mode: jax.Array
    goal: jax.Array
    line_start: jax.Array
    line_param: jax.Array
    traj: Spline
    traj_start: jax.Array
    traj_to_goal: jax.Array
    failures: jax.Array
    tries: jax.Array
    tick: jax.Array
    key: jax.Array
    stop_sent: jax.Array


class FsmInput(NamedTuple):
    """One tick's inputs.

    Attributes:
        position: Odometry position (3,).
        velocity: Odometry velocity (3,).
        traj_time: Progress along the active trajectory [s] (from the bridge).
        goal: Goal position (3,), read when ``new_goal``.
        new_goal: A goal arrived this tick.
    """

    position: jax.Array
    velocity: jax.Array
    traj_time: jax.Array
    goal: jax.Array
    new_goal: jax.Array


class FsmOutput(NamedTuple):
    """One tick's outputs.

    Attributes:
        new_trajectory: ``traj`` changed this tick (load it into the bridge).
        trajectory: The active trajectory.
        report: :class:`Report` for the layer above.
        planned: Whether the planner ran this tick.
        status: Its :class:`Status` (OK when it did not run).
    """

    new_trajectory: jax.Array
    trajectory: Spline
    report: jax.Array
    planned: jax.Array
    status: jax.Array


def fsm_init(ego: EgoConfig, position: jax.Array, key: jax.Array) -> FsmState:
    """A machine in INIT at ``position``, hovering there."""
    position = jnp.asarray(position, jnp.result_type(float))
    i32 = jnp.int32
    return FsmState(
        mode=jnp.asarray(Mode.INIT, i32),
        goal=position,
        line_start=position,
        line_param=jnp.zeros((), position.dtype),
        traj=bspline.hover_spline(position, ego.capacities.control_points),
        traj_start=position,
        traj_to_goal=jnp.asarray(False),
        failures=jnp.asarray(0, i32),
        tries=jnp.asarray(0, i32),
        tick=jnp.asarray(0, i32),
        key=key,
        stop_sent=jnp.asarray(False),
    )


def local_target(
    ego: EgoConfig, st: FsmState, start: jax.Array
) -> tuple[jax.Array, jax.Array, jax.Array, jax.Array]:
    """EGO ``getLocalTarget`` on the straight reference.

    The local target is the first point at least ``planning_horizon`` from ``start``, or the goal.

    Returns:
        (position, velocity, is_goal, arc length along the reference).
    """
    axis = st.goal - st.line_start
    length = jnp.linalg.norm(axis)
    u = axis / jnp.maximum(length, 1e-9)
    rel = start - st.line_start
    along = jnp.dot(rel, u)
    perp_sq = jnp.maximum(jnp.dot(rel, rel) - along * along, 0.0)
    h = ego.parameters.planning_horizon
    root = along + jnp.sqrt(jnp.maximum(h * h - perp_sq, 0.0))
    s = jnp.maximum(st.line_param, root)
    is_goal = s >= length
    s = jnp.minimum(s, length)
    pos = st.line_start + s * u
    braking = ego.parameters.max_vel**2 / (2.0 * ego.parameters.max_acc)
    vel = jnp.where(is_goal | (length - s < braking), 0.0, ego.parameters.max_vel) * u
    return pos, vel, is_goal, s


def first_collision(
    cfg: FsmConfig, ego: EgoConfig, grid: OccupancyGrid, traj: Spline, t_cur: jax.Array
) -> tuple[jax.Array, jax.Array]:
    """Safety check: (hit, time of the hit) on the rest of ``traj``, every 10 ms."""
    dur = traj.duration
    end = jnp.where(t_cur < dur * 2.0 / 3.0, dur * 2.0 / 3.0, dur)
    step = jnp.maximum((end - t_cur) / cfg.safety_samples, 0.01)
    times = t_cur + jnp.arange(cfg.safety_samples, dtype=dur.dtype) * step
    live = times <= end
    occ = is_occupied(grid, bspline.sample(traj, times)) & live
    return jnp.any(occ), times[masks.first_index(occ)]


def _request(
    ego: EgoConfig,
    st: FsmState,
    start: jax.Array,
    target: tuple,
    mode: jax.Array,
    key: jax.Array,
    t_cur: jax.Array,
) -> PlanRequest:
    return PlanRequest(
        start=start,
        target=jnp.stack(target[:2]),
        mode=mode.astype(jnp.int32),
        key=key,
        failures=st.failures,
        previous=st.traj,
        previous_time=t_cur,
    )


class FsmDecision(NamedTuple):
    """What a tick decided before planning (:func:`fsm_decide`), for :func:`fsm_apply`.

    Attributes:
        state: The machine with the tick's goal taken in (before the plan's outcome).
        mode: The mode after the tick's bookkeeping (new goal, done, replan due).
        need_plan: The tick wants a plan.
        plan_gen: It is a first plan from odometry (GEN_NEW_TRAJ).
        plan_replan: It is a replan from the trajectory's own state (or a safety hit).
        danger: The safety check hit the trajectory this tick.
        done: The trajectory ended at the goal this tick.
        t_cur: Progress along the active trajectory [s].
        t_hit: Time of the safety check's hit [s].
        lt_goal: The local target is the goal.
        lt_param: Its arc length along the reference [m].
        key: The machine's next PRNG key.
        request: The plan the tick wants (read only when ``need_plan``).
    """

    state: FsmState
    mode: jax.Array
    need_plan: jax.Array
    plan_gen: jax.Array
    plan_replan: jax.Array
    danger: jax.Array
    done: jax.Array
    t_cur: jax.Array
    t_hit: jax.Array
    lt_goal: jax.Array
    lt_param: jax.Array
    key: jax.Array
    request: PlanRequest


def fsm_decide(
    cfg: FsmConfig, ego: EgoConfig, st: FsmState, obs: FsmInput, grid: OccupancyGrid
) -> FsmDecision:
    """The first half of a tick: bookkeeping, the safety check and the plan it wants, if any.

    :func:`fsm_step` is ``fsm_decide``, the planner when ``need_plan``, then :func:`fsm_apply`;
    a batched caller may plan only some of the lanes that want one (the others wait, flying
    their current trajectory) and apply each lane's outcome.
    """
    i32 = jnp.int32
    mode = jnp.where(st.mode == Mode.INIT, Mode.WAIT_TARGET, st.mode).astype(i32)
    # A new goal: (re)start the reference line from here.
    new_goal = obs.new_goal
    st = st.replace(
        goal=jnp.where(new_goal, obs.goal, st.goal),
        line_start=jnp.where(new_goal, obs.position, st.line_start),
        line_param=jnp.where(new_goal, 0.0, st.line_param),
        failures=jnp.where(new_goal, 0, st.failures),
        tries=jnp.where(new_goal, 0, st.tries),
    )
    executing = (mode == Mode.EXEC_TRAJ) | (mode == Mode.REPLAN_TRAJ)
    mode = jnp.where(
        new_goal, jnp.where(executing, Mode.REPLAN_TRAJ, Mode.GEN_NEW_TRAJ), mode
    ).astype(i32)
    t_cur = jnp.minimum(obs.traj_time, st.traj.duration)
    pos_cur = bspline.evaluate(st.traj, t_cur)
    # EXEC_TRAJ bookkeeping.
    at_end = t_cur > st.traj.duration - 0.01
    near_goal = jnp.linalg.norm(st.goal - pos_cur) < cfg.thresh_no_replan
    travelled = jnp.linalg.norm(st.traj_start - pos_cur) >= cfg.thresh_replan
    timed = (cfg.replan_period > 0.0) & (t_cur >= cfg.replan_period)
    exec_now = mode == Mode.EXEC_TRAJ
    done = exec_now & at_end & st.traj_to_goal
    want_replan = exec_now & ~done & (at_end | (~near_goal & (travelled | timed)))
    mode = jnp.where(done, Mode.WAIT_TARGET, jnp.where(want_replan, Mode.REPLAN_TRAJ, mode)).astype(
        i32
    )
    # 20 Hz safety check of the flown trajectory.
    check = ((st.tick % cfg.safety_every) == 0) & (
        (mode == Mode.EXEC_TRAJ) | (mode == Mode.REPLAN_TRAJ)
    )
    hit, t_hit = first_collision(cfg, ego, grid, st.traj, t_cur)
    danger = check & hit
    # One plan per tick.
    plan_gen = mode == Mode.GEN_NEW_TRAJ
    plan_replan = (mode == Mode.REPLAN_TRAJ) | danger
    need_plan = plan_gen | plan_replan
    key, sub = jax.random.split(st.key)
    traj_p, traj_v, traj_a = bspline.state_at(st.traj, t_cur)
    odom_start = jnp.stack([obs.position, obs.velocity, jnp.zeros(3, obs.position.dtype)])
    traj_state = jnp.stack([traj_p, traj_v, traj_a])
    start = jnp.where(plan_gen, odom_start, traj_state)
    lt_pos, lt_vel, lt_goal, lt_param = local_target(ego, st, start[0])
    replan_modes = jnp.array(
        [InitMode.PREVIOUS, InitMode.POLYNOMIAL, InitMode.RANDOM_POLYNOMIAL], i32
    )
    gen_mode = jnp.where(st.failures > 0, InitMode.RANDOM_POLYNOMIAL, InitMode.POLYNOMIAL)
    init_mode = jnp.where(plan_gen, gen_mode, replan_modes[st.tries % 3])
    req = _request(ego, st, start, (lt_pos, lt_vel), init_mode, sub, t_cur)
    return FsmDecision(
        state=st,
        mode=mode,
        need_plan=need_plan,
        plan_gen=plan_gen,
        plan_replan=plan_replan,
        danger=danger,
        done=done,
        t_cur=t_cur,
        t_hit=t_hit,
        lt_goal=lt_goal,
        lt_param=lt_param,
        key=key,
        request=req,
    )


def fsm_apply(
    cfg: FsmConfig,
    ego: EgoConfig,
    d: FsmDecision,
    obs: FsmInput,
    new_traj: Spline,
    status: jax.Array,
    ran: jax.Array,
) -> tuple[FsmState, FsmOutput]:
    """The second half of a tick: the plan's outcome (or its absence) applied.

    Args:
        cfg: FSM parameters.
        ego: Planner parameters.
        d: The tick's :func:`fsm_decide`.
        obs: The tick's inputs.
        new_traj: The plan's trajectory (read only when ``ran``).
        status: Its :class:`Status` (read only when ``ran``).
        ran: Whether the planner ran on ``d.request``. ``need_plan & ~ran`` is a deferred plan:
            nothing fails, the trajectory stays, and a safety hit leaves the machine in
            REPLAN_TRAJ, so the next tick asks again.

    Returns:
        ``(state, output)`` as :func:`fsm_step`.
    """
    i32 = jnp.int32
    st, mode, need_plan, danger = d.state, d.mode, d.need_plan, d.danger
    ran = jnp.asarray(ran, bool) & need_plan
    ok = ran & (status == Status.OK)
    failed = ran & ~ok
    deferred = need_plan & ~ran
    rejected = failed & (status == Status.GOAL_IN_OBSTACLE) & d.lt_goal
    failures = jnp.where(ok, 0, st.failures + failed.astype(i32))
    give_up = (failed & ~rejected) & (failures >= cfg.max_failures)
    emergency = failed & danger & ~rejected & (d.t_hit - d.t_cur < cfg.emergency_time)
    # Apply.
    mode_after = jnp.where(ok, Mode.EXEC_TRAJ, mode)
    mode_after = jnp.where((failed | deferred) & danger & ~emergency, Mode.REPLAN_TRAJ, mode_after)
    mode_after = jnp.where(emergency, Mode.EMERGENCY_STOP, mode_after)
    mode_after = jnp.where(rejected | give_up, Mode.WAIT_TARGET, mode_after)
    # Emergency stop: one hover trajectory at the odometry position, then wait to slow down.
    in_stop = mode_after == Mode.EMERGENCY_STOP
    send_stop = in_stop & ~st.stop_sent
    hover = bspline.hover_spline(obs.position, ego.capacities.control_points).replace(
        dt=st.traj.dt * 0.0 + 1.0
    )
    settled = in_stop & st.stop_sent & (jnp.linalg.norm(obs.velocity) < cfg.stop_speed)
    mode_after = jnp.where(settled, Mode.GEN_NEW_TRAJ, mode_after).astype(i32)
    hold = send_stop | rejected | give_up
    traj = jax.tree_util.tree_map(
        lambda h, n, o: jnp.where(hold, h, jnp.where(ok, n, o)), hover, new_traj, st.traj
    )
    report = jnp.where(d.done, Report.DONE, Report.NONE)
    report = jnp.where(rejected, Report.REJECTED, jnp.where(give_up, Report.FAILED, report))
    start = d.request.start
    st_new = st.replace(
        mode=mode_after,
        line_param=jnp.where(ok, d.lt_param, st.line_param),
        traj=traj,
        traj_start=jnp.where(ok, start[0], jnp.where(hold, obs.position, st.traj_start)),
        traj_to_goal=jnp.where(ok, d.lt_goal, jnp.where(hold, False, st.traj_to_goal)),
        failures=jnp.where(hold, 0, failures),
        tries=jnp.where(ok | hold, 0, st.tries + (d.plan_replan & failed).astype(i32)),
        tick=st.tick + 1,
        key=d.key,
        stop_sent=jnp.where(in_stop, st.stop_sent | send_stop, False),
    )
    out = FsmOutput(
        new_trajectory=ok | hold,
        trajectory=traj,
        report=report.astype(i32),
        planned=ran,
        status=jnp.where(ran, status, Status.OK).astype(i32),
    )
    return st_new, out


def fsm_step(
    cfg: FsmConfig, ego: EgoConfig, st: FsmState, obs: FsmInput, grid: OccupancyGrid
) -> tuple[FsmState, FsmOutput]:
    """Advances the machine by one tick (see the module docstring)."""
    d = fsm_decide(cfg, ego, st, obs, grid)

    def run(r: PlanRequest) -> tuple[Spline, jax.Array]:
        res = plan(ego, grid, r)
        return res.spline, res.status

    def idle(r: PlanRequest) -> tuple[Spline, jax.Array]:
        return d.state.traj, jnp.asarray(Status.OK, jnp.int32)

    new_traj, status = lax.cond(d.need_plan, run, idle, d.request)
    return fsm_apply(cfg, ego, d, obs, new_traj, status, d.need_plan)
