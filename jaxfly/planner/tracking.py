"""The tracking bridge: the active B-spline as a 100 Hz stream of setpoints.

Each tick samples the trajectory at the bridge's own progress time into position, velocity and
acceleration setpoints (EGO's ``traj_server``: past the end, the final position at rest) and a
yaw that looks ``yaw_lookahead`` seconds ahead, limited to ``yaw_rate_max`` and, within the
limit, low-passed.
When a new trajectory is loaded, the progress time restarts at the point of the new path nearest
the vehicle (*VLN on the Fly*, Sec. III-D), which removes the jump a lagging vehicle would see.
The FSM's report (done, rejected, failed) passes through upward with the setpoint.
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
from flax import struct

from jaxfly.dynamics import Setpoint
from jaxfly.planner import bspline
from jaxfly.planner.bspline import Spline
from jaxfly.planner.numerics import masks
from jaxfly.planner.replan import FsmOutput, Report


@dataclasses.dataclass(frozen=True)
class BridgeConfig:
    """Bridge parameters.

    Attributes:
        rate_hz: Setpoint rate.
        yaw_lookahead: Heading looks at the path this far ahead [s] (EGO ``time_forward``).
        yaw_min_distance: Hold the yaw when the look-ahead vector is shorter [m].
        yaw_rate_max: Yaw-rate limit [rad/s].
        yaw_filter: Weight of the previous yaw in the low-pass (EGO: 0.5).
        resume_window: Nearest-point search covers this much of a new trajectory [s].
        resume_samples: Samples of that search.
    """

    rate_hz: float = 100.0
    yaw_lookahead: float = 1.0
    yaw_min_distance: float = 0.1
    yaw_rate_max: float = math.pi
    yaw_filter: float = 0.5
    resume_window: float = 3.0
    resume_samples: int = 301

    @property
    def period(self) -> float:
        """Tick period [s]."""
        return 1.0 / self.rate_hz


@struct.dataclass
class BridgeState:
    """Bridge memory.

    Attributes:
        traj: Active trajectory.
        time: Progress along it [s].
        yaw: Last yaw setpoint [rad].
        yaw_rate: Last yaw-rate setpoint [rad/s].
    """

    traj: Spline
    time: jax.Array
    yaw: jax.Array
    yaw_rate: jax.Array


def bridge_init(traj: Spline, yaw: jax.Array | float = 0.0) -> BridgeState:
    """A bridge at the start of ``traj`` (e.g. a hover spline) with heading ``yaw``."""
    dtype = traj.dt.dtype
    return BridgeState(
        traj=traj,
        time=jnp.zeros((), dtype),
        yaw=jnp.asarray(yaw, dtype),
        yaw_rate=jnp.zeros((), dtype),
    )


def nearest_time(cfg: BridgeConfig, traj: Spline, position: jax.Array) -> jax.Array:
    """Time of the point of ``traj`` (within ``resume_window``) nearest ``position``."""
    end = jnp.minimum(traj.duration, cfg.resume_window)
    times = jnp.linspace(0.0, 1.0, cfg.resume_samples, dtype=traj.dt.dtype) * end
    dist = jnp.linalg.norm(bspline.sample(traj, times) - position, axis=-1)
    return times[masks.argmin(dist)]


def load(cfg: BridgeConfig, st: BridgeState, traj: Spline, position: jax.Array) -> BridgeState:
    """Switches to ``traj``, resuming from its point nearest the vehicle."""
    return st.replace(traj=traj, time=nearest_time(cfg, traj, position))


def _wrap(angle: jax.Array) -> jax.Array:
    return jnp.arctan2(jnp.sin(angle), jnp.cos(angle))


def _yaw(cfg: BridgeConfig, st: BridgeState, t: jax.Array) -> tuple[jax.Array, jax.Array]:
    """EGO ``calculate_yaw``: heading to the look-ahead point, rate-limited, low-passed."""
    dt = cfg.period
    here = bspline.evaluate(st.traj, t)
    ahead = bspline.evaluate(st.traj, jnp.minimum(t + cfg.yaw_lookahead, st.traj.duration))
    d = ahead - here
    far = jnp.linalg.norm(d[:2]) > cfg.yaw_min_distance
    target = jnp.where(far, jnp.arctan2(d[1], d[0]), st.yaw)
    diff = _wrap(target - st.yaw)
    max_step = cfg.yaw_rate_max * dt
    limited = jnp.abs(diff) > max_step
    yaw = jnp.where(limited, st.yaw + jnp.sign(diff) * max_step, target)
    rate = jnp.where(limited, jnp.sign(diff) * cfg.yaw_rate_max, diff / dt)
    # EGO low-passes only within the rate limit (yaw = 0.5 last + 0.5 new); a limited step stands.
    a = cfg.yaw_filter
    yaw = jnp.where(limited, yaw, _wrap(st.yaw + (1.0 - a) * _wrap(yaw - st.yaw)))
    return yaw, a * st.yaw_rate + (1.0 - a) * rate


def bridge_step(
    cfg: BridgeConfig, st: BridgeState, fsm: FsmOutput, position: jax.Array
) -> tuple[BridgeState, Setpoint, jax.Array]:
    """One tick: load a new trajectory if the FSM produced one, emit the setpoint, advance.

    Returns:
        (state, setpoint, report) where report is the FSM's :class:`Report` for this tick.
    """
    loaded = load(cfg, st, fsm.trajectory, position)
    st = jax.tree_util.tree_map(lambda a, b: jnp.where(fsm.new_trajectory, a, b), loaded, st)
    t = st.time
    running = t < st.traj.duration
    pos, vel, acc = bspline.state_at(st.traj, t)
    zero = jnp.zeros_like(vel)
    setpoint_yaw, setpoint_rate = _yaw(cfg, st, t)
    setpoint = Setpoint(
        position=pos,
        velocity=jnp.where(running, vel, zero),
        acceleration=jnp.where(running, acc, zero),
        yaw=setpoint_yaw,
    )
    yaw_rate = jnp.where(running, setpoint_rate, 0.0)
    st = st.replace(time=t + cfg.period, yaw=setpoint_yaw, yaw_rate=yaw_rate)
    return st, setpoint, jnp.asarray(fsm.report, jnp.int32)


__all__ = [
    "BridgeConfig",
    "BridgeState",
    "Report",
    "bridge_init",
    "bridge_step",
    "load",
]
