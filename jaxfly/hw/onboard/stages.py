"""The onboard runtime's stages, each wrapping one package: mapping + planning, and grounding.

- :class:`PlannerStage` holds the vehicle's map and planner state and runs the stack's own
  functions on them, jitted once: the depth fusion (:func:`jaxfly.stack.fusion.fuse`) on each
  frame, and the 100 Hz planner tick (:func:`jaxfly.stack.tick.tick`: EGO's replan FSM plus the
  tracking bridge, as simulation flies it). The tick takes odometry and an optional new goal, and
  returns the setpoint (position, velocity feed-forward, yaw) and the planner's report. Only the
  lock between the perception and control threads and the host transfers are its own.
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
from typing import TYPE_CHECKING, Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxfly.grounding.backend_types import GroundingRequest
from jaxfly.grounding.backends import oracle_key
from jaxfly.grounding.pipeline import ground_once
from jaxfly.grounding.project import make_projection_params
from jaxfly.hw.onboard.camera import Frame
from jaxfly.planner import MapConfig
from jaxfly.planner.replan import Report
from jaxfly.stack import fusion
from jaxfly.stack import tick as stack_tick
from jaxfly.stack.tick import TickInputs
from jaxfly.world.camera import make_camera_pose

if TYPE_CHECKING:
    from jaxfly.planner.replan import Report


class TickOutput(NamedTuple):
    """One planner tick's result on the host (numpy, ENU): ``stack.tick.TickOutputs`` fetched."""

    position: np.ndarray
    velocity: np.ndarray
    yaw: float
    report: Report  # the planner's verdict, as the supervisor takes it (NONE on most ticks)
    mode: int  # jaxfly.planner.Mode
    planned: bool
    status: int  # jaxfly.planner.Status of the plan, when one ran


class PlannerStage:
    """The map and the planner, for one vehicle (see the module docstring)."""

    def __init__(self, position: np.ndarray, yaw: float,
                 map_shape: tuple[int, int, int] = (64, 64, 30), seed: int = 0,
                 max_vel: float | None = None, max_acc: float | None = None) -> None:  # fmt: skip
        """Starts hovering at ``position`` with an empty (unknown) map around it.

        Args:
            position: Hover position (ENU).
            yaw: Heading [rad].
            map_shape: Voxels of the local map at 0.1 m (default +-3.2 x 3.2 x 3 m: the indoor
                volume, small enough to fuse a frame in tens of ms on a CPU).
            seed: PRNG seed of the planner's random initialisation.
            max_vel: Per-axis speed limit of the plans [m/s] (None: the indoor 1 m/s of
                :func:`jaxfly.stack.tick.indoor_config`, which the simulator flies too).
            max_acc: Per-axis acceleration limit [m/s^2] (None: the indoor 2 m/s^2).
        """
        limits = {"max_vel": max_vel, "max_acc": max_acc}
        self.config = stack_tick.indoor_config(**{k: v for k, v in limits.items() if v is not None})
        # Every 4th pixel: at 320 x 240 that is 4800 rays, ~4 cm apart at 2 m, finer than a voxel.
        self.map_cfg = MapConfig(shape=map_shape, pixel_skip=4)
        self._seed = seed
        self._map_lock = threading.Lock()
        self._tick_fn = jax.jit(functools.partial(stack_tick.tick, self.config))
        self._fuse_fn = jax.jit(functools.partial(fusion.fuse, self.map_cfg))
        self.rate_hz = self.config.bridge.rate_hz
        self.reset(position, yaw)

    def reset(self, position: np.ndarray, yaw: float) -> None:
        """Hovering at ``position`` with an empty map around it (no recompilation)."""
        position = jnp.asarray(position, jnp.float32)
        key = jax.random.PRNGKey(self._seed)
        self.state = stack_tick.init(self.config, position, key, yaw)
        with self._map_lock:
            self.log_map, self.grid = fusion.empty(self.map_cfg, position)

    def warm_up(
        self, frame: Frame, optical_to_body: np.ndarray, camera_offset: np.ndarray
    ) -> float:
        """Compiles the fusion and the tick (a planning one) before flight; returns seconds.

        Tracing the planner holds the GIL for seconds; done in flight it would starve the
        bridge's threads into a lost-link failsafe. The state is reset afterwards.
        """
        t0 = time.perf_counter()
        position = np.asarray(jax.device_get(self.state.fsm.goal), np.float64)
        yaw = float(jax.device_get(self.state.bridge.yaw))
        self.fuse(frame, make_camera_pose(position, (1.0, 0.0, 0.0, 0.0), optical_to_body,
                                          camera_offset))  # fmt: skip
        self.tick(position, np.zeros(3), position + np.array([1.0, 0.0, 0.0]))
        self.tick(position, np.zeros(3), None)
        self.reset(position, yaw)
        return time.perf_counter() - t0

    def fuse(self, frame: Frame, pose: Any) -> None:
        """Fuses a depth frame seen from ``pose`` (a ``world.camera.CameraPose``), into the map."""
        with self._map_lock:
            log_map = self.log_map
        log_map, grid = self._fuse_fn(log_map, frame.depth, pose, frame.intrinsics)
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
        inputs = TickInputs(
            position=jnp.asarray(position, jnp.float32),
            velocity=jnp.asarray(velocity, jnp.float32),
            goal=jnp.asarray(goal if new_goal else np.zeros(3), jnp.float32),
            new_goal=jnp.asarray(new_goal),
            grid=grid,
        )
        self.state, out = self._tick_fn(self.state, inputs)
        sp, report, mode, planned, status = jax.device_get(
            (out.setpoint, out.report, out.mode, out.planned, out.status)
        )
        return TickOutput(
            np.asarray(sp.position, np.float64),
            np.asarray(sp.velocity, np.float64),
            float(sp.yaw),
            Report(int(report)),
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
        self.backend, self.config = backend, config
        self.params = make_projection_params()
        self.queries = 0

    def query(self, frame: Frame, pose: Any) -> tuple[Any, Any]:
        """Grounds ``frame`` seen from ``pose`` (a grounding ``CameraPose``).

        Returns:
            ``(result, raw)``: the result with the stand-off applied to its goal, and the
            pipeline's own result.
        """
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
