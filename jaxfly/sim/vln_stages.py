"""The stages of a batched VLN episode, each written for one episode (``vmap`` at the edge).

The same modules fly as in :func:`jaxfly.sim.episode.run_episode` and on board: the mounted
D435i (:func:`jaxfly.world.depth_model.sensed_frame`), the onboard fusion
(:func:`jaxfly.stack.flight.fuse_view`), the JAX oracle (:func:`jaxfly.grounding.oracle.
oracle_query` on :func:`jaxfly.world.scene.class_mask`) and the back-projection
(:func:`jaxfly.grounding.project.project_cell`), the JAX supervisor
(:func:`jaxfly.stack.supervisor_jax.step`), and the flight tick of :mod:`jaxfly.stack.flight`
(replan FSM, bridge, policy, l2f dynamics) split in two around the planner
(:func:`jaxfly.planner.replan.fsm_decide` / :func:`~jaxfly.planner.replan.fsm_apply`), so a
batch plans only the lanes it picks (:func:`plan_some`).
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
from jax import lax

from jaxfly.dynamics import Airframe, QuadState, Setpoint, step
from jaxfly.grounding.grid import GridSpec
from jaxfly.grounding.oracle import OracleParams, oracle_query
from jaxfly.grounding.project import ProjectionParams, project_cell
from jaxfly.planner import OccupancyGrid, Status, bridge_step
from jaxfly.planner.bspline import Spline
from jaxfly.planner.ego import plan
from jaxfly.planner.replan import FsmDecision, FsmInput, fsm_apply, fsm_decide
from jaxfly.policy import Policy
from jaxfly.stack import flight
from jaxfly.stack import tick as stack_tick
from jaxfly.stack.supervisor_codes import EventKind, Stage
from jaxfly.stack.supervisor_jax import SupervisorEvent
from jaxfly.world import camera
from jaxfly.world.scene import Scene


def without_instances(scene: Scene, gone: jax.Array) -> Scene:
    """``scene`` with the instances flagged in ``gone`` (a bool per instance id) removed."""

    def keep(instance: jax.Array) -> jax.Array:
        return ~gone[jnp.clip(instance, 0, gone.shape[0] - 1)] | (instance < 0)

    return scene.replace(
        cylinder_mask=scene.cylinder_mask & keep(scene.cylinder_instance),
        box_mask=scene.box_mask & keep(scene.box_instance),
        capsule_mask=scene.capsule_mask & keep(scene.capsule_instance),
        instance_mask=scene.instance_mask & ~gone,
    )


def referent_mask(scene: Scene, instance: jax.Array, class_id: jax.Array) -> jax.Array:
    """:func:`jaxfly.world.scene.class_mask` with the class traced (one per episode)."""
    of_class = scene.instance_mask & (scene.instance_class == class_id)
    return (instance >= 0) & of_class[jnp.maximum(instance, 0)]


class Answer(NamedTuple):
    """One grounding query as the supervisor will see it, and whether the referent was in view."""

    event: SupervisorEvent
    visible: jax.Array


def ground(
    oracle: OracleParams,
    proj: ProjectionParams,
    intrinsics: camera.Intrinsics,
    grid: GridSpec,
    min_pixels: int,
    scene: Scene,
    class_id: jax.Array,
    instance: jax.Array,
    depth: jax.Array,
    pose: camera.CameraPose,
    key: jax.Array,
    t_arrival: jax.Array,
) -> Answer:
    """The oracle's answer on one frame, projected on its sensed depth, as a prediction event.

    The stages of :func:`jaxfly.grounding.pipeline.ground_once` with the ``oracle`` backend: a
    malformed reply fails at parse, "not visible" at not_visible, a cell without valid depth at
    projection; the confidence is rounded to the reply's three decimals.
    """
    mask = referent_mask(scene, instance, class_id)
    ans = oracle_query(oracle, key, mask, grid, min_pixels)
    p = project_cell(proj, intrinsics, depth, ans.cell, pose, grid)
    stage = jnp.where(
        ans.malformed,
        Stage.PARSE,
        jnp.where(ans.cell < 0, Stage.NOT_VISIBLE, jnp.where(p.valid, Stage.OK, Stage.PROJECTION)),
    ).astype(jnp.int32)
    projected = ~ans.malformed & (ans.cell >= 0)
    f = jnp.result_type(float)
    event = SupervisorEvent(
        kind=jnp.asarray(EventKind.PREDICTION, jnp.int32),
        t=jnp.asarray(t_arrival, f),
        cell=jnp.where(ans.malformed, -1, ans.cell).astype(jnp.int32),
        confidence=jnp.where(
            ans.malformed, jnp.nan, jnp.round(ans.confidence * 1000.0) / 1000.0
        ).astype(f),
        goal=jnp.where(stage == Stage.OK, p.goal, jnp.nan).astype(f),
        depth_m=jnp.where(projected, p.depth_m, jnp.nan).astype(f),
        stage=stage,
        valid=stage == Stage.OK,
        status=jnp.asarray(0, jnp.int32),
    )
    return Answer(event, jnp.any(mask))


def planner_event(status: jax.Array, t: jax.Array) -> SupervisorEvent:
    """A planner verdict (:class:`jaxfly.planner.Report`) at ``t`` as a supervisor event."""
    f = jnp.result_type(float)
    return SupervisorEvent(
        kind=jnp.asarray(EventKind.PLANNER, jnp.int32),
        t=jnp.asarray(t, f),
        cell=jnp.asarray(-1, jnp.int32),
        confidence=jnp.asarray(jnp.nan, f),
        goal=jnp.full(3, jnp.nan, f),
        depth_m=jnp.asarray(jnp.nan, f),
        stage=jnp.asarray(Stage.OK, jnp.int32),
        valid=jnp.asarray(False),
        status=jnp.asarray(status, jnp.int32),
    )


def _obs(carry: flight.FlightCarry, goal: jax.Array, new_goal: jax.Array) -> FsmInput:
    quad = carry.quad
    return FsmInput(quad.position, quad.velocity, carry.stack.bridge.time, goal, new_goal)


def tick_decide(
    cfg: flight.FlightConfig,
    carry: flight.FlightCarry,
    grid: OccupancyGrid,
    goal: jax.Array,
    new_goal: jax.Array,
) -> FsmDecision:
    """The first half of :func:`jaxfly.stack.flight.tick`: what the replan FSM wants."""
    return fsm_decide(cfg.fsm, cfg.ego, carry.stack.fsm, _obs(carry, goal, new_goal), grid)


class TickRecord(NamedTuple):
    """What one tick leaves for the metrics."""

    position: jax.Array
    setpoint: jax.Array
    report: jax.Array
    new_trajectory: jax.Array
    planned: jax.Array


def stack_step(
    cfg: flight.FlightConfig,
    carry: flight.FlightCarry,
    seen: QuadState,
    decision: FsmDecision,
    goal: jax.Array,
    new_goal: jax.Array,
    trajectory: Spline,
    status: jax.Array,
    ran: jax.Array,
) -> tuple[stack_tick.TickState, Setpoint, jax.Array, Any]:
    """The replan FSM's outcome and the bridge's setpoint, for a vehicle the stack sees at ``seen``.

    Returns:
        ``(stack, setpoint, report, fsm_output)``.
    """
    obs = FsmInput(seen.position, seen.velocity, carry.stack.bridge.time, goal, new_goal)
    fsm, out = fsm_apply(cfg.fsm, cfg.ego, decision, obs, trajectory, status, ran)
    bridge, setpoint, report = bridge_step(cfg.bridge, carry.stack.bridge, out, seen.position)
    return stack_tick.TickState(fsm=fsm, bridge=bridge), setpoint, report, out


def tick_track(
    cfg: flight.FlightConfig,
    policy: Policy,
    policy_params: Any,
    carry: flight.FlightCarry,
    decision: FsmDecision,
    goal: jax.Array,
    new_goal: jax.Array,
    trajectory: Spline,
    status: jax.Array,
    ran: jax.Array,
) -> tuple[flight.FlightCarry, jax.Array, TickRecord]:
    """:func:`tick_apply` up to the dynamics: the plan's outcome (or a wait), bridge, policy.

    Returns:
        ``(carry, action, record)``: the carry with the FSM, bridge and policy advanced (the
        vehicle not yet), the policy's motor command, and the record (its position is the
        vehicle's before the step).
    """
    quad = carry.quad
    stack, target, report, out = stack_step(
        cfg, carry, quad, decision, goal, new_goal, trajectory, status, ran
    )
    policy_carry, action = policy.step(policy.config, policy_params, carry.policy, quad, target)
    new = flight.FlightCarry(quad=quad, policy=policy_carry, stack=stack)
    record = TickRecord(quad.position, target.position, report, out.new_trajectory, out.planned)
    return new, action, record


def tick_apply(
    cfg: flight.FlightConfig,
    policy: Policy,
    policy_params: Any,
    airframe: Airframe,
    carry: flight.FlightCarry,
    decision: FsmDecision,
    goal: jax.Array,
    new_goal: jax.Array,
    trajectory: Spline,
    status: jax.Array,
    ran: jax.Array,
) -> tuple[flight.FlightCarry, TickRecord]:
    """The second half of :func:`jaxfly.stack.flight.tick`.

    The plan's outcome (or a wait), the bridge, the policy (:func:`tick_track`) and 10 ms of
    dynamics.
    """
    carry, action, record = tick_track(
        cfg, policy, policy_params, carry, decision, goal, new_goal, trajectory, status, ran
    )
    quad = step(airframe, carry.quad, action, cfg.fsm.tick)
    return carry.replace(quad=quad), record._replace(position=quad.position)


def plan_some(
    cfg: flight.FlightConfig,
    lanes: int,
    decisions: FsmDecision,
    grids: OccupancyGrid,
    need: jax.Array,
    waited: jax.Array,
) -> tuple[Spline, jax.Array, jax.Array]:
    """Plans at most ``lanes`` of a batch's wanted plans in one ``vmap(plan)``; scatters back.

    Lanes are picked by need: a safety hit first, then the longest wait. Called on the batch
    (leading axis N on every argument), not under ``vmap``, so when no lane wants a plan the
    ``lax.cond`` around it skips the planner.

    Returns:
        ``(trajectories, statuses, ran)`` for all N lanes (the current trajectory and ``OK``
        where no plan ran).
    """
    n = need.shape[0]
    score = jnp.where(need, 1.0 + waited + 1e6 * decisions.danger, 0.0)

    def run(_: None) -> tuple[Spline, jax.Array, jax.Array]:
        _, idx = lax.top_k(score, lanes)
        picked = need[idx]
        take = lambda x: x[idx]  # noqa: E731
        res = jax.vmap(lambda g, r: plan(cfg.ego, g, r))(
            jax.tree.map(take, grids), jax.tree.map(take, decisions.request)
        )
        traj = jax.tree.map(lambda old, new: old.at[idx].set(new), decisions.state.traj, res.spline)
        status = jnp.full(n, Status.OK, jnp.int32).at[idx].set(res.status.astype(jnp.int32))
        return traj, status, jnp.zeros(n, bool).at[idx].set(picked)

    def idle(_: None) -> tuple[Spline, jax.Array, jax.Array]:
        return decisions.state.traj, jnp.full(n, Status.OK, jnp.int32), jnp.zeros(n, bool)

    return lax.cond(jnp.any(need), run, idle, None)
