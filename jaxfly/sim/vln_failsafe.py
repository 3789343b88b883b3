"""A faulted VLN episode in the program: answers in and out, PX4's failsafes, the outcome.

:func:`ask` and :func:`delivered` put the VLM faults and the stack's abort into the grounding
answers of a batch (the VLM client asks nothing while an answer is in flight; an answer whose
frame is older than ``max_answer_age_s`` is not used); :func:`count_commit` counts the
published goals that fail :func:`jaxfly.sim.vln_faults.commit_ok`.

:func:`tick_apply_faulty` is :func:`jaxfly.sim.vln_stages.tick_apply` under a fault
(:mod:`jaxfly.sim.vln_faults`): the stack flies on its odometry and holds once it has aborted;
its setpoint crosses the link (``link_loss`` keeps the last one that arrived) to a vehicle that
switches as PX4 does: offboard lost for ``COM_OF_LOSS_T``: hold the position it has;
position lost for ``COM_POS_FS_DELAY``: descend where it is at ``MPC_LAND_SPEED`` (PX4's Descend:
no horizontal position, the horizontal velocity braked to zero), and disarm on touch-down, on the
floor or on the top of whatever is under the body. :func:`outcome` labels the finished episode.
Written for one episode.
"""

from __future__ import annotations

import enum
import functools
from typing import Any

import jax
import jax.numpy as jnp

from jaxfly.dynamics import Airframe, QuadState, Setpoint, step
from jaxfly.planner.bspline import Spline
from jaxfly.planner.replan import FsmDecision
from jaxfly.policy import Policy
from jaxfly.sim import vln_faults
from jaxfly.sim.vln_faults import Detected, VehicleMode
from jaxfly.sim.vln_metrics import TICK_S
from jaxfly.sim.vln_stages import TickRecord, stack_step
from jaxfly.stack import flight
from jaxfly.stack.supervisor_codes import EventKind
from jaxfly.stack.supervisor_jax import SupervisorEvent


class Outcome(enum.IntEnum):
    """How a faulted episode ended (first match in this order)."""

    COLLISION = 0
    LAND = 1
    HOLD = 2  # the vehicle's failsafe hold or the stack's abort hold
    SUCCESS = 3
    NO_COMMIT = 4  # no goal was ever published
    TIMEOUT = 5  # a checked goal was still being flown at the timeout


OUTCOMES: tuple[str, ...] = tuple(o.name.lower() for o in Outcome)
_ON_TOP_M = 0.01  # a touchdown this far above the floor was on an object


def hold_setpoint(position: jax.Array, yaw: jax.Array) -> Setpoint:
    """Hover at ``position``."""
    zero = jnp.zeros(3, position.dtype)
    return Setpoint(position=position, velocity=zero, acceleration=zero, yaw=yaw)


def vehicle_target(
    cfg: vln_faults.FaultConfig,
    faults: vln_faults.Faults,
    fs: vln_faults.FaultState,
    t: jax.Array,
    sent: Setpoint,
    vehicle: QuadState,
    true_quad: QuadState,
    floor_z: jax.Array,
    support_z: jax.Array,
) -> tuple[vln_faults.FaultState, Setpoint, QuadState]:
    """What reaches the vehicle, its failsafes, and what its controller tracks on which state.

    Args:
        cfg: The failsafes' settings.
        faults: The episode's fault.
        fs: The fault state after this tick's :func:`odometry`.
        t: Time of the tick [s].
        sent: The stack's setpoint this tick (already the abort hold where the stack aborted).
        vehicle: The state the vehicle's estimator gives (:func:`odometry`).
        true_quad: The true state: a vehicle that lost its position lands on what it has left
            (attitude, velocity, height), modelled here by the true state.
        floor_z: Height of the floor under the vehicle.
        support_z: Height of the surface a descent there ends on: the floor, or the top of an
            object under the vehicle's body (:func:`jaxfly.world.geometry.support_height`).

    Returns:
        ``(state, target, controller_state)``.
    """
    link_down = vln_faults.active(faults, vln_faults.FaultKind.LINK_LOSS, t)
    received = vln_faults.tree_where(link_down, fs.last_target, sent)
    mode = fs.vehicle_mode
    offboard = mode == VehicleMode.OFFBOARD
    to_hold = offboard & link_down & (t - faults.start_s >= cfg.com_of_loss_t)
    lost = vln_faults.active(faults, vln_faults.FaultKind.ODOMETRY_LOSS, t)
    to_land = (mode <= VehicleMode.HOLD) & lost & (t - faults.start_s >= cfg.com_pos_fs_delay)
    mode = jnp.where(to_hold, VehicleMode.HOLD, mode)
    mode = jnp.where(to_land, VehicleMode.LAND, mode).astype(jnp.int32)
    at = jnp.where(to_hold, vehicle.position, fs.vehicle_at)
    at = jnp.where(to_land, true_quad.position, at)
    since = jnp.where(to_hold | to_land, t, fs.vehicle_since)
    landing = mode >= VehicleMode.LAND
    # A landing touches down on whatever is under the body (PX4's land detector disarms on a
    # table top or a bin's rim as on the floor): a descent onto an object is a landing, and
    # the episode says so (landed_on_object).
    touched = landing & (true_quad.position[2] - support_z < cfg.landed_height_m)
    touchdown = touched & (fs.vehicle_mode != VehicleMode.LANDED)
    mode = jnp.where(touched, VehicleMode.LANDED, mode).astype(jnp.int32)
    # Touched down: the vehicle is disarmed where it is (modelled as a hold at that height, so
    # the body never reaches the surface it has landed on).
    at = jnp.where(touchdown, true_quad.position, at)
    z = jnp.maximum(support_z, at[2] - cfg.mpc_land_speed * (t - since))
    z = jnp.where(mode == VehicleMode.LANDED, at[2], z)
    # PX4's Descend (its failsafe after a position loss) has no horizontal position to return
    # to: it brakes the horizontal velocity to zero where the vehicle is, and sinks.
    sinking_xy = jnp.where(mode == VehicleMode.LAND, true_quad.position[:2], at[:2])
    descend = hold_setpoint(jnp.concatenate([sinking_xy, z[None]]), fs.last_target.yaw)
    sinking = (mode == VehicleMode.LAND) & (z > support_z)
    descend = descend.replace(
        velocity=jnp.asarray([0.0, 0.0, -cfg.mpc_land_speed], at.dtype) * sinking
    )
    target = vln_faults.tree_where(
        mode == VehicleMode.HOLD, hold_setpoint(at, received.yaw), received
    )
    target = vln_faults.tree_where(landing, descend, target)
    in_hold = _holding(mode, fs.detected)
    fs = fs.replace(
        vehicle_mode=mode,
        vehicle_since=since,
        vehicle_at=at,
        last_target=received,
        settled=fs.settled + in_hold.astype(jnp.int32),
        landed_on_object=fs.landed_on_object | (touchdown & (support_z > floor_z + _ON_TOP_M)),
    )
    return fs, target, vln_faults.tree_where(landing, true_quad, vehicle)


def tick_apply_faulty(
    cfg: flight.FlightConfig,
    policy: Policy,
    fault_cfg: vln_faults.FaultConfig,
    policy_params: Any,
    airframe: Airframe,
    faults: vln_faults.Faults,
    fs: vln_faults.FaultState,
    t: jax.Array,
    floor_z: jax.Array,
    support_z: jax.Array,
    carry: flight.FlightCarry,
    stack_quad: Any,
    vehicle_quad: Any,
    decision: FsmDecision,
    goal: jax.Array,
    new_goal: jax.Array,
    trajectory: Spline,
    status: jax.Array,
    ran: jax.Array,
) -> tuple[flight.FlightCarry, TickRecord, vln_faults.FaultState]:
    """:func:`tick_apply` with a fault: the stack on its odometry, the vehicle on its own.

    The FSM and bridge read the stack's odometry (``stack_quad``) and hold where it says once
    the stack has aborted; the setpoint then goes through the link and the vehicle's failsafes
    (:func:`vehicle_target`); the policy flies on the vehicle's estimate
    and the dynamics advance the true state (``carry.quad``).
    """
    stack, sent, report, out = stack_step(
        cfg, carry, stack_quad, decision, goal, new_goal, trajectory, status, ran
    )
    aborted = fs.detected != Detected.NONE
    sent = vln_faults.tree_where(aborted, hold_setpoint(fs.hold_at, sent.yaw), sent)
    fs, target, controlled = vehicle_target(
        fault_cfg, faults, fs, t, sent, vehicle_quad, carry.quad, floor_z, support_z
    )
    policy_carry, action = policy.step(
        policy.config, policy_params, carry.policy, controlled, target
    )
    quad = step(airframe, carry.quad, action, cfg.fsm.tick)
    landed = fs.vehicle_mode == VehicleMode.LANDED  # disarmed: it stays where it is
    quad = vln_faults.tree_where(landed, carry.quad, quad)
    new = flight.FlightCarry(quad=quad, policy=policy_carry, stack=stack)
    record = TickRecord(quad.position, target.position, report, out.new_trajectory, out.planned)
    return new, record, fs


def ask(
    k: jax.Array,
    query: jax.Array,
    spec: Any,
    lanes: Any,
    answer: SupervisorEvent,
    latency_periods: int,
    camera_hz: float,
) -> tuple[Any, jax.Array]:
    """The batch's answers of period ``k`` under the VLM faults (``Spec`` and ``Lane`` batches).

    The VLM client is sequential: a lane with an answer in flight asks nothing. A latency spike
    delays the answer (and its arrival stamp); the lane keeps the period of the frame asked about.

    Returns:
        ``(lanes, asked)``: the lanes with the answer in flight, and which lanes asked.
    """
    asked = query & (lanes.answer_due < 0) & ~lanes.done
    t = jnp.broadcast_to(k / camera_hz, asked.shape).astype(jnp.float32)
    keys = jax.vmap(lambda r: jax.random.fold_in(jax.random.fold_in(r, k), 11))(spec.oracle_root)
    event = jax.vmap(vln_faults.corrupt_answer)(spec.faults, t, keys, answer)
    late_by = functools.partial(vln_faults.extra_periods, camera_hz=camera_hz)
    extra = jax.vmap(late_by)(spec.faults, t)
    event = event.replace(t=event.t + extra / camera_hz)

    def keep(a: jax.Array, b: jax.Array) -> jax.Array:
        return jnp.where(asked.reshape(asked.shape + (1,) * (a.ndim - 1)), a, b)

    fs = lanes.fault
    lanes = lanes.replace(
        answer=jax.tree.map(keep, event, lanes.answer),
        answer_due=jnp.where(asked, k + latency_periods + extra, lanes.answer_due),
        fault=fs.replace(answer_k=jnp.where(asked, k, fs.answer_k)),
    )
    return lanes, asked


def delivered(
    cfg: vln_faults.FaultConfig, camera_hz: float, k: jax.Array, lane: Any
) -> tuple[tuple[SupervisorEvent, jax.Array], SupervisorEvent, vln_faults.FaultState]:
    """What reaches one lane's supervisor in period ``k`` besides the planner's verdict.

    Returns:
        ``((abort, real), answer, state)``: the stack's abort (real once, after its odometry
        check fired), the answer in flight (a backend failure when its frame is older than
        ``max_answer_age_s``), and the state with the abort marked as sent.
    """
    fs = lane.fault
    late = (k - fs.answer_k) / camera_hz > cfg.max_answer_age_s
    answer = vln_faults.tree_where(late, vln_faults.no_answer(lane.answer), lane.answer)
    abort = lane.answer.replace(
        kind=jnp.asarray(EventKind.ABORT, jnp.int32), t=(k / camera_hz).astype(lane.answer.t.dtype)
    )
    aborting = (fs.detected != Detected.NONE) & ~fs.abort_sent
    return (abort, aborting), answer, fs.replace(abort_sent=fs.abort_sent | aborting)


def count_commit(
    fs: vln_faults.FaultState, published: jax.Array, ok: jax.Array, tick: jax.Array
) -> vln_faults.FaultState:
    """Counts a published goal that failed ``commit_ok``; keeps the first commit's tick."""
    return fs.replace(
        unsafe_commits=fs.unsafe_commits + (published & ~ok).astype(jnp.int32),
        commit_tick=jnp.where(published & (fs.commit_tick < 0), tick, fs.commit_tick),
    )


def _holding(mode: jax.Array, detected: jax.Array) -> jax.Array:
    """In the vehicle's failsafe hold, or in the stack's hold after an abort."""
    return (mode == VehicleMode.HOLD) | (detected != Detected.NONE)


def ended(cfg: vln_faults.FaultConfig, fs: vln_faults.FaultState) -> jax.Array:
    """A faulted episode is over: landed, or settled in a hold."""
    settle = max(1, round(cfg.settle_s / TICK_S))
    return (fs.vehicle_mode == VehicleMode.LANDED) | (fs.settled >= settle)


def outcome(fs: vln_faults.FaultState, collision: jax.Array, success: jax.Array) -> jax.Array:
    """The :class:`Outcome` code of a finished episode."""
    landing = fs.vehicle_mode >= VehicleMode.LAND
    return jnp.select(
        [collision, landing, _holding(fs.vehicle_mode, fs.detected), success, fs.commit_tick < 0],
        [Outcome.COLLISION, Outcome.LAND, Outcome.HOLD, Outcome.SUCCESS, Outcome.NO_COMMIT],
        Outcome.TIMEOUT,
    ).astype(jnp.int32)
