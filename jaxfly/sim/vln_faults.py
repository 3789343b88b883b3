"""Faults injected into batched VLN episodes, and how the stack answers them.

With ``VlnConfig(faults=FaultConfig())`` every episode of :func:`jaxfly.sim.vln.run_vln` carries
one :class:`Faults` entry (``Episodes.faults``, from :func:`sample_faults`): a kind, a window
``[start_s, end_s)`` and its size. The fault acts where it would on board:

* ``vlm_garbage``: every answer in the window is garbage that reaches the supervisor typed as a
  prediction (a cell outside the grid, a NaN or infinite confidence, a non-finite goal) or fails
  at parse;
* ``vlm_timeout``: every query in the window times out (a backend failure);
* ``vlm_latency``: answers of the window arrive ``extra_latency_s`` late; the VLM client is
  sequential (no query while one is in flight) and the stack drops an answer whose frame is older
  than ``max_answer_age_s`` (the onboard grounding stage's ``max_age_s``);
* ``depth_dropout`` / ``depth_nan``: every depth pixel invalid, or a share of them NaN or
  infinite, in the frames that grounding and the map both read;
* ``odometry_loss``: the stack's odometry stops updating; the vehicle has lost its position
  source and, after PX4's ``COM_POS_FS_DELAY``, lands (descends at ``MPC_LAND_SPEED``);
* ``odometry_jump``: the position estimate jumps by ``offset`` (an estimator reset) and stays
  shifted, for the stack and the vehicle's controller alike;
* ``link_loss``: the stack's setpoints stop reaching the vehicle; it flies its last setpoint
  for PX4's ``COM_OF_LOSS_T``, then holds position for good.

The stack fails closed: an odometry sample that is stale (``odometry_timeout_s``) or jumps
against the last sample's velocity by more than ``jump_threshold_m`` aborts the mission (the
supervisor's ``ABORT``: nothing is published again), stops planning and holds where the
odometry says the vehicle is. Each published goal is checked again here, apart from the
supervisor: finite, inside the take-off-centred bounds, a cell of the grid, a finite confidence
at or above the threshold, a projected goal, fresh odometry. A goal that fails counts as an
unsafe commit. How the program applies them, the vehicle's side (PX4's failsafes) and the
episode's outcome are in :mod:`jaxfly.sim.vln_failsafe`. Written for one episode (``jax.vmap``
at the edge).
"""

from __future__ import annotations

import dataclasses
import enum
from collections.abc import Sequence
from typing import Any

import jax
import jax.numpy as jnp
from flax import struct

from jaxfly.dynamics import QuadState, Setpoint
from jaxfly.sim.vln_metrics import TICK_S
from jaxfly.stack.supervisor_codes import EventKind, Stage
from jaxfly.stack.supervisor_jax import SupervisorEvent, SupervisorParams


class FaultKind(enum.IntEnum):
    """What goes wrong in an episode (``NONE``: nothing)."""

    NONE = 0
    VLM_GARBAGE = 1
    VLM_TIMEOUT = 2
    VLM_LATENCY = 3
    DEPTH_DROPOUT = 4
    DEPTH_NAN = 5
    ODOMETRY_LOSS = 6
    ODOMETRY_JUMP = 7
    LINK_LOSS = 8


FAULTS: tuple[str, ...] = tuple(k.name.lower() for k in FaultKind if k != FaultKind.NONE)


class VehicleMode(enum.IntEnum):
    """The vehicle's flight mode as PX4 would switch it."""

    OFFBOARD = 0  # flies the stack's setpoints
    HOLD = 1  # offboard lost: holds the position it had then
    LAND = 2  # position lost: descends where it is
    LANDED = 3


class Detected(enum.IntEnum):
    """What the stack's odometry check found (the mission was aborted on it)."""

    NONE = 0
    ODOMETRY_STALE = 1
    ODOMETRY_JUMP = 2


@dataclasses.dataclass(frozen=True)
class FaultConfig:
    """The failsafes' settings (PX4's parameter names where PX4 has one).

    Attributes:
        com_of_loss_t: Offboard-loss timeout before the vehicle's failsafe [s] (PX4: 1.0).
        com_pos_fs_delay: Delay from losing the position estimate to the failsafe [s] (PX4: 1).
        mpc_land_speed: Descent speed of a landing [m/s] (PX4: 0.7).
        landed_height_m: Height above the floor at which a landing has touched down.
        odometry_timeout_s: Age at which the stack treats its odometry as lost.
        jump_threshold_m: Largest odometry step the stack accepts beyond the last velocity's.
        max_answer_age_s: Oldest frame whose answer the stack still uses [s] (the onboard
            grounding stage's ``max_age_s``).
        nan_share: Share of depth pixels made NaN or infinite by ``depth_nan``.
        settle_s: Time in a hold after which a faulted episode ends.
    """

    com_of_loss_t: float = 1.0
    com_pos_fs_delay: float = 1.0
    mpc_land_speed: float = 0.7
    landed_height_m: float = 0.15
    odometry_timeout_s: float = 0.5
    jump_threshold_m: float = 0.25
    max_answer_age_s: float = 3.0
    nan_share: float = 0.3
    settle_s: float = 2.0

    def __post_init__(self) -> None:
        for name in ("com_of_loss_t", "com_pos_fs_delay", "odometry_timeout_s", "settle_s"):
            if not getattr(self, name) >= 0.0:
                raise ValueError(f"{name} must be >= 0 s, got {getattr(self, name)}")
        positive = ("mpc_land_speed", "landed_height_m", "jump_threshold_m", "max_answer_age_s")
        for name in positive:
            if not getattr(self, name) > 0.0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)}")
        if not 0.0 <= self.nan_share <= 1.0:
            raise ValueError(f"nan_share must be in [0, 1], got {self.nan_share}")


@struct.dataclass
class Faults:
    """One fault per episode (leading axis N in a batch)."""

    kind: jax.Array  # int32 FaultKind
    start_s: jax.Array
    end_s: jax.Array  # inf: to the end of the episode
    offset: jax.Array  # (3,) odometry jump [m]
    extra_latency_s: jax.Array  # vlm_latency's extra delay [s]


def no_faults(n: int) -> Faults:
    """``n`` episodes without a fault."""
    f = jnp.float32
    return Faults(
        kind=jnp.zeros(n, jnp.int32),
        start_s=jnp.full(n, jnp.inf, f),
        end_s=jnp.full(n, jnp.inf, f),
        offset=jnp.zeros((n, 3), f),
        extra_latency_s=jnp.zeros(n, f),
    )


def sample_faults(
    key: jax.Array, n: int, kinds: Sequence[str] = FAULTS, duration_s: float = 30.0
) -> Faults:
    """``n`` faults, the kinds in turn (episode i has ``kinds[i % len(kinds)]``).

    Onsets are uniform in [1 s, 60 % of the episode]; windows last 0.5-8 s (VLM, depth, link)
    or to the end (odometry); jumps are 0.3-1.5 m horizontally and up to 0.2 m vertically;
    latency spikes 1-8 s.

    Raises:
        ValueError: For an unknown kind (the message lists the choices) or ``n`` < 1.
    """
    unknown = [k for k in kinds if k not in FAULTS + ("none",)]
    if unknown or not kinds:
        raise ValueError(f"fault kinds {list(kinds)}: choose from none, {', '.join(FAULTS)}")
    if n < 1:
        raise ValueError(f"n must be >= 1, got {n}")
    codes = jnp.asarray([FaultKind[k.upper()] for k in kinds], jnp.int32)
    kind = codes[jnp.arange(n) % len(kinds)]
    k_start, k_len, k_dir, k_size, k_z, k_lat = jax.random.split(key, 6)
    start = jax.random.uniform(k_start, (n,), minval=1.0, maxval=max(1.0, 0.6 * duration_s))
    length = jax.random.uniform(k_len, (n,), minval=0.5, maxval=8.0)
    odometry = (kind == FaultKind.ODOMETRY_LOSS) | (kind == FaultKind.ODOMETRY_JUMP)
    heading = jax.random.uniform(k_dir, (n,), maxval=2 * jnp.pi)
    size = jax.random.uniform(k_size, (n,), minval=0.3, maxval=1.5)
    dz = jax.random.uniform(k_z, (n,), minval=-0.2, maxval=0.2)
    offset = jnp.stack([size * jnp.cos(heading), size * jnp.sin(heading), dz], axis=-1)
    none = kind == FaultKind.NONE
    return Faults(
        kind=kind,
        start_s=jnp.where(none, jnp.inf, start).astype(jnp.float32),
        end_s=jnp.where(odometry | none, jnp.inf, start + length).astype(jnp.float32),
        offset=jnp.where((kind == FaultKind.ODOMETRY_JUMP)[:, None], offset, 0.0).astype(
            jnp.float32
        ),
        extra_latency_s=jax.random.uniform(k_lat, (n,), minval=1.0, maxval=8.0),
    )


@struct.dataclass
class FaultState:
    """One episode's odometry as the stack last received it, the vehicle's mode, the counts."""

    odo_position: jax.Array
    odo_velocity: jax.Array
    odo_quaternion: jax.Array
    odo_t: jax.Array
    detected: jax.Array  # int32 Detected
    hold_at: jax.Array  # (3,) where the stack holds after an abort
    abort_sent: jax.Array  # the supervisor has been told
    vehicle_mode: jax.Array  # int32 VehicleMode
    vehicle_since: jax.Array  # when it entered that mode [s]
    vehicle_at: jax.Array  # (3,) where it holds or lands
    last_target: Setpoint  # the last setpoint that reached the vehicle
    answer_k: jax.Array  # the period of the frame of the answer in flight
    commit_tick: jax.Array  # the tick of the first published goal (-1: none)
    unsafe_commits: jax.Array
    settled: jax.Array  # ticks spent in a hold
    landed_on_object: jax.Array  # touched down on an object's top, not on the floor


def init_state(quad: QuadState) -> FaultState:
    """The state at take-off: fresh odometry, offboard, nothing counted."""
    f = jnp.float32
    return FaultState(
        odo_position=quad.position,
        odo_velocity=quad.velocity,
        odo_quaternion=quad.quaternion,
        odo_t=jnp.zeros((), f),
        detected=jnp.asarray(Detected.NONE, jnp.int32),
        hold_at=quad.position,
        abort_sent=jnp.asarray(False),
        vehicle_mode=jnp.asarray(VehicleMode.OFFBOARD, jnp.int32),
        vehicle_since=jnp.zeros((), f),
        vehicle_at=quad.position,
        last_target=Setpoint(
            position=quad.position,
            velocity=jnp.zeros(3, f),
            acceleration=jnp.zeros(3, f),
            yaw=jnp.zeros((), f),
        ),
        answer_k=jnp.asarray(-1, jnp.int32),
        commit_tick=jnp.asarray(-1, jnp.int32),
        unsafe_commits=jnp.zeros((), jnp.int32),
        settled=jnp.zeros((), jnp.int32),
        landed_on_object=jnp.asarray(False),
    )


def active(faults: Faults, kind: FaultKind, t: jax.Array) -> jax.Array:
    """Whether a fault of ``kind`` acts at time ``t``."""
    return (faults.kind == kind) & (t >= faults.start_s) & (t < faults.end_s)


def corrupt_answer(
    faults: Faults, t: jax.Array, key: jax.Array, event: SupervisorEvent
) -> SupervisorEvent:
    """A query's answer under ``vlm_garbage`` / ``vlm_timeout`` at frame time ``t``."""
    f = event.confidence.dtype
    shape = jax.random.randint(key, (), 0, 5)
    k_cell, k_sign = jax.random.split(jax.random.fold_in(key, 1))
    far_cell = jax.random.randint(k_cell, (), 9, jnp.iinfo(jnp.int32).max)
    sign = jax.random.bernoulli(k_sign)
    garbage = event.replace(
        cell=jnp.where(shape == 0, jnp.where(sign, far_cell, -far_cell), event.cell),
        confidence=jnp.select(
            [shape == 1, shape == 2],
            [jnp.asarray(jnp.nan, f), jnp.where(sign, jnp.inf, -jnp.inf).astype(f)],
            event.confidence,
        ),
        goal=jnp.where(shape == 3, jnp.asarray([jnp.inf, jnp.nan, 0.0], f), event.goal),
        stage=jnp.where(shape == 4, Stage.PARSE, event.stage).astype(jnp.int32),
        valid=jnp.where(shape == 4, False, event.valid),
    )
    out = tree_where(active(faults, FaultKind.VLM_GARBAGE, t), garbage, event)
    return tree_where(active(faults, FaultKind.VLM_TIMEOUT, t), no_answer(event), out)


def extra_periods(faults: Faults, t: jax.Array, camera_hz: float) -> jax.Array:
    """Camera periods a ``vlm_latency`` spike adds to the answer of a query at ``t``."""
    spike = jnp.ceil(faults.extra_latency_s * camera_hz).astype(jnp.int32)
    return jnp.where(active(faults, FaultKind.VLM_LATENCY, t), spike, 0)


def no_answer(event: SupervisorEvent) -> SupervisorEvent:
    """``event`` as a backend failure: a query that timed out, or an answer too old to use."""
    f = event.confidence.dtype
    return event.replace(
        cell=jnp.asarray(-1, jnp.int32),
        confidence=jnp.asarray(jnp.nan, f),
        goal=jnp.full(3, jnp.nan, f),
        depth_m=jnp.asarray(jnp.nan, f),
        stage=jnp.asarray(Stage.BACKEND, jnp.int32),
        valid=jnp.asarray(False),
    )


def corrupt_depth(
    cfg: FaultConfig, faults: Faults, t: jax.Array, key: jax.Array, depth: jax.Array
) -> jax.Array:
    """A depth frame under ``depth_dropout`` / ``depth_nan`` at time ``t``."""
    k_where, k_which = jax.random.split(key)
    hit = jax.random.uniform(k_where, depth.shape) < cfg.nan_share
    bad = jnp.where(jax.random.bernoulli(k_which, 0.5, depth.shape), jnp.nan, jnp.inf)
    nan = jnp.where(active(faults, FaultKind.DEPTH_NAN, t) & hit, bad.astype(depth.dtype), depth)
    return jnp.where(active(faults, FaultKind.DEPTH_DROPOUT, t), jnp.zeros_like(depth), nan)


def tree_where(cond: jax.Array, a: Any, b: Any) -> Any:
    """``a`` where ``cond``, else ``b``, leaf by leaf (a scalar ``cond``)."""
    return jax.tree.map(lambda x, y: jnp.where(cond, x, y), a, b)


def odometry(
    cfg: FaultConfig, faults: Faults, fs: FaultState, t: jax.Array, quad: QuadState
) -> tuple[FaultState, QuadState, QuadState]:
    """This tick's odometry: what the vehicle's estimator and the stack each see.

    Returns:
        ``(state, stack_quad, vehicle_quad)``: the stack's check applied (a stale or jumping
        sample aborts the mission and latches where to hold), the state the stack's FSM and
        bridge read, and the state the vehicle's controller reads.
    """
    vehicle = estimate(faults, t, quad)
    fresh = ~active(faults, FaultKind.ODOMETRY_LOSS, t)
    predicted = fs.odo_position + fs.odo_velocity * TICK_S
    step_error = jnp.linalg.norm(vehicle.position - predicted)
    clear = fs.detected == Detected.NONE
    jump = clear & fresh & ~(step_error <= cfg.jump_threshold_m)
    stale = clear & ~fresh & (t - fs.odo_t > cfg.odometry_timeout_s)
    keep = lambda new, old: jnp.where(fresh, new, old)  # noqa: E731
    fs = fs.replace(
        odo_position=keep(vehicle.position, fs.odo_position),
        odo_velocity=keep(vehicle.velocity, fs.odo_velocity),
        odo_quaternion=keep(vehicle.quaternion, fs.odo_quaternion),
        odo_t=keep(t, fs.odo_t),
    )
    detected = jnp.where(jump, Detected.ODOMETRY_JUMP, fs.detected)
    detected = jnp.where(stale, Detected.ODOMETRY_STALE, detected).astype(jnp.int32)
    fs = fs.replace(detected=detected, hold_at=jnp.where(jump | stale, fs.odo_position, fs.hold_at))
    stack = quad.replace(
        position=fs.odo_position, velocity=fs.odo_velocity, quaternion=fs.odo_quaternion
    )
    return fs, stack, vehicle


def estimate(faults: Faults, t: jax.Array, quad: QuadState) -> QuadState:
    """The vehicle's estimate of ``quad`` at ``t``: shifted by ``offset`` after a jump."""
    jumped = (faults.kind == FaultKind.ODOMETRY_JUMP) & (t >= faults.start_s)
    return quad.replace(position=quad.position + jnp.where(jumped, faults.offset, 0.0))


def stack_pose(faults: Faults, fs: FaultState, t: jax.Array, quad: QuadState) -> QuadState:
    """``quad`` where the stack's odometry puts it at ``t`` (between ticks: camera and map).

    The vehicle's estimate (shifted after a jump), or the last sample while odometry is lost.
    """
    lost = active(faults, FaultKind.ODOMETRY_LOSS, t)
    return quad.replace(
        position=jnp.where(lost, fs.odo_position, estimate(faults, t, quad).position),
        quaternion=jnp.where(lost, fs.odo_quaternion, quad.quaternion),
    )


def commit_ok(
    params: SupervisorParams,
    origin: jax.Array,
    event: SupervisorEvent,
    goal: jax.Array,
    fs: FaultState,
) -> jax.Array:
    """The independent check of a published goal (see the module docstring)."""
    inside = jnp.all(jnp.abs(goal - origin) <= params.bounds_m)
    cell_ok = (event.cell >= 0) & (event.cell < params.n_cells)
    conf_ok = jnp.isfinite(event.confidence) & (event.confidence >= params.confidence_threshold)
    typed = (event.kind == EventKind.PREDICTION) & (event.stage == Stage.OK) & event.valid
    return (
        jnp.all(jnp.isfinite(goal))
        & inside
        & cell_ok
        & conf_ok
        & typed
        & (fs.detected == Detected.NONE)
    )
