"""The onboard load of ``jaxfly bench onboard``: the real planner and grounding, each in a thread.

- **Planner**: EGO-Planner (``jaxfly.planner.ego.plan``, jitted) replans a mid-density forest
  problem at ``planner_hz`` from a start that moves along the straight line, as the replan FSM
  would while flying.
- **Grounding**: the grounding pipeline (``jaxfly.grounding.pipeline.ground_once``) runs at
  ``grounding_hz`` on frames from the synthetic D435i camera, with the ``oracle`` backend. The
  oracle stands in for the VLM, whose weights cannot run here. It still does every CPU stage:
  rendering, the cell read-out, parsing and back-projection.

Each task records its latency per run and how often it fell behind its period.
"""

from __future__ import annotations

import multiprocessing
import queue
import threading
import time
from collections.abc import Callable
from typing import Any

import jax
import numpy as np

from jaxfly.grounding.backend_types import GroundingRequest
from jaxfly.grounding.backends import make_backend, oracle_key
from jaxfly.grounding.pipeline import ground_once
from jaxfly.grounding.project import make_projection_params
from jaxfly.planner.config import EgoConfig
from jaxfly.planner.ego import make_request, plan
from jaxfly.planner.forest import forest_problem
from jaxfly.planner.occupancy import MapConfig, grid_from_scene
from jaxfly.world.camera import d435i_colour, make_camera_pose
from jaxfly.world.forest import DENSITIES
from jaxfly.world.rendering import render_numpy
from jaxfly.world.rooms import FIRST_OBJECT, Upright, cylinder_room


class PeriodicTask:
    """Calls ``fn`` every ``1/hz`` s in a daemon thread and records each call's latency."""

    def __init__(self, name: str, hz: float, fn: Callable[[int], None]) -> None:
        self.name, self.period, self.fn = name, 1.0 / hz, fn
        self.latencies: list[float] = []
        self.overruns = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        next_time = time.perf_counter()
        k = 0
        while not self._stop.is_set():
            t0 = time.perf_counter()
            self.fn(k)
            self.latencies.append(time.perf_counter() - t0)
            k += 1
            next_time += self.period
            if time.perf_counter() > next_time:
                self.overruns += 1
                next_time = time.perf_counter()
            self._stop.wait(max(0.0, next_time - time.perf_counter()))

    def stop(self) -> dict[str, Any]:
        """Stops the thread; returns runs, achieved rate and latency percentiles [ms]."""
        self._stop.set()
        self._thread.join(timeout=30.0)
        lat = np.array(self.latencies) * 1e3
        return {
            "runs": int(lat.size),
            "latency_ms_p50": float(np.percentile(lat, 50)) if lat.size else float("nan"),
            "latency_ms_p99": float(np.percentile(lat, 99)) if lat.size else float("nan"),
            "overruns": self.overruns,
        }


def planner_task() -> Callable[[int], None]:
    """A jitted EGO-Planner replan on a fixed forest (compiled before it is returned)."""
    cfg, map_cfg = EgoConfig(), MapConfig()
    problem = forest_problem(jax.random.PRNGKey(0), DENSITIES["mid"])
    start, goal = np.asarray(problem.start), np.asarray(problem.goal)
    half_extent = 0.5 * np.asarray(map_cfg.shape) * map_cfg.resolution
    grid = grid_from_scene(map_cfg, problem.scene, start - half_extent)
    plan_jit = jax.jit(plan, static_argnums=0)

    def replan(k: int) -> None:
        progress = (k % 20) * 0.05  # the vehicle moves 5 cm per replan along the line
        request = make_request(cfg, start + progress * (goal - start) * 0.2, goal)
        jax.block_until_ready(plan_jit(cfg, grid, request).status)

    replan(0)
    return replan


def grounding_task() -> Callable[[int], None]:
    """One grounding query per call: render, oracle, parse, back-project."""
    width, height = 640, 480
    intrinsics = d435i_colour(width, height)
    scene = cylinder_room([Upright(3.0, 0.3, 0.3, 0.8)])
    backend = make_backend("oracle")
    params = make_projection_params()

    def query(k: int) -> None:
        pose = make_camera_pose(position=(0.0, 0.02 * (k % 10), 1.0))
        depth, instance, rgb = render_numpy(scene, pose, intrinsics)
        request = GroundingRequest(
            image=rgb, instruction="go to the trash bin", segmentation=instance == FIRST_OBJECT,
            key=oracle_key(0, k),
        )  # fmt: skip
        ground_once(backend, request, depth, intrinsics,
                    pose, params)  # fmt: skip

    query(0)
    return query


class Loads:
    """The running load tasks (threads of this process)."""

    def __init__(self, tasks: list[PeriodicTask]) -> None:
        self.tasks = tasks

    def stop(self) -> dict[str, Any]:
        """Stops every task; returns their statistics by name."""
        return {task.name: task.stop() for task in self.tasks}


def _build(name: str, factory: Callable[[], Callable[[int], None]]) -> Callable[[int], None]:
    try:
        return factory()
    except ImportError as err:
        flag = f"--{name}-hz 0"
        raise ValueError(f"the {name} load needs the {name} package ({err}); pass {flag}") from err


def start_loads(planner_hz: float, grounding_hz: float) -> Loads:
    """Compiles and starts the planner and grounding tasks (a rate of 0 leaves one out).

    Raises:
        ValueError: If a requested task's package is not installed.
    """
    tasks = []
    if planner_hz > 0:
        tasks.append(PeriodicTask("planner", planner_hz, _build("planner", planner_task)))
    if grounding_hz > 0:
        tasks.append(PeriodicTask("grounding", grounding_hz, _build("grounding", grounding_task)))
    return Loads(tasks)


def _load_process(planner_hz: float, grounding_hz: float, status: Any, stop: Any, out: Any) -> None:
    try:
        loads = start_loads(planner_hz, grounding_hz)
    except Exception as err:  # noqa: BLE001 - reported to the parent, which raises it
        status.put(("error", f"{type(err).__name__}: {err}"))
        return
    status.put(("ready", ""))
    stop.wait(timeout=3600.0)
    out.put(loads.stop())


class ProcessLoads:
    """The same tasks in a child process: they share the CPUs but not the GIL.

    This is how a deployment isolates its control loop from Python-heavy stages; with threads, a
    load thread holding the GIL delays the control loop by up to the switch interval.
    """

    def __init__(self, planner_hz: float, grounding_hz: float, timeout_s: float = 300.0) -> None:
        """Starts the child and waits until its tasks are compiled and running.

        Raises:
            ValueError: If the child could not start its tasks (e.g. a package is missing).
            RuntimeError: If it did not report within ``timeout_s``.
        """
        ctx = multiprocessing.get_context("spawn")  # no fork of a process that runs JAX threads
        status, self._stop, self._out = ctx.Queue(), ctx.Event(), ctx.Queue()
        self._proc = ctx.Process(
            target=_load_process,
            args=(planner_hz, grounding_hz, status, self._stop, self._out),
            daemon=True,
        )
        self._proc.start()
        try:
            kind, message = status.get(timeout=timeout_s)
        except queue.Empty:
            self._proc.terminate()
            raise RuntimeError(f"the load process did not start within {timeout_s} s") from None
        if kind == "error":
            self._proc.join(timeout=10.0)
            raise ValueError(f"the load process failed: {message}")

    def stop(self) -> dict[str, Any]:
        """Stops the child; returns its tasks' statistics."""
        self._stop.set()
        try:
            stats = self._out.get(timeout=60.0)
        finally:
            self._proc.join(timeout=10.0)
        return stats
