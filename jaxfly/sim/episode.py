"""One VLN episode in simulated time, through exactly the modules that fly onboard.

"Go to the trash bin" becomes a flight: every camera frame (5 Hz) the JAX camera renders the
layout from the vehicle's mounted D435i and the depth model corrupts the depth; the frame is fused
into the log-odds map (:func:`jaxfly.stack.flight.fuse_view`, the onboard fusion); at the paper's
0.5 Hz a grounding query goes to the backend (``oracle``, or a real VLM server over HTTP fed the
rendered RGB) through :func:`jaxfly.grounding.pipeline.ground_once`, and its answer reaches the
supervisor (:mod:`jaxfly.stack.supervisor`) after the VLM's latency (the paper's Table II median,
0.79 s, for the oracle; the measured time for a real server), so it applies to the frame it was
asked about; a published goal goes to the replan FSM, whose B-spline the bridge samples for RAPTOR
(:mod:`jaxfly.stack.flight`, 100 Hz, l2f-exact dynamics). Planner verdicts go back to the
supervisor. The episode ends when the vehicle holds within the success radius of the referent for
``hold_s``, or at the timeout.

Metrics (:mod:`jaxfly.sim.episode_metrics`) follow the paper's definitions (docs/episodes.md).
"""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from jaxfly.dynamics import get_preset, hover_state
from jaxfly.grounding.backend_types import GroundingRequest
from jaxfly.grounding.backends import BACKENDS, make_backend, oracle_key
from jaxfly.grounding.pipeline import GroundingResult, ground_once
from jaxfly.grounding.project import make_projection_params
from jaxfly.planner import MapConfig, Report
from jaxfly.policy import get_policy
from jaxfly.sim import episode_metrics
from jaxfly.stack import flight, fusion
from jaxfly.stack.supervisor import PUBLISH, init_supervisor, supervisor_step
from jaxfly.stack.supervisor_events import PlannerReport, SupervisorConfig
from jaxfly.world import camera, depth_model, layouts
from jaxfly.world.scene import REFERENTS, class_mask

TICK_HZ = 100  # dynamics, RAPTOR and the bridge
VERDICTS = (int(Report.DONE), int(Report.REJECTED), int(Report.FAILED))
PAPER_VLM_LATENCY_S = 0.79  # Table II, total inference, median
# The lab's local map: 8 x 7 x 3 m at 0.1 m around the vehicle, obstacles inflated by 0.2 m.
# A frame's hit wins over its misses (OctoMap's rule): under EGO's majority rule a tripod's
# 1.8 cm mast, which most rays through its voxel pass beside, never entered the map and a plan
# flew into it.
LAB_MAP = MapConfig(
    resolution=0.1,
    shape=(80, 70, 30),
    inflation=0.2,
    ground_height=0.0,
    ceiling_height=2.6,
    frame_rule="hit_wins",
)
# The map reads every second pixel inside a one-pixel margin (EGO's skip_pixel). Frames taken
# only for the map are rendered at just those pixels (the camera of ``fusion_intrinsics``), a
# quarter of the rays; grounding frames are rendered whole and the map reads them the same way
# (``fused_pixels``), so every frame reaches the map through the same rays.
FUSION_MAP = dataclasses.replace(LAB_MAP, pixel_skip=1, image_margin=0)
# Goals keep this far from every depth reading of their frame: the lab map's inflation (0.2 m)
# plus one voxel (0.1 m) and a margin, so a goal above a reading lies outside the inflated map
# and the planner does not reject it as in an obstacle (at 0.25 m, goals above a chair's back
# were, once the map kept the back's partly filled top voxels).
GOAL_CLEARANCE_M = 0.35


def fusion_intrinsics(intr: camera.Intrinsics) -> camera.Intrinsics:
    """The camera of the pixels the lab map reads from frames of ``intr``."""
    return intr.strided(LAB_MAP.pixel_skip, LAB_MAP.image_margin)


def fused_pixels(depth: jax.Array) -> jax.Array:
    """The pixels of a whole frame that the lab map reads (a frame of ``fusion_intrinsics``)."""
    skip, margin = LAB_MAP.pixel_skip, LAB_MAP.image_margin
    h, w = depth.shape[-2:]
    return depth[..., margin : h - margin : skip, margin : w - margin : skip]


@dataclasses.dataclass(frozen=True)
class EpisodeConfig:
    """One episode's settings.

    Attributes:
        scene: Scene generator (``jaxfly.world.layouts.GENERATORS``).
        instruction: The operator's instruction; it must name a referent.
        grounder: Grounding backend (``oracle``, ``openai``, ``ollama``).
        url: The server of an HTTP backend.
        airframe: A ``jaxfly.dynamics`` preset.
        policy: A ``jaxfly.policy`` registry name.
        seed: Seeds the layout, the depth model and the oracle.
        altitude_m: Flight altitude above the take-off point.
        duration_s: Timeout [s].
        camera_hz: Camera and map-fusion rate.
        grounding_hz: Grounding query rate (paper: 0.5 Hz).
        vlm_latency_s: Modelled latency of the oracle's answers (real servers: measured).
        image_scale: Colour image size as a share of the D435i's 640 x 480.
        success_radius_m: Goal-error radius of a success (paper: 0.20 m).
        hold_s: Time the vehicle must hold within the radius to end the episode.
        body_radius_m: The airframe's collision sphere.
        goal_clearance_m: Least distance of a goal from every depth reading of its frame; a goal
            closer backs off towards the camera, or there is none (0: the paper's rule, no check;
            :mod:`jaxfly.grounding.clearance`).
        bounds_margin_m: Operating bounds beyond the layout's (none by default).
        absent: Referents left out of a ``lab`` or ``lab_clutter`` layout.
    """

    scene: str = "lab"
    instruction: str = "go to the trash bin"
    grounder: str = "oracle"
    url: str | None = None
    airframe: str = "crazyflie"
    policy: str = "raptor"
    seed: int = 0
    altitude_m: float = 1.2
    duration_s: float = 30.0
    camera_hz: float = 5.0
    grounding_hz: float = 0.5
    vlm_latency_s: float = PAPER_VLM_LATENCY_S
    image_scale: float = 0.25
    success_radius_m: float = 0.20
    hold_s: float = 1.0
    body_radius_m: float = 0.10
    goal_clearance_m: float = GOAL_CLEARANCE_M
    bounds_margin_m: float = 0.0
    absent: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        layouts.generator(self.scene)  # unknown names fail here, listing the choices
        if self.grounder not in BACKENDS:
            raise ValueError(
                f"unknown grounder {self.grounder!r}; choose from {', '.join(BACKENDS)}"
            )
        referent_of(self.instruction)
        unknown = [a for a in self.absent if a not in REFERENTS]
        if unknown or (self.absent and self.scene not in ("lab", "lab_clutter")):
            raise ValueError(f"absent takes referents ({', '.join(REFERENTS)}) of a lab scene")
        if not (self.duration_s > 0 and self.camera_hz > 0 and self.grounding_hz > 0):
            raise ValueError("duration_s, camera_hz and grounding_hz must be > 0")
        if not self.goal_clearance_m >= 0.0:
            raise ValueError(f"goal_clearance_m must be >= 0 m, got {self.goal_clearance_m}")


def referent_of(instruction: str) -> str:
    """The referent an instruction names.

    Raises:
        ValueError: If it names none of :data:`jaxfly.world.scene.REFERENTS` (the message lists
            them).
    """
    text = instruction.lower()
    named = [r for r in REFERENTS if r in text]
    if len(named) != 1:
        raise ValueError(
            f"instruction {instruction!r} must name one referent; "
            f"choose from {', '.join(REFERENTS)}"
        )
    return named[0]


class _Programs:
    """The episode's jitted programs, built once per airframe, policy and camera (cached)."""

    def __init__(
        self, airframe_name: str, policy_name: str, image_scale: float, camera_hz: float
    ) -> None:
        airframe = get_preset(airframe_name)
        policy, shared = get_policy(policy_name)
        # Jitted, as everything below: run eagerly, every jax.numpy call would compile alone.
        params = jax.jit(lambda s, a: policy.bind(policy.config, s, a))(shared, airframe)
        self.airframe, self.policy, self.params = airframe, policy, params
        self.flight_cfg = flight.indoor_config()
        self.intr = camera.D435I_COLOUR_640X480.scaled(image_scale)
        self.ticks = max(1, round(TICK_HZ / camera_hz))
        mount, intr, fc = camera.VLN_MOUNT, self.intr, self.flight_cfg

        fusion_intr = fusion_intrinsics(intr)

        def sense(key: jax.Array, scene: Any, quad: Any) -> tuple:
            pose = camera.mounted_pose(quad.position, quad.quaternion, mount)
            frame, depth = depth_model.sensed_frame(key, scene, pose, intr)
            return frame, depth

        def sense_for_map(key: jax.Array, scene: Any, quad: Any) -> jax.Array:
            pose = camera.mounted_pose(quad.position, quad.quaternion, mount)
            return depth_model.sensed_frame(key, scene, pose, fusion_intr, rgb=False)[1]

        def start(start: jax.Array, key: jax.Array) -> tuple:
            quad = hover_state(airframe, start)
            carry = flight.init(fc, policy, params, airframe, quad, key)
            return quad, carry, *fusion.empty(LAB_MAP, start)

        self.start = jax.jit(start)
        self.sense = jax.jit(sense)
        self.sense_for_map = jax.jit(sense_for_map)
        self.fuse = jax.jit(
            lambda m, q, d: flight.fuse_view(FUSION_MAP, m, q, d, mount, fusion_intr)
        )
        self.advance = jax.jit(
            lambda c, g, goal, new: flight.advance(
                fc, policy, params, airframe, c, g, goal, new, self.ticks
            )
        )


@functools.lru_cache(maxsize=4)
def _programs(airframe: str, policy: str, image_scale: float, camera_hz: float) -> _Programs:
    return _Programs(airframe, policy, image_scale, camera_hz)


def run_episode(cfg: EpisodeConfig, backend: Any = None) -> dict:
    """Flies one episode; returns its record (metrics, stage records, traces for the figures).

    Args:
        cfg: The episode.
        backend: A grounding backend to use instead of building ``cfg.grounder`` (tests).

    Returns:
        A dict with ``metrics`` (:func:`jaxfly.sim.episode_metrics.summarize`), ``records``
        (supervisor transitions and grounding answers), ``trace`` (numpy arrays per tick) and the
        ``layout``.
    """
    referent = referent_of(cfg.instruction)
    key = jax.random.key(cfg.seed)
    k_layout, k_sense = jax.random.split(key)
    layout = jax.jit(_generator(cfg))(k_layout)
    progs = _programs(cfg.airframe, cfg.policy, cfg.image_scale, cfg.camera_hz)
    takeoff = np.asarray(layout.takeoff[:3], np.float64)
    start = takeoff + [0.0, 0.0, cfg.altitude_m]
    quad, carry, log_map, grid = progs.start(
        jnp.asarray(start, jnp.float32), jax.random.key(cfg.seed + 1)
    )
    backend = backend or make_backend(cfg.grounder, **({"url": cfg.url} if cfg.url else {}))
    bounds = tuple(float(b) + cfg.bounds_margin_m for b in np.asarray(layout.bounds_half))
    sup_cfg = SupervisorConfig(bounds_m=bounds)
    sup = init_supervisor(tuple(float(x) for x in start))
    # The goal at the current flight altitude (the paper's z-clamp with a zero band): the vehicle
    # ends above the referent, as in the paper's flights.
    proj = make_projection_params(altitude_band_m=0.0, clearance_m=cfg.goal_clearance_m)
    frames = int(math.ceil(cfg.duration_s * cfg.camera_hz))
    query_every = max(1, round(cfg.camera_hz / cfg.grounding_hz))
    goal, new_goal, committed = jnp.asarray(start, jnp.float32), False, False
    pending: list[tuple[float, object]] = []  # (arrival time, event): answers, planner verdicts
    records: list[dict] = []
    traces, answers, visible, logged_frames = [], [], [], []
    hold = 0
    tick_s = 1.0 / TICK_HZ
    for k in range(frames):
        t = k / cfg.camera_hz
        k_frame = jax.random.fold_in(k_sense, k)
        if k % query_every == 0:
            frame, depth = progs.sense(k_frame, layout.scene, carry.quad)
            map_depth = fused_pixels(depth)
        else:
            map_depth = progs.sense_for_map(k_frame, layout.scene, carry.quad)
        log_map, grid = progs.fuse(log_map, carry.quad, map_depth)
        if k % query_every == 0:
            answer, seen = _ground(
                cfg, backend, referent, layout, frame, depth, carry.quad, progs, proj, k, t
            )
            answers.append(answer)
            visible.append(seen)
            measured = float(answer.timings.get("total") or 0.0)
            latency = cfg.vlm_latency_s if cfg.grounder == "oracle" else measured
            pending.append((t + latency, answer))
            if len(logged_frames) < 8:
                logged_frames.append((t, np.asarray(frame.rgb), answer))
        # Events reach the supervisor in time order, each stamped with its arrival.
        due = sorted((e for e in pending if e[0] <= t), key=lambda e: e[0])
        pending = [e for e in pending if e[0] > t]
        for arrives, event in due:
            if isinstance(event, GroundingResult):
                event = dataclasses.replace(event, t=arrives)
            sup, rec = supervisor_step(sup_cfg, sup, event)
            records.append({"kind": "supervisor", **rec.to_dict()})
            if rec.action == PUBLISH:
                goal, new_goal, committed = jnp.asarray(rec.goal, jnp.float32), True, True
        carry, trace = progs.advance(carry, grid, goal, jnp.asarray(new_goal))
        new_goal = False
        trace = jax.tree.map(np.asarray, trace)
        traces.append(trace)
        for i in np.flatnonzero(np.isin(trace.report, VERDICTS)):
            t_verdict = t + (i + 1) * tick_s
            pending.append((t_verdict, PlannerReport(t_verdict, int(trace.report[i]))))
        near = episode_metrics.footprint_distance(layout, referent, trace.position[-1])
        hold = hold + 1 if committed and near <= cfg.success_radius_m else 0
        if hold / cfg.camera_hz >= cfg.hold_s:
            break
    trace = jax.tree.map(lambda *x: np.concatenate(x), *traces)
    metrics = episode_metrics.summarize(cfg, layout, referent, trace, records, answers, visible)
    return {
        "metrics": metrics,
        "records": records + [{"kind": "grounding", **a.to_dict()} for a in answers],
        "trace": trace,
        "layout": layout,
        "frames": logged_frames,
        "intrinsics": progs.intr,
    }


def _generator(cfg: EpisodeConfig) -> Any:
    """The layout generator of ``cfg.scene``, with ``cfg.absent`` referents left out."""
    if not cfg.absent:
        return layouts.generator(cfg.scene)
    base = layouts.LAB if cfg.scene == "lab" else layouts.LAB_CLUTTER
    present = tuple(p and r not in cfg.absent for p, r in zip(base.present, REFERENTS, strict=True))
    spec = dataclasses.replace(base, present=present)
    return functools.partial(layouts.lab, spec=spec)


def _ground(cfg, backend, referent, layout, frame, depth, quad, progs, proj, k, t) -> tuple:  # noqa: ANN001
    """One grounding query on the frame taken at ``t``: (result, referent in view)."""
    rgb = np.asarray(frame.rgb)
    seg = np.asarray(class_mask(layout.scene, frame.instance, referent))
    request = GroundingRequest(
        image=rgb, instruction=cfg.instruction, segmentation=seg, key=oracle_key(cfg.seed, k)
    )
    pose = camera.mounted_pose(quad.position, quad.quaternion, camera.VLN_MOUNT)
    depth_np = np.asarray(depth, np.float32)
    depth_np = np.where(depth_np > 0, depth_np, np.nan)
    return ground_once(backend, request, depth_np, progs.intr, pose, proj, t=t), bool(seg.any())
