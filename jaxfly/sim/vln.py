"""Batched closed-loop VLN episodes: thousands of airframe x layout x instruction x seed at once.

One jitted program flies every episode through the modules that fly onboard, as
:func:`jaxfly.sim.episode.run_episode` does for one (docs/episodes.md, "Batched episodes"):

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

import dataclasses
import functools
import math
from collections.abc import Sequence
from typing import Any

import jax
import jax.numpy as jnp
from flax import struct

from jaxfly.dynamics import Airframe, get_preset, hover_state
from jaxfly.grounding.grid import GRID_MODES
from jaxfly.grounding.oracle import OracleParams, validate_oracle_params
from jaxfly.grounding.project import make_projection_params
from jaxfly.planner import LogOddsMap
from jaxfly.policy import get_policy
from jaxfly.sim import vln_metrics
from jaxfly.sim.episode import LAB_MAP, TICK_HZ, referent_of
from jaxfly.sim.vln_metrics import records
from jaxfly.sim.vln_stages import (
    Answer,
    ground,
    plan_some,
    planner_event,
    tick_apply,
    tick_decide,
    without_instances,
)
from jaxfly.stack import flight, fusion, supervisor_jax
from jaxfly.stack.supervisor_events import SupervisorConfig
from jaxfly.world import camera, depth_model, geometry, layouts
from jaxfly.world.scene import REFERENTS, class_id

GRID = GRID_MODES["3x3"]


@dataclasses.dataclass(frozen=True)
class VlnConfig:
    """Settings shared by a batch (static: one compiled program per config).

    Attributes:
        scene: Scene generator (``jaxfly.world.layouts.GENERATORS``).
        policy: A ``jaxfly.policy`` registry name.
        altitude_m: Flight altitude above the take-off point.
        duration_s: Timeout [s].
        camera_hz: Camera and map-fusion rate; 100 Hz ticks must divide into periods.
        grounding_every: Camera periods between grounding queries (10: 0.5 Hz).
        latency_periods: Camera periods from a query to its answer (4: 0.8 s, the paper's
            0.79 s rounded to the period); fewer than ``grounding_every``.
        image_scale: Colour image size as a share of the D435i's 640 x 480 (0.25: 160 x 120).
        success_radius_m: Goal-error radius of a success (paper: 0.20 m).
        hold_s: Time the vehicle must hold within the radius to end the episode.
        body_radius_m: The airframe's collision sphere.
        bounds_margin_m: Operating bounds beyond the layout's.
        plan_lanes: Most plans per planning tick across the batch (capped at the batch size);
            None: a quarter of the batch, so a burst of new goals (the batch's queries are in
            step) is planned within four planning ticks (0.2 s).
        plan_every_ticks: Ticks between planning ticks (5: the FSM's 20 Hz safety check).
        oracle_min_pixels: Fewer referent pixels than this count as "not in view".
    """

    scene: str = "lab"
    policy: str = "raptor"
    altitude_m: float = 1.2
    duration_s: float = 30.0
    camera_hz: float = 5.0
    grounding_every: int = 10
    latency_periods: int = 4
    image_scale: float = 0.25
    success_radius_m: float = 0.20
    hold_s: float = 1.0
    body_radius_m: float = 0.10
    bounds_margin_m: float = 0.0
    plan_lanes: int | None = None
    plan_every_ticks: int = 5
    oracle_min_pixels: int = 20

    def __post_init__(self) -> None:
        layouts.generator(self.scene)  # unknown names fail here, listing the choices
        ticks = TICK_HZ / self.camera_hz
        if not (self.camera_hz > 0 and abs(ticks - round(ticks)) < 1e-9):
            raise ValueError(f"camera_hz must divide {TICK_HZ} Hz, got {self.camera_hz}")
        if not 0 <= self.latency_periods < self.grounding_every:
            raise ValueError(
                "latency_periods must be in [0, grounding_every): one answer in flight at a time"
            )
        if (self.plan_lanes is not None and self.plan_lanes < 1) or self.plan_every_ticks < 1:
            raise ValueError("plan_lanes (or None) and plan_every_ticks must be >= 1")

    @property
    def ticks(self) -> int:
        """Control ticks per camera period."""
        return round(TICK_HZ / self.camera_hz)

    @property
    def periods(self) -> int:
        """Camera periods of a timed-out episode."""
        return int(math.ceil(self.duration_s * self.camera_hz))


@struct.dataclass
class Episodes:
    """A batch of episodes (leading axis N on every field).

    Attributes:
        seed: Seeds the layout and the depth model (``split(key(seed))`` as ``run_episode``),
            the oracle (``fold_in(PRNGKey(seed), frame)``) and the planner (``key(seed + 1)``).
        referent: Index into :data:`jaxfly.world.scene.REFERENTS` of the instruction's referent.
        absent: (N, len(REFERENTS)) referents removed from the generated layout.
        airframe: One airframe per episode.
    """

    seed: jax.Array
    referent: jax.Array
    absent: jax.Array
    airframe: Airframe


def make_episodes(
    seeds: Sequence[int],
    instructions: str | Sequence[str] = "go to the trash bin",
    airframes: str | Airframe = "crazyflie",
    absent: Sequence[str] | Sequence[Sequence[str]] = (),
) -> Episodes:
    """A batch from host values; a single instruction, preset or absent list is broadcast.

    Raises:
        ValueError: For an instruction naming no referent, an unknown absent referent, or
            per-episode lists whose length is not the number of seeds.
    """
    n = len(seeds)
    texts = [instructions] * n if isinstance(instructions, str) else list(instructions)
    gone = [absent] * n if not absent or isinstance(absent[0], str) else list(absent)
    if len(texts) != n or len(gone) != n:
        raise ValueError(f"{n} seeds need {n} instructions and absent lists (or one of each)")
    unknown = sorted({a for g in gone for a in g} - set(REFERENTS))
    if unknown:
        raise ValueError(f"absent {unknown}: choose from {', '.join(REFERENTS)}")
    if isinstance(airframes, str):
        one = get_preset(airframes)
        airframes = jax.tree.map(lambda x: jnp.broadcast_to(x, (n, *jnp.shape(x))), one)
    return Episodes(
        seed=jnp.asarray(seeds, jnp.int32),
        referent=jnp.asarray([REFERENTS.index(referent_of(t)) for t in texts], jnp.int32),
        absent=jnp.asarray([[r in g for r in REFERENTS] for g in gone], bool).reshape(n, -1),
        airframe=airframes,
    )


@struct.dataclass
class _Spec:
    """What an episode is (fixed while it flies)."""

    layout: layouts.Layout
    referent: jax.Array  # instance of the referent, -1 when absent
    class_id: jax.Array
    policy_params: Any
    airframe: Airframe
    sup_params: supervisor_jax.SupervisorParams
    k_sense: jax.Array
    oracle_root: jax.Array


@struct.dataclass
class _Lane:
    """One episode's state between camera periods."""

    flight: flight.FlightCarry
    log_map: LogOddsMap
    sup: supervisor_jax.SupervisorCarry
    goal: jax.Array
    new_goal: jax.Array
    committed: jax.Array
    answer: supervisor_jax.SupervisorEvent  # the grounding answer in flight
    answer_due: jax.Array  # the period it arrives in, -1: none
    verdict: jax.Array  # the last period's planner verdict (Report; 0: none)
    verdict_t: jax.Array
    waited: jax.Array  # planning ticks this lane has waited for a plan
    hold: jax.Array
    done: jax.Array
    metrics: vln_metrics.VlnMetrics


def _select(mask: jax.Array, new: Any, old: Any) -> Any:
    """Per-lane ``where`` over a batched pytree (PRNG keys included)."""

    def one(a: jax.Array, b: jax.Array) -> jax.Array:
        is_key = jnp.issubdtype(a.dtype, jax.dtypes.prng_key)
        a_, b_ = (jax.random.key_data(a), jax.random.key_data(b)) if is_key else (a, b)
        m = mask.reshape(mask.shape + (1,) * (a_.ndim - 1))
        out = jnp.where(m, a_, b_)
        return jax.random.wrap_key_data(out, impl=jax.random.key_impl(a)) if is_key else out

    return jax.tree.map(one, new, old)


class _Program:
    """The batch program of one config (built once, cached)."""

    def __init__(self, cfg: VlnConfig) -> None:
        self.cfg = cfg
        self.policy, self.shared = get_policy(cfg.policy)
        self.fc = flight.FlightConfig()
        self.intr = camera.D435I_COLOUR_640X480.scaled(cfg.image_scale)
        self.proj = make_projection_params(altitude_band_m=0.0)
        self.sup_params = supervisor_jax.make_params(SupervisorConfig())
        self.generate = layouts.generator(cfg.scene)
        self.hold_periods = max(1, int(math.ceil(cfg.hold_s * cfg.camera_hz - 1e-9)))
        self.run = jax.jit(self._run)

    def _init(self, ep: Episodes) -> tuple[_Spec, _Lane]:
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
        spec = _Spec(
            layout=layout,
            referent=inst[ep.referent],
            class_id=jnp.asarray([class_id(r) for r in REFERENTS], jnp.int32)[ep.referent],
            policy_params=params,
            airframe=ep.airframe,
            sup_params=sup_params,
            k_sense=k_sense,
            oracle_root=jax.random.PRNGKey(ep.seed),
        )
        lane = _Lane(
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
        )
        return spec, lane

    def _perceive(self, k: jax.Array, spec: _Spec, lane: _Lane) -> tuple:
        quad, mount = lane.flight.quad, camera.VLN_MOUNT
        pose = camera.mounted_pose(quad.position, quad.quaternion, mount)
        frame, depth = depth_model.sensed_frame(
            jax.random.fold_in(spec.k_sense, k), spec.layout.scene, pose, self.intr, rgb=False
        )
        log_map, grid = flight.fuse_view(LAB_MAP, lane.log_map, quad, depth, mount, self.intr)
        return frame.instance, depth, pose, log_map, grid

    def _ask(self, oracle: OracleParams, k: jax.Array, spec: _Spec, inst, depth, pose) -> Any:  # noqa: ANN001
        t_arrival = (k + self.cfg.latency_periods) / self.cfg.camera_hz
        key = jax.random.fold_in(spec.oracle_root, k)
        return ground(
            oracle, self.proj, self.intr, GRID, self.cfg.oracle_min_pixels,
            spec.layout.scene, spec.class_id, inst, depth, pose, key, t_arrival,
        )  # fmt: skip

    @staticmethod
    def _deliver(k: jax.Array, spec: _Spec, lane: _Lane) -> _Lane:
        """Last period's planner verdict, then the answer due now, through the supervisor."""
        m, sup = lane.metrics, lane.sup
        goal, publish = lane.goal, jnp.asarray(False)
        events = (
            (planner_event(lane.verdict, lane.verdict_t), lane.verdict != 0),
            (lane.answer, lane.answer_due == k),
        )
        for event, real in events:
            stepped, d = supervisor_jax.step(spec.sup_params, sup, event)
            sup = jax.tree.map(lambda a, b, r=real: jnp.where(r, a, b), stepped, sup)
            m = vln_metrics.on_decision(m, d.action, d.reason, real)
            now = real & d.publish
            goal, publish = jnp.where(now, d.goal, goal), publish | now
        return lane.replace(
            sup=sup,
            goal=goal,
            new_goal=publish,
            committed=lane.committed | publish,
            answer_due=jnp.where(lane.answer_due == k, -1, lane.answer_due),
            verdict=jnp.zeros_like(lane.verdict),
            metrics=m,
        )

    def _ticks(self, k: jax.Array, spec: _Spec, lanes: _Lane, grids: Any) -> _Lane:
        cfg, fc, policy = self.cfg, self.fc, self.policy
        n = lanes.done.shape[0]
        lanes_n = min(cfg.plan_lanes or math.ceil(n / 4), n)
        v_decide = jax.vmap(functools.partial(tick_decide, fc))
        v_apply = jax.vmap(functools.partial(tick_apply, fc, policy))
        v_metrics = jax.vmap(
            functools.partial(
                vln_metrics.on_tick,
                success_radius_m=cfg.success_radius_m,
                body_radius_m=cfg.body_radius_m,
            )
        )

        def body(ln: _Lane, i: jax.Array) -> tuple[_Lane, None]:
            tick = k * cfg.ticks + i
            fresh = ln.new_goal & (i == 0)
            d = v_decide(ln.flight, grids, ln.goal, fresh)
            need = d.need_plan & ~ln.done
            slot = (i % cfg.plan_every_ticks) == 0
            traj, status, ran = plan_some(fc, lanes_n, d, grids, need & slot, ln.waited)
            carry, rec = v_apply(
                spec.policy_params, spec.airframe, ln.flight, d, ln.goal, fresh, traj, status, ran
            )
            m = v_metrics(
                ln.metrics, spec.layout.scene, spec.referent, jnp.broadcast_to(tick, need.shape),
                rec.position, rec.setpoint, rec.new_trajectory, rec.report, rec.planned,
                need & ~ran, ln.committed,
            )  # fmt: skip
            first = (rec.report != 0) & (ln.verdict == 0)
            ln = ln.replace(
                flight=carry,
                waited=jnp.where(need & slot, jnp.where(ran, 0, ln.waited + 1), ln.waited),
                verdict=jnp.where(first, rec.report, ln.verdict),
                verdict_t=jnp.where(first, (tick + 1) / TICK_HZ, ln.verdict_t).astype(jnp.float32),
                metrics=m,
            )
            return ln, None

        lanes, _ = jax.lax.scan(body, lanes, jnp.arange(cfg.ticks))
        return lanes

    def _period(self, oracle: OracleParams, spec: _Spec, k: jax.Array, lanes: _Lane) -> _Lane:
        cfg = self.cfg
        before = lanes
        inst, depth, pose, log_map, grids = jax.vmap(functools.partial(self._perceive, k))(
            spec, lanes
        )
        lanes = lanes.replace(log_map=log_map)
        query = (k % cfg.grounding_every) == 0
        ask = jax.vmap(functools.partial(self._ask, oracle, k))
        answer = jax.lax.cond(
            query,
            lambda: ask(spec, inst, depth, pose),
            lambda: Answer(lanes.answer, jnp.zeros_like(lanes.done)),
        )
        m = lanes.metrics
        lanes = lanes.replace(
            answer=answer.event,
            answer_due=jnp.where(query, k + cfg.latency_periods, lanes.answer_due),
            metrics=m.replace(
                queries=m.queries + query,
                visible_queries=m.visible_queries + (query & answer.visible),
            ),
        )
        lanes = jax.vmap(functools.partial(self._deliver, k))(spec, lanes)
        lanes = self._ticks(k, spec, lanes, grids)
        near = jax.vmap(geometry.footprint_distance)(
            spec.layout.scene, spec.referent, lanes.flight.quad.position
        )
        hold = jnp.where(lanes.committed & (near <= cfg.success_radius_m), lanes.hold + 1, 0)
        lanes = lanes.replace(hold=hold, done=hold >= self.hold_periods)
        return _select(before.done, before, lanes)

    def _run(self, episodes: Episodes, oracle: OracleParams) -> dict:
        spec, lanes = jax.vmap(self._init)(episodes)

        def going(state: tuple) -> jax.Array:
            k, ln = state
            return (k < self.cfg.periods) & ~jnp.all(ln.done)

        def period(state: tuple) -> tuple:
            k, ln = state
            return k + 1, self._period(oracle, spec, k, ln)

        k, lanes = jax.lax.while_loop(going, period, (jnp.asarray(0, jnp.int32), lanes))
        out = jax.vmap(
            functools.partial(vln_metrics.finish, success_radius_m=self.cfg.success_radius_m)
        )(
            lanes.metrics,
            spec.layout.scene,
            spec.referent,
            lanes.flight.quad.position,
            lanes.sup.last_goal,
        )
        return {**out, "ended": lanes.done, "periods": k}


@functools.lru_cache(maxsize=8)
def _program(cfg: VlnConfig) -> _Program:
    return _Program(cfg)


def run_vln(cfg: VlnConfig, episodes: Episodes, oracle: OracleParams | None = None) -> dict:
    """Flies a batch of episodes in one jitted program; returns per-episode metric arrays.

    Args:
        cfg: The batch's settings.
        episodes: The episodes (:func:`make_episodes`).
        oracle: The oracle's noise model (default: the paper's Table IV rates).

    Returns:
        numpy arrays with a leading axis N (names of :func:`jaxfly.sim.vln_metrics.finish`,
        plus ``ended``), and ``periods``, the camera periods the batch ran.
    """
    oracle = validate_oracle_params(OracleParams() if oracle is None else oracle)
    oracle = jax.tree.map(lambda x: jnp.asarray(x, jnp.result_type(x)), oracle)
    return jax.device_get(_program(cfg).run(episodes, oracle))


__all__ = ["Episodes", "VlnConfig", "make_episodes", "records", "run_vln"]
