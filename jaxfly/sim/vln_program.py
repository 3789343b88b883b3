"""The batched VLN program: every episode of a batch through the modules that fly onboard.

:func:`jaxfly.sim.vln.run_vln` compiles and flies it; as :func:`jaxfly.sim.episode.run_episode`
does for one episode (docs/episodes.md, "Batched episodes"):

* an outer loop over camera periods (5 Hz; a ``lax.while_loop`` that stops once every episode
  has ended), and per period, for every episode: the mounted D435i renders its own layout at
  160 x 120 and the depth model corrupts it; the frame is fused into the episode's map;
* every ``grounding_every`` periods (0.5 Hz) the JAX oracle answers on that frame and the cell is
  projected on its sensed depth (altitude band 0); the answer reaches the JAX supervisor
  ``latency_periods`` periods later (4: 0.8 s, the paper's Table II median of 0.79 s rounded to
  the camera period), stamped with its arrival, after the previous period's planner verdict;
* an inner ``lax.scan`` of 20 control ticks (10 ms): the replan FSM decides, the bridge, RAPTOR
  and the l2f-exact dynamics advance, the collision predicate is checked (every tick, which
  covers the 20 Hz safety check). No lane plans on every tick: every ``plan_every_ticks`` ticks
  the lanes whose FSM wants a plan (new goal, replan due, safety hit) are ranked, at most
  ``plan_lanes`` of them are planned in one ``vmap(plan)``, and the others keep flying their
  current trajectory and ask again (:func:`jaxfly.planner.replan.fsm_apply`'s deferral).

The metrics live in the carry (:mod:`jaxfly.sim.vln_metrics`, O(1) per episode). An episode
ends when its vehicle has held within the success radius of the referent for ``hold_s`` (its
state is frozen from then on), or at the timeout.
"""

from __future__ import annotations

import functools
import math
import time
from typing import Any

import jax
import jax.numpy as jnp

from jaxfly.dynamics import hover_state
from jaxfly.grounding.grid import GRID_MODES
from jaxfly.grounding.oracle import OracleParams
from jaxfly.grounding.project import make_projection_params
from jaxfly.policy import get_policy
from jaxfly.sim import vln_compile, vln_failsafe, vln_faults, vln_log, vln_metrics, vln_trace
from jaxfly.sim.episode import FUSION_MAP, LAB_MAP, TICK_HZ, fused_pixels, fusion_intrinsics
from jaxfly.sim.vln_config import Episodes, VlnConfig
from jaxfly.sim.vln_stages import (
    Answer,
    ground,
    plan_some,
    planner_event,
    tick_apply,
    tick_decide,
    without_instances,
)
from jaxfly.sim.vln_state import BatchState, Lane, Spec, select_lanes
from jaxfly.stack import flight, fusion, supervisor_jax
from jaxfly.stack.supervisor_events import SupervisorConfig
from jaxfly.world import camera, depth_model, geometry, layouts
from jaxfly.world.scene import REFERENTS, class_id

GRID = GRID_MODES["3x3"]


class VlnProgram:
    """The batch program of one config (built once, cached by :mod:`jaxfly.sim.vln`)."""

    def __init__(self, cfg: VlnConfig) -> None:
        self.cfg = cfg
        self.policy, self.shared = get_policy(cfg.policy)
        self.fc = flight.indoor_config()
        self.intr = camera.D435I_COLOUR_640X480.scaled(cfg.image_scale)
        self.fusion_intr = fusion_intrinsics(self.intr)
        self.proj = make_projection_params(altitude_band_m=0.0, clearance_m=cfg.goal_clearance_m)
        self.sup_params = supervisor_jax.make_params(SupervisorConfig())
        self.generate = layouts.generator(cfg.scene)
        self.hold_periods = max(1, int(math.ceil(cfg.hold_s * cfg.camera_hz - 1e-9)))
        self._compiled: dict = {}
        self._loaded: dict = {}

    def _init(self, ep: Episodes) -> tuple[Spec, Lane]:
        cfg, policy = self.cfg, self.policy
        k_layout, k_sense = jax.random.split(jax.random.key(ep.seed))
        layout = self.generate(k_layout)
        inst = layout.referent_instance
        n_inst = layout.scene.instance_mask.shape[0]
        gone_ids = jnp.where(ep.absent & (inst >= 0), inst, n_inst)
        gone = jnp.zeros(n_inst, bool).at[gone_ids].set(True, mode="drop")
        inst = jnp.where(ep.absent, -1, inst)
        layout = layout.replace(scene=without_instances(layout.scene, gone), referent_instance=inst)
        start = layout.takeoff[:3] + jnp.asarray([0.0, 0.0, cfg.altitude_m], jnp.float32)
        quad = hover_state(ep.airframe, start)
        params = policy.bind(policy.config, self.shared, ep.airframe)
        carry = flight.init(self.fc, policy, params, ep.airframe, quad, jax.random.key(ep.seed + 1))
        sup_params = self.sup_params.replace(bounds_m=layout.bounds_half + cfg.bounds_margin_m)
        spec = Spec(
            layout=layout,
            referent=inst[ep.referent],
            class_id=jnp.asarray([class_id(r) for r in REFERENTS], jnp.int32)[ep.referent],
            policy_params=params,
            airframe=ep.airframe,
            sup_params=sup_params,
            k_sense=k_sense,
            oracle_root=jax.random.PRNGKey(ep.seed),
            faults=ep.faults if cfg.faults else None,
        )
        lane = Lane(
            flight=carry,
            log_map=fusion.empty(LAB_MAP, start)[0],
            sup=supervisor_jax.init_carry(start),
            goal=start,
            new_goal=jnp.asarray(False),
            committed=jnp.asarray(False),
            answer=planner_event(0, 0.0),
            answer_due=jnp.asarray(-1, jnp.int32),
            verdict=jnp.asarray(0, jnp.int32),
            verdict_t=jnp.asarray(0.0, jnp.float32),
            waited=jnp.asarray(0, jnp.int32),
            hold=jnp.asarray(0, jnp.int32),
            done=jnp.asarray(False),
            metrics=vln_metrics.init(),
            fault=vln_faults.init_state(quad) if cfg.faults else None,
        )
        return spec, lane

    def _sense(self, k: jax.Array, spec: Spec, lane: Lane, whole: bool) -> tuple:
        """This period's frame: whole (a grounding frame) or only the pixels the map reads.

        Returns:
            ``(instance, depth, map_depth, pose)``; a map-only frame has no instance image or
            whole depth (zeros of their shape: the program's branches agree on shapes).
        """
        quad = lane.flight.quad
        pose = camera.mounted_pose(quad.position, quad.quaternion, camera.VLN_MOUNT)
        key = jax.random.fold_in(spec.k_sense, k)
        believed = pose  # where the stack thinks the camera is (its odometry)
        t = k / self.cfg.camera_hz
        if self.cfg.faults:
            seen = vln_faults.stack_pose(spec.faults, lane.fault, t, quad)
            believed = camera.mounted_pose(seen.position, seen.quaternion, camera.VLN_MOUNT)
        if whole:
            frame, depth = depth_model.sensed_frame(
                key, spec.layout.scene, pose, self.intr, rgb=False
            )
            depth = self._corrupt(t, spec, key, depth)
            return frame.instance, depth, fused_pixels(depth), believed
        _, map_depth = depth_model.sensed_frame(
            key, spec.layout.scene, pose, self.fusion_intr, rgb=False
        )
        map_depth = self._corrupt(t, spec, key, map_depth)
        shape = (self.intr.height, self.intr.width)
        zeros = jnp.zeros(shape, map_depth.dtype)
        return jnp.zeros(shape, jnp.int32), zeros, map_depth, believed

    def _corrupt(self, t: jax.Array, spec: Spec, key: jax.Array, depth: jax.Array) -> jax.Array:
        if not self.cfg.faults:
            return depth
        return vln_faults.corrupt_depth(
            self.cfg.faults, spec.faults, t, jax.random.fold_in(key, 7), depth
        )

    def _perceive(self, k: jax.Array, query: jax.Array, spec: Spec, lanes: Lane) -> tuple:
        """Every lane's frame (whole on grounding periods) fused into its map."""

        def sense(whole: bool) -> tuple:
            return jax.vmap(functools.partial(self._sense, k, whole=whole))(spec, lanes)

        inst, depth, map_depth, pose = jax.lax.cond(
            query, lambda: sense(True), lambda: sense(False)
        )
        fuse = functools.partial(
            flight.fuse_view, FUSION_MAP, mount=camera.VLN_MOUNT, intrinsics=self.fusion_intr
        )
        quads = lanes.flight.quad
        if self.cfg.faults:  # the map is fused where the stack's odometry puts the camera
            t = jnp.broadcast_to(k / self.cfg.camera_hz, lanes.done.shape)
            quads = jax.vmap(vln_faults.stack_pose)(spec.faults, lanes.fault, t, quads)
        log_map, grids = jax.vmap(
            lambda m, q, d: fuse(log_map=m, quad=q, depth=d)
        )(lanes.log_map, quads, map_depth)  # fmt: skip
        return inst, depth, pose, log_map, grids

    def _ask(self, oracle: OracleParams, k: jax.Array, spec: Spec, inst, depth, pose) -> Any:  # noqa: ANN001
        t_arrival = (k + self.cfg.latency_periods) / self.cfg.camera_hz
        key = jax.random.fold_in(spec.oracle_root, k)
        return ground(
            oracle, self.proj, self.intr, GRID, self.cfg.oracle_min_pixels,
            spec.layout.scene, spec.class_id, inst, depth, pose, key, t_arrival,
        )  # fmt: skip

    def _deliver(self, k: jax.Array, spec: Spec, lane: Lane) -> Lane:
        """Last period's planner verdict, then the answer due now, through the supervisor.

        With faults an abort of the stack's odometry check goes first, and an answer whose frame
        is too old arrives as a backend failure.
        """
        m, sup, fs = lane.metrics, lane.sup, lane.fault
        goal, publish = lane.goal, jnp.asarray(False)
        events = [
            (planner_event(lane.verdict, lane.verdict_t), lane.verdict != 0),
            (lane.answer, lane.answer_due == k),
        ]
        if self.cfg.faults:
            abort, answer, fs = vln_failsafe.delivered(self.cfg.faults, self.cfg.camera_hz, k, lane)
            events = [abort, events[0], (answer, lane.answer_due == k)]
        for event, real in events:
            stepped, d = supervisor_jax.step(spec.sup_params, sup, event)
            now = real & d.publish
            if self.cfg.faults:
                ok = vln_faults.commit_ok(spec.sup_params, sup.origin, event, d.goal, fs)
                fs = vln_failsafe.count_commit(fs, now, ok, k * self.cfg.ticks)
            sup = jax.tree.map(lambda a, b, r=real: jnp.where(r, a, b), stepped, sup)
            m = vln_metrics.on_decision(m, d.action, d.reason, real)
            goal, publish = jnp.where(now, d.goal, goal), publish | now
        return lane.replace(
            fault=fs,
            sup=sup,
            goal=goal,
            new_goal=publish,
            committed=lane.committed | publish,
            answer_due=jnp.where(lane.answer_due == k, -1, lane.answer_due),
            verdict=jnp.zeros_like(lane.verdict),
            metrics=m,
        )

    def _ticks(self, k: jax.Array, spec: Spec, lanes: Lane, grids: Any) -> Lane:
        cfg, fc, policy = self.cfg, self.fc, self.policy
        n = lanes.done.shape[0]
        lanes_n = cfg.plan_batch(n)
        v_decide = jax.vmap(functools.partial(tick_decide, fc))
        v_apply = jax.vmap(functools.partial(tick_apply, fc, policy))
        v_metrics = jax.vmap(
            functools.partial(
                vln_metrics.on_tick,
                success_radius_m=cfg.success_radius_m,
                body_radius_m=cfg.body_radius_m,
            )
        )

        v_support = jax.vmap(lambda scene, p: geometry.support_height(scene, p, cfg.body_radius_m))

        def body(ln: Lane, i: jax.Array) -> tuple[Lane, tuple | None]:
            tick = k * cfg.ticks + i
            fresh = ln.new_goal & (i == 0)
            fs, seen = ln.fault, ln.flight
            if cfg.faults:
                t = jnp.broadcast_to((tick / TICK_HZ).astype(jnp.float32), fresh.shape)
                odometry = functools.partial(vln_faults.odometry, cfg.faults)
                fs, stack_quad, vehicle_quad = jax.vmap(odometry)(spec.faults, fs, t, seen.quad)
                seen = seen.replace(quad=stack_quad)
            d = v_decide(seen, grids, ln.goal, fresh)
            need = d.need_plan & ~ln.done
            if cfg.faults:  # an aborted stack plans no more
                need = need & (fs.detected == vln_faults.Detected.NONE)
            slot = (i % cfg.plan_every_ticks) == 0
            traj, status, ran = plan_some(fc, lanes_n, d, grids, need & slot, ln.waited)
            if cfg.faults:
                v_faulty = jax.vmap(
                    functools.partial(vln_failsafe.tick_apply_faulty, fc, policy, cfg.faults)
                )
                floor = spec.layout.takeoff[:, 2]
                support = jnp.maximum(floor, v_support(spec.layout.scene, ln.flight.quad.position))
                carry, rec, fs = v_faulty(
                    spec.policy_params, spec.airframe, spec.faults, fs, t, floor, support,
                    ln.flight, stack_quad, vehicle_quad, d, ln.goal, fresh, traj, status, ran,
                )  # fmt: skip
            else:
                carry, rec = v_apply(
                    spec.policy_params, spec.airframe, ln.flight, d, ln.goal, fresh, traj, status,
                    ran,
                )  # fmt: skip
            m = v_metrics(
                ln.metrics, spec.layout.scene, spec.referent, jnp.broadcast_to(tick, need.shape),
                rec.position, rec.setpoint, rec.new_trajectory, rec.report, rec.planned,
                need & ~ran, ln.committed,
            )  # fmt: skip
            first = (rec.report != 0) & (ln.verdict == 0)
            ln = ln.replace(
                flight=carry,
                fault=fs,
                waited=jnp.where(need & slot, jnp.where(ran, 0, ln.waited + 1), ln.waited),
                verdict=jnp.where(first, rec.report, ln.verdict),
                verdict_t=jnp.where(first, (tick + 1) / TICK_HZ, ln.verdict_t).astype(jnp.float32),
                metrics=m,
            )
            traced = cfg.trace_episodes
            return ln, vln_trace.rows(traced, (rec.position, rec.setpoint)) if traced else None

        return jax.lax.scan(body, lanes, jnp.arange(cfg.ticks))

    def _period(self, oracle: OracleParams, spec: Spec, st: BatchState) -> BatchState:
        cfg, k, lanes, trace = self.cfg, st.k, st.lanes, st.trace
        before = lanes
        query = (k % cfg.grounding_every) == 0
        inst, depth, pose, log_map, grids = self._perceive(k, query, spec, lanes)
        lanes = lanes.replace(log_map=log_map)
        ask = jax.vmap(functools.partial(self._ask, oracle, k))
        answer = jax.lax.cond(
            query,
            lambda: ask(spec, inst, depth, pose),
            lambda: Answer(lanes.answer, jnp.zeros_like(lanes.done)),
        )
        m = lanes.metrics
        if cfg.faults:
            lanes, asked = vln_failsafe.ask(
                k, query, spec, lanes, answer.event, cfg.latency_periods, cfg.camera_hz
            )
        else:
            asked = jnp.broadcast_to(query, lanes.done.shape)
            lanes = lanes.replace(
                answer=answer.event,
                answer_due=jnp.where(query, k + cfg.latency_periods, lanes.answer_due),
            )
        lanes = lanes.replace(
            metrics=m.replace(
                queries=m.queries + asked,
                visible_queries=m.visible_queries + (asked & answer.visible),
            ),
        )
        lanes = jax.vmap(functools.partial(self._deliver, k))(spec, lanes)
        lanes, ticks = self._ticks(k, spec, lanes, grids)
        if cfg.trace_episodes:
            lanes_kept = cfg.trace_episodes
            slot = k // cfg.grounding_every
            trace = vln_trace.put_query(trace, lanes_kept, slot, query, answer.event, pose)
            trace = vln_trace.put_period(trace, lanes_kept, k, lanes.goal, lanes.new_goal)
            trace = vln_trace.put_ticks(trace, k, *ticks)
        near = jax.vmap(geometry.footprint_distance)(
            spec.layout.scene, spec.referent, lanes.flight.quad.position
        )
        hold = jnp.where(lanes.committed & (near <= cfg.success_radius_m), lanes.hold + 1, 0)
        done = hold >= self.hold_periods
        if cfg.faults:
            done = done | jax.vmap(functools.partial(vln_failsafe.ended, cfg.faults))(lanes.fault)
        lanes = lanes.replace(hold=hold, done=done)
        log = st.log
        if cfg.log_queries:
            log = vln_log.put(
                log, k // cfg.grounding_every, query & ~before.done, inst, depth, pose
            )
        return BatchState(
            k=k + 1, lanes=select_lanes(before.done, before, lanes), log=log, trace=trace
        )

    def _start(self, episodes: Episodes) -> tuple[Spec, BatchState]:
        cfg = self.cfg
        n = episodes.seed.shape[0]
        if any(i >= n for i in cfg.trace_episodes):
            raise ValueError(
                f"trace_episodes {cfg.trace_episodes} must index the batch's {n} episodes"
            )
        if cfg.faults and episodes.faults is None:
            raise ValueError(
                "VlnConfig.faults is set: give the episodes faults "
                "(make_episodes(..., faults=vln_faults.sample_faults(key, n)))"
            )
        spec, lanes = jax.vmap(self._init)(episodes)
        quads = lanes.flight.quad
        return spec, BatchState(
            k=jnp.asarray(0, jnp.int32),
            lanes=lanes,
            log=vln_log.empty(cfg.log_queries, cfg.log_episodes, self.intr, quads),
            trace=vln_trace.empty(
                cfg.trace_episodes, cfg.periods, cfg.ticks, cfg.grounding_every, quads
            ),
        )

    def _advance(
        self, oracle: OracleParams, spec: Spec, state: BatchState, k_end: jax.Array
    ) -> BatchState:
        """Flies camera periods until ``k_end`` or every episode has ended.

        ``k_end`` is at most the timeout's ``cfg.periods``: the caller clamps it, so the loop's
        program does not depend on the duration, and configs that differ only in it share
        one compiled program (and one entry of the compile cache).
        """

        def going(st: BatchState) -> jax.Array:
            return (st.k < k_end) & ~jnp.all(st.lanes.done)

        return jax.lax.while_loop(going, functools.partial(self._period, oracle, spec), state)

    def _finish(self, spec: Spec, state: BatchState) -> dict:
        lanes = state.lanes
        out = jax.vmap(
            functools.partial(vln_metrics.finish, success_radius_m=self.cfg.success_radius_m)
        )(
            lanes.metrics,
            spec.layout.scene,
            spec.referent,
            lanes.flight.quad.position,
            lanes.sup.last_goal,
        )
        out = {**out, "ended": lanes.done, "periods": state.k}
        if self.cfg.faults:
            fs, m = lanes.fault, lanes.metrics
            after = m.collision & (fs.commit_tick >= 0) & (m.crash_tick >= fs.commit_tick)
            out = {
                **out,
                "fault": spec.faults.kind,
                "outcome": jax.vmap(vln_failsafe.outcome)(fs, m.collision, out["success"]),
                "unsafe_commits": fs.unsafe_commits,
                "collision_after_commit": after,
                "detected": fs.detected,
                "vehicle_mode": fs.vehicle_mode,
                "landed_on_object": fs.landed_on_object,
            }
        if self.cfg.log_queries:
            # The scene and referent go with the frames: goal checks need the footprint.
            n = state.log["logged"].shape[0]
            first = jax.tree.map(lambda x: x[:n], (spec.layout.scene, spec.referent))
            out["frames"] = {**state.log, "scene": first[0], "referent": first[1]}
        if self.cfg.trace_episodes:
            idx = jnp.asarray(self.cfg.trace_episodes, jnp.int32)
            kept = jax.tree.map(lambda x: x[idx], (spec.layout.scene, spec.referent))
            out["traces"] = {**state.trace, "scene": kept[0], "referent": kept[1]}
        return out

    @staticmethod
    def _shape_key(episodes: Episodes, oracle: OracleParams) -> tuple:
        shapes = jax.tree.map(lambda x: (jnp.shape(x), jnp.result_type(x)), (episodes, oracle))
        return jax.tree.structure((episodes, oracle)), tuple(jax.tree.leaves(shapes))

    def compiled(self, episodes: Episodes, oracle: OracleParams) -> tuple[Any, Any, Any, float]:
        """The three programs for these shapes, compiled ahead of time once (or loaded).

        The last item is the compile time of this call: 0 when an earlier call compiled them.
        """
        key = self._shape_key(episodes, oracle)
        if key not in self._compiled:
            t0 = time.perf_counter()
            self._compiled[key], self._loaded[key] = vln_compile.programs(self, episodes, oracle)
            return (*self._compiled[key], time.perf_counter() - t0)
        return (*self._compiled[key], 0.0)

    def loaded(self, episodes: Episodes, oracle: OracleParams) -> bool:
        """Whether :meth:`compiled` took these shapes' programs from :mod:`jaxfly.program_cache`."""
        return self._loaded.get(self._shape_key(episodes, oracle), False)
