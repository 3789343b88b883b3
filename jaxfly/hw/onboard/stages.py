"""The onboard runtime's stages, each wrapping one package: mapping + planning, and grounding.

- :class:`PlannerStage` runs the occupancy map fused from depth (``jaxfly.planner.occupancy``) and
  one 100 Hz tick of EGO's replan FSM plus the tracking bridge (``jaxfly.planner.replan`` and
  ``.bridge``), both jitted. The tick takes odometry and an optional new goal, and returns the
  setpoint (position, velocity feed-forward, yaw) and the planner's report.
- :class:`GroundingStage` runs one query of the grounding pipeline
  (``jaxfly.grounding.pipeline``) on a frame and the pose at capture. It then applies the stand-off:
  the projected goal lies on the referent's surface, which the inflated map marks occupied (the
  planner would reject it). So the goal is pulled back towards the camera, horizontally, by
  ``standoff_m`` before the supervisor checks it.
"""

from __future__ import annotations

import dataclasses
import functools
import threading
import time
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxfly.hw.onboard.camera import Frame


class TickOutput(NamedTuple):
    """One planner tick's result (numpy, ENU)."""

    position: np.ndarray
    velocity: np.ndarray
    yaw: float
    report: int  # jaxfly.planner.replan.Report: 0 none, 1 done, 2 rejected, 3 failed
    mode: int  # jaxfly.planner.replan.Mode
    planned: bool
    status: int  # jaxfly.planner.config.Status of the plan, when one ran


def _tick(fsm_cfg: Any, ego: Any, bridge_cfg: Any, fsm_state: Any, bridge_state: Any,
          position: jax.Array, velocity: jax.Array, goal: jax.Array, new_goal: jax.Array,
          grid: Any) -> tuple[Any, ...]:  # fmt: skip
    from jaxfly.planner.bridge import bridge_step  # noqa: PLC0415
    from jaxfly.planner.replan import FsmInput, fsm_step  # noqa: PLC0415

    obs = FsmInput(position=position, velocity=velocity, traj_time=bridge_state.time, goal=goal,
                   new_goal=new_goal)  # fmt: skip
    fsm_state, out = fsm_step(fsm_cfg, ego, fsm_state, obs, grid)
    bridge_state, setpoint, report = bridge_step(bridge_cfg, bridge_state, out, position)
    return fsm_state, bridge_state, setpoint, report, fsm_state.mode, out.planned, out.status


def _fuse(map_cfg: Any, log_map: Any, depth: jax.Array, cam_pos: jax.Array, cam_rot: jax.Array,
          intrinsics: Any, center: jax.Array) -> tuple[Any, Any]:  # fmt: skip
    from jaxfly.planner.occupancy import fuse_depth, inflate, recenter  # noqa: PLC0415

    log_map = recenter(map_cfg, log_map, center)
    log_map = fuse_depth(map_cfg, log_map, depth, cam_pos, cam_rot, intrinsics)
    return log_map, inflate(map_cfg, log_map)


class PlannerStage:
    """The map and the planner, for one vehicle (see the module docstring)."""

    def __init__(self, position: np.ndarray, yaw: float,
                 map_shape: tuple[int, int, int] = (64, 64, 30), seed: int = 0,
                 max_vel: float = 1.0, max_acc: float = 2.0) -> None:  # fmt: skip
        """Starts hovering at ``position`` with an empty (unknown) map around it.

        Args:
            position: Hover position (ENU).
            yaw: Heading [rad].
            map_shape: Voxels of the local map at 0.1 m (default +-3.2 x 3.2 x 3 m: the indoor
                volume, small enough to fuse a frame in tens of ms on a CPU).
            seed: PRNG seed of the planner's random initialisation.
            max_vel: Per-axis speed limit of the plans [m/s] (1 m/s: an indoor volume, and
                RAPTOR's PX4 observation clips velocity errors at 1 m/s).
            max_acc: Per-axis acceleration limit [m/s^2].
        """
        from jaxfly.planner.bridge import BridgeConfig  # noqa: PLC0415
        from jaxfly.planner.config import EgoConfig  # noqa: PLC0415
        from jaxfly.planner.occupancy import MapConfig  # noqa: PLC0415
        from jaxfly.planner.replan import FsmConfig  # noqa: PLC0415

        self.ego, self.fsm_cfg = EgoConfig(max_vel=max_vel, max_acc=max_acc), FsmConfig()
        self.bridge_cfg = BridgeConfig(rate_hz=1.0 / self.fsm_cfg.tick)
        # Every 4th pixel: at 320 x 240 that is 4800 rays, ~4 cm apart at 2 m, finer than a voxel.
        self.map_cfg = MapConfig(shape=map_shape, pixel_skip=4)
        self._seed = seed
        self._map_lock = threading.Lock()
        self._tick_fn = jax.jit(functools.partial(_tick, self.fsm_cfg, self.ego, self.bridge_cfg))
        self._fuse_fn = jax.jit(functools.partial(_fuse, self.map_cfg), static_argnums=(4,))
        self.rate_hz = self.bridge_cfg.rate_hz
        self.reset(position, yaw)

    def reset(self, position: np.ndarray, yaw: float) -> None:
        """Hovering at ``position`` with an empty map around it (no recompilation)."""
        from jaxfly.planner.bridge import bridge_init  # noqa: PLC0415
        from jaxfly.planner.occupancy import empty_map, inflate  # noqa: PLC0415
        from jaxfly.planner.replan import fsm_init  # noqa: PLC0415

        position = jnp.asarray(position, jnp.float32)
        self.fsm_state = fsm_init(self.ego, position, jax.random.PRNGKey(self._seed))
        self.bridge_state = bridge_init(self.fsm_state.traj, yaw)
        with self._map_lock:
            self.log_map = empty_map(self.map_cfg, position)
            self.grid = inflate(self.map_cfg, self.log_map)

    def warm_up(
        self, frame: Frame, optical_to_body: np.ndarray, camera_offset: np.ndarray
    ) -> float:
        """Compiles the fusion and the tick (a planning one) before flight; returns seconds.

        Tracing the planner holds the GIL for seconds; done in flight it would starve the
        bridge's threads into a lost-link failsafe. The state is reset afterwards.
        """
        import time  # noqa: PLC0415

        t0 = time.perf_counter()
        position = np.asarray(jax.device_get(self.fsm_state.goal), np.float64)
        yaw = float(jax.device_get(self.bridge_state.yaw))
        self.fuse(frame, position, np.eye(3), optical_to_body, camera_offset)
        self.tick(position, np.zeros(3), position + np.array([1.0, 0.0, 0.0]))
        self.tick(position, np.zeros(3), None)
        self.reset(position, yaw)
        return time.perf_counter() - t0

    def fuse(self, frame: Frame, body_position: np.ndarray, body_rotation: np.ndarray,
             optical_to_body: np.ndarray, camera_offset: np.ndarray) -> None:  # fmt: skip
        """Fuses one depth frame, taken at the given body pose, into the map."""
        from jaxfly.planner.occupancy import camera_pose  # noqa: PLC0415
        from jaxfly.planner.scene import Intrinsics  # noqa: PLC0415

        intr = frame.intrinsics
        height, width = frame.depth.shape
        planner_intr = Intrinsics(width, height, *(float(np.asarray(getattr(intr, k)))
                                                   for k in ("fx", "fy", "cx", "cy")))  # fmt: skip
        cam_pos, cam_rot = camera_pose(jnp.asarray(body_position, jnp.float32),
                                       jnp.asarray(body_rotation, jnp.float32),
                                       jnp.asarray(optical_to_body, jnp.float32),
                                       jnp.asarray(camera_offset, jnp.float32))  # fmt: skip
        depth = jnp.asarray(np.nan_to_num(frame.depth, nan=0.0), jnp.float32)
        with self._map_lock:
            log_map = self.log_map
        log_map, grid = self._fuse_fn(log_map, depth, cam_pos, cam_rot, planner_intr,
                                      jnp.asarray(body_position, jnp.float32))  # fmt: skip
        jax.block_until_ready(grid)
        with self._map_lock:
            self.log_map, self.grid = log_map, grid

    def tick(
        self, position: np.ndarray, velocity: np.ndarray, goal: np.ndarray | None
    ) -> TickOutput:
        """One 100 Hz tick: the FSM (planning when it must), then the tracking bridge."""
        with self._map_lock:
            grid = self.grid
        new_goal = goal is not None
        goal_arr = jnp.asarray(goal if new_goal else np.zeros(3), jnp.float32)
        out = self._tick_fn(self.fsm_state, self.bridge_state, jnp.asarray(position, jnp.float32),
                            jnp.asarray(velocity, jnp.float32), goal_arr, jnp.asarray(new_goal),
                            grid)  # fmt: skip
        self.fsm_state, self.bridge_state, setpoint, report, mode, planned, status = out
        sp = jax.device_get(setpoint)
        return TickOutput(
            np.asarray(sp.position, np.float64),
            np.asarray(sp.velocity, np.float64),
            float(sp.yaw),
            int(report),
            int(mode),
            bool(planned),
            int(status),
        )


@dataclasses.dataclass(frozen=True)
class GroundingConfig:
    """Grounding settings of the runtime.

    Attributes:
        instruction: The operator's instruction.
        standoff_m: Horizontal distance kept from the projected goal [m].
        seed: Seed of the oracle's noise (one key per query).
        max_age_s: An answer that comes back later than this after its frame was captured is
            not used (the scene may have changed since): it becomes "no goal this frame".
    """

    instruction: str = "go to the trash bin"
    standoff_m: float = 0.6
    seed: int = 0
    max_age_s: float = 3.0


class GroundingStage:
    """One grounding query per call (see the module docstring)."""

    def __init__(self, backend: Any, config: GroundingConfig) -> None:
        from jaxfly.grounding.project import make_projection_params  # noqa: PLC0415

        self.backend, self.config = backend, config
        self.params = make_projection_params()
        self.queries = 0

    def query(self, frame: Frame, pose: Any) -> tuple[Any, Any]:
        """Grounds ``frame`` seen from ``pose`` (a grounding ``CameraPose``).

        Returns:
            ``(result, raw)``: the result with the stand-off applied to its goal, and the
            pipeline's own result.
        """
        from jaxfly.grounding.backend_types import GroundingRequest  # noqa: PLC0415
        from jaxfly.grounding.backends import oracle_key  # noqa: PLC0415
        from jaxfly.grounding.pipeline import ground_once  # noqa: PLC0415

        request = GroundingRequest(
            image=frame.rgb, instruction=self.config.instruction,
            segmentation=frame.segmentation, key=oracle_key(self.config.seed, self.queries),
        )  # fmt: skip
        self.queries += 1
        raw = ground_once(self.backend, request, frame.depth, frame.intrinsics, pose, self.params,
                          t=frame.t)  # fmt: skip
        age = time.monotonic() - frame.t  # Frame.t is time.monotonic() at capture
        if age > self.config.max_age_s:
            why = f"stale answer: its frame is {age:.1f} s old (limit {self.config.max_age_s:g} s)"
            raw = dataclasses.replace(raw, valid=False, stage="backend", reason=why, goal=None)
        if not raw.valid or raw.goal is None:
            return raw, raw
        camera = np.asarray(pose.position, np.float64)
        goal = np.asarray(raw.goal, np.float64)
        return dataclasses.replace(raw, goal=standoff(goal, camera, self.config.standoff_m)), raw


def standoff(goal: np.ndarray, camera: np.ndarray, distance: float) -> tuple[float, float, float]:
    """``goal`` moved horizontally towards ``camera`` by ``distance`` (not past the camera)."""
    d = goal[:2] - camera[:2]
    horizontal = float(np.linalg.norm(d))
    if horizontal < 1e-6:
        return (float(goal[0]), float(goal[1]), float(goal[2]))
    pulled = goal[:2] - d / horizontal * min(distance, horizontal)
    return (float(pulled[0]), float(pulled[1]), float(goal[2]))
