"""The onboard runtime's planner stage: the vehicle's map and planner state behind a lock.

:class:`PlannerStage` holds them and runs the stack's own functions on them, jitted once: the
depth fusion (:func:`jaxfly.stack.fusion.fuse`) on each frame, and the 100 Hz planner tick
(:func:`jaxfly.stack.tick.tick`: EGO's replan FSM plus the tracking bridge, as simulation flies
it). The tick takes odometry and an optional new goal, and returns the setpoint (position,
velocity feed-forward, yaw) and the planner's report. Only the lock between the perception and
control threads and the host transfers are its own.
"""

from __future__ import annotations

import functools
import threading
import time
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxfly.hw.onboard.camera import Frame
from jaxfly.planner import MapConfig
from jaxfly.planner.replan import Report
from jaxfly.stack import fusion
from jaxfly.stack import tick as stack_tick
from jaxfly.stack.tick import TickInputs
from jaxfly.world.camera import make_camera_pose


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
