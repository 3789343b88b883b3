"""EGO-Planner in JAX: B-splines, the occupancy map, the optimiser, replanning and the bridge.

Written for one problem (one map, one request); ``jax.vmap`` batches it, and
:func:`plan_batch` runs a batch without lock-stepping its optimiser rounds. Uses only plain arrays
(never :mod:`jaxfly.policy` or :mod:`jaxfly.grounding`), so the simulator, the stack and the
benchmarks can share it. See docs/planner.md.

Typical use::

    grid = occupancy.grid_from_scene(MapConfig(...), scene, origin)
    result = jax.jit(plan, static_argnums=0)(EgoConfig(), grid, make_request(cfg, start, goal))
"""

from jaxfly.planner.batch import BatchConfig, plan_batch
from jaxfly.planner.bspline import Spline, hover_spline, make_spline
from jaxfly.planner.config import (
    Capacities,
    EgoConfig,
    EgoParameters,
    InitMode,
    SolverOptions,
    Status,
)
from jaxfly.planner.ego import PlanRequest, PlanResult, make_request, plan
from jaxfly.planner.forest import ForestProblem, forest_problems
from jaxfly.planner.lbfgs import LbfgsConfig
from jaxfly.planner.occupancy import (
    LogOddsMap,
    MapConfig,
    OccupancyGrid,
    empty_map,
    grid_from_scene,
    inflate,
    is_occupied,
    recenter,
)
from jaxfly.planner.raycast import fuse_depth
from jaxfly.planner.replan import (
    FsmConfig,
    FsmInput,
    FsmOutput,
    FsmState,
    Mode,
    Report,
    fsm_init,
    fsm_step,
)
from jaxfly.planner.tracking import BridgeConfig, BridgeState, bridge_init, bridge_step

__all__ = [
    "BridgeConfig",
    "BridgeState",
    "Capacities",
    "EgoConfig",
    "EgoParameters",
    "ForestProblem",
    "FsmConfig",
    "FsmInput",
    "FsmOutput",
    "FsmState",
    "InitMode",
    "BatchConfig",
    "LbfgsConfig",
    "LogOddsMap",
    "MapConfig",
    "Mode",
    "OccupancyGrid",
    "PlanRequest",
    "PlanResult",
    "SolverOptions",
    "Report",
    "Spline",
    "Status",
    "bridge_init",
    "bridge_step",
    "empty_map",
    "forest_problems",
    "fuse_depth",
    "grid_from_scene",
    "hover_spline",
    "inflate",
    "is_occupied",
    "make_request",
    "make_spline",
    "plan",
    "plan_batch",
    "recenter",
    "fsm_init",
    "fsm_step",
]
