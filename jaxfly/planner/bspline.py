"""Uniform cubic B-splines, the trajectory representation of EGO-Planner.

A :class:`Spline` holds a fixed-capacity array of control points ``ctrl`` of shape (N, 3), the
number ``n`` of valid ones (the rest are padding, kept equal to the last valid point) and the knot
interval ``dt``. Knots are uniform, ``u_i = (i - 3) dt``; the valid time span is
``[0, (n - 3) dt]`` (EGO's ``UniformBspline`` with ``evaluateDeBoorT``). On ``[k dt, (k+1) dt]`` the
curve depends on ``ctrl[k:k+4]`` only.

Everything here is written for one spline; ``jax.vmap`` batches it.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct
from jax import lax

from jaxfly.planner.numerics import givens, masks

ORDER = 3  # cubic; the first and last ORDER control points pin the boundary states

# Uniform cubic basis: p(u) = [1, u, u^2, u^3] @ _BASIS @ ctrl[k:k+4], u in [0, 1].
_BASIS = (
    np.array(
        [[1.0, 4.0, 1.0, 0.0], [-3.0, 0.0, 3.0, 0.0], [3.0, -6.0, 3.0, 0.0], [-1.0, 3.0, -3.0, 1.0]]
    )
    / 6.0
)


@struct.dataclass
class Spline:
    """A uniform cubic B-spline with padded control points.

    Attributes:
        ctrl: Control points, shape (N, 3); rows ``>= n`` repeat the last valid point.
        n: Number of valid control points (int32 scalar, ``4 <= n <= N``).
        dt: Knot interval [s].
    """

    ctrl: jax.Array
    n: jax.Array
    dt: jax.Array

    @property
    def duration(self) -> jax.Array:
        """Length of the valid time span [s]."""
        return (self.n - ORDER).astype(self.dt.dtype) * self.dt


def make_spline(ctrl: jax.Array, n: jax.Array | int, dt: jax.Array | float) -> Spline:
    """Builds a spline, padding rows ``>= n`` with the last valid control point."""
    ctrl = jnp.asarray(ctrl)
    n = jnp.asarray(n, jnp.int32)
    return Spline(ctrl=pad_after(ctrl, n), n=n, dt=jnp.asarray(dt, ctrl.dtype))


def pad_after(points: jax.Array, n: jax.Array) -> jax.Array:
    """Replaces rows ``>= n`` by row ``n - 1`` (fixed-shape padding)."""
    idx = jnp.minimum(jnp.arange(points.shape[0]), n - 1)
    return points[idx]


def hover_spline(position: jax.Array, capacity: int, dt: float = 1.0) -> Spline:
    """A spline that stays at ``position`` (EGO's emergency stop: identical control points)."""
    ctrl = jnp.broadcast_to(jnp.asarray(position), (capacity, 3))
    return Spline(ctrl=ctrl, n=jnp.asarray(2 * ORDER, jnp.int32), dt=jnp.asarray(dt, ctrl.dtype))


def _locate(spline: Spline, t: jax.Array) -> tuple[jax.Array, jax.Array, jax.Array]:
    """Segment index, local parameter u in [0, 1] and the 4 active control points at time t."""
    dt = spline.dt
    last = (spline.n - ORDER - 1).astype(jnp.int32)
    s = jnp.clip(t / dt, 0.0, (spline.n - ORDER).astype(dt.dtype))
    k = jnp.clip(jnp.floor(s).astype(jnp.int32), 0, last)
    u = s - k.astype(dt.dtype)
    pts = lax.dynamic_slice_in_dim(spline.ctrl, k, ORDER + 1, axis=0)
    return k, u, pts


def evaluate(spline: Spline, t: jax.Array, derivative: int = 0) -> jax.Array:
    """Position (or its ``derivative``-th time derivative, 0..3) at scalar time t.

    Times outside ``[0, duration]`` are clamped to the span, as EGO's de Boor evaluation does.
    """
    _, u, pts = _locate(spline, t)
    one, zero = jnp.ones_like(u), jnp.zeros_like(u)
    powers = {
        0: jnp.stack([one, u, u * u, u * u * u]),
        1: jnp.stack([zero, one, 2.0 * u, 3.0 * u * u]),
        2: jnp.stack([zero, zero, 2.0 * one, 6.0 * u]),
        3: jnp.stack([zero, zero, zero, 6.0 * one]),
    }[derivative]
    # Weights of the four points as sums of scalars, not ``powers @ basis @ pts``: vmapped over
    # times that is a matrix product, which XLA:CPU hands to a library and which then keeps an
    # enclosing loop from compiling whole (see ``jaxfly.xla_cpu``).
    weights = [sum(powers[p] * float(_BASIS[p, j]) for p in range(ORDER + 1)) for j in range(4)]
    return sum(weights[j] * pts[j] for j in range(4)) / spline.dt**derivative


def sample(spline: Spline, times: jax.Array, derivative: int = 0) -> jax.Array:
    """Evaluates at an array of times, shape (T,) -> (T, 3)."""
    return jax.vmap(lambda t: evaluate(spline, t, derivative))(times)


def state_at(spline: Spline, t: jax.Array) -> tuple[jax.Array, jax.Array, jax.Array]:
    """Position, velocity and acceleration at time t."""
    return evaluate(spline, t, 0), evaluate(spline, t, 1), evaluate(spline, t, 2)


def derivative_points(ctrl: jax.Array, dt: jax.Array) -> jax.Array:
    """Control points of the derivative spline: ``(Q_{i+1} - Q_i) / dt`` (one fewer row).

    For the uniform case ``p (P_{i+1} - P_i) / (u_{i+p+1} - u_{i+1})`` reduces to this; the
    derivative spline has the same interval and drops the first and last knot.
    """
    return (ctrl[1:] - ctrl[:-1]) / dt


def velocity_points(ctrl: jax.Array, dt: jax.Array) -> jax.Array:
    """Velocity control points, shape (N-1, 3)."""
    return derivative_points(ctrl, dt)


def acceleration_points(ctrl: jax.Array, dt: jax.Array) -> jax.Array:
    """Acceleration control points ``(Q_{i+2} - 2 Q_{i+1} + Q_i) / dt^2``, shape (N-2, 3)."""
    return derivative_points(derivative_points(ctrl, dt), dt)


def _banded_rows(first: jax.Array, coeffs: jax.Array, cols: int) -> jax.Array:
    """Dense rows with ``coeffs[r]`` at columns ``first[r] .. first[r] + 2`` (no scatter).

    Built by comparison, not ``.at[].set``: a scatter inside a ``lax.cond`` inside a loop keeps
    XLA:CPU from compiling that loop as one function (see ``jaxfly.xla_cpu``).
    """
    offset = jnp.arange(cols)[None, :] - first[:, None]
    return sum(jnp.where(offset == t, coeffs[:, t : t + 1], 0.0) for t in range(3))


def fit_waypoints(
    points: jax.Array,
    k: jax.Array,
    ts: jax.Array,
    start_vel: jax.Array,
    end_vel: jax.Array,
    start_acc: jax.Array,
    end_acc: jax.Array,
) -> jax.Array:
    """Control points whose knot values pass through waypoints (EGO ``parameterizeToBspline``).

    Solves, per axis and in the least-squares sense, the (K+4) x (K+2) system whose rows are
    ``(Q_i + 4 Q_{i+1} + Q_{i+2}) / 6 = P_i`` for the K waypoints, the start and end velocity
    rows ``(Q_2 - Q_0) / (2 ts)`` and the start and end acceleration rows
    ``(Q_0 - 2 Q_1 + Q_2) / ts^2``. Fixed shapes: ``points`` has capacity Kmax rows of which the
    first ``k`` are valid; the result has Kmax + 2 rows, rows ``>= k + 2`` padded.

    Args:
        points: Waypoints, shape (Kmax, 3), sampled every ``ts``.
        k: Number of valid waypoints (>= 2).
        ts: Time between waypoints (the knot interval of the result).
        start_vel: Velocity at the first waypoint.
        end_vel: Velocity at the last waypoint.
        start_acc: Acceleration at the first waypoint.
        end_acc: Acceleration at the last waypoint.

    Returns:
        Control points, shape (Kmax + 2, 3).
    """
    kmax = points.shape[0]
    dtype = points.dtype
    i = jnp.arange(kmax)
    valid = i < k
    sixth = jnp.asarray([1.0, 4.0, 1.0], dtype) / 6.0
    vrow = jnp.array([-1.0, 0.0, 1.0], dtype) / (2.0 * ts)
    arow = jnp.array([1.0, -2.0, 1.0], dtype) / (ts * ts)
    # Rows ordered by first column (start velocity and acceleration, waypoints, end velocity and
    # acceleration) so the system is banded for givens.banded_lstsq; waypoint rows i >= k pin
    # the padding column i + 2 to zero so the system stays full rank.
    # Padding rows are a single 1 at column i + 2, which is also the first nonzero the solver
    # needs for each row.
    pad = jnp.asarray([1.0, 0.0, 0.0], dtype)
    zero = jnp.zeros(2, jnp.int32)
    first = jnp.concatenate([zero, jnp.where(valid, i, i + 2), zero + k - 1])
    coeffs = jnp.concatenate(
        [
            jnp.stack([vrow, arow]),
            jnp.where(valid[:, None], sixth, pad),
            jnp.stack([vrow, arow]),
        ]
    )
    a = _banded_rows(first, coeffs, kmax + 2)
    b = jnp.concatenate(
        [
            jnp.stack([start_vel, start_acc]),
            jnp.where(valid[:, None], points, 0.0),
            jnp.stack([end_vel, end_acc]),
        ]
    )
    ctrl = givens.banded_lstsq(a, b, first)
    return pad_after(ctrl, k + 2)


def check_feasibility(
    spline: Spline, max_vel: float, max_acc: float, tolerance: float
) -> tuple[jax.Array, jax.Array]:
    """EGO ``checkFeasibility``: per-axis velocity/acceleration control points against the limits.

    Returns:
        ``(feasible, ratio)``: feasible if every |v| <= max_vel (1 + tol) + 1e-4 and every
        |a| <= max_acc (1 + tol) + 1e-4; ``ratio = max(V / max_vel, sqrt(A / max_acc))`` where V and
        A are the largest components among the violating control points (-1 when none violate, as
        in the C++), the factor by which to stretch time.
    """
    n = spline.n
    vel = jnp.abs(velocity_points(spline.ctrl, spline.dt))
    acc = jnp.abs(acceleration_points(spline.ctrl, spline.dt))
    vel_bad = (jnp.arange(vel.shape[0]) < n - 1)[:, None] & jnp.any(
        vel > max_vel * (1.0 + tolerance) + 1e-4, axis=1, keepdims=True
    )
    acc_bad = (jnp.arange(acc.shape[0]) < n - 2)[:, None] & jnp.any(
        acc > max_acc * (1.0 + tolerance) + 1e-4, axis=1, keepdims=True
    )
    v_peak = jnp.max(jnp.where(vel_bad, vel, -1.0))
    a_peak = jnp.max(jnp.where(acc_bad, acc, -1.0))
    ratio = jnp.maximum(v_peak / max_vel, jnp.sqrt(jnp.abs(a_peak) / max_acc))
    feasible = ~(jnp.any(vel_bad) | jnp.any(acc_bad))
    return feasible, ratio


def uniform_knots(spline: Spline) -> jax.Array:
    """Knot vector ``u_i = (i - 3) dt`` for i = 0 .. N + 3 (valid entries: i <= n + 3)."""
    cap = spline.ctrl.shape[0]
    return (jnp.arange(cap + ORDER + 1) - ORDER).astype(spline.dt.dtype) * spline.dt


def lengthen_knots(knots: jax.Array, n: jax.Array, ratio: jax.Array) -> jax.Array:
    """EGO ``lengthenTime``: stretch knots 5 .. n-2 linearly by ``ratio``, shift the rest.

    Knots before index 5 keep their values (so the start state is untouched); the span between
    knot 5 and knot ``n - 2`` (the last valid knot index minus 5) grows by ``ratio``; later knots
    shift by the added time.
    """
    num1 = 5
    num2 = n - 2  # = (n + 4) - 1 - 5, the C++ "getKnot().rows() - 1 - 5"
    i = jnp.arange(knots.shape[0])
    span = knots[num2] - knots[num1]
    delta = (ratio - 1.0) * span
    steps = jnp.maximum(num2 - num1, 1).astype(knots.dtype)
    inc = jnp.where(num2 > num1, delta / steps, 0.0)
    grow = jnp.where((i > num1) & (i <= num2), (i - num1).astype(knots.dtype) * inc, 0.0)
    shift = jnp.where(i > num2, delta, 0.0)
    return knots + grow + shift


def evaluate_knots(ctrl: jax.Array, knots: jax.Array, n: jax.Array, t: jax.Array) -> jax.Array:
    """Cubic de Boor evaluation on an arbitrary knot vector (EGO ``evaluateDeBoorT``).

    Args:
        ctrl: Control points (N, 3), ``n`` valid.
        knots: Knots (N + 4,), entries 0 .. n + 3 valid and non-decreasing.
        n: Number of valid control points.
        t: Time measured from knot 3 (the start of the valid span).

    Returns:
        Position, shape (3,).
    """
    p = ORDER
    ub = jnp.clip(t + knots[p], knots[p], knots[n])
    # k: first index >= p with knots[k + 1] >= ub (the C++ linear search), kept <= n - 1.
    idx = jnp.arange(knots.shape[0] - 1)
    ok = (idx >= p) & (knots[1:] >= ub)
    k = jnp.minimum(masks.first_index(ok), n - 1)
    d = [ctrl[k - p + j] for j in range(p + 1)]
    for r in range(1, p + 1):
        for j in range(p, r - 1, -1):
            lo = knots[j + k - p]
            hi = knots[j + 1 + k - r]
            alpha = (ub - lo) / jnp.where(hi > lo, hi - lo, 1.0)
            d[j] = (1.0 - alpha) * d[j - 1] + alpha * d[j]
    return d[p]


def reallocate(
    spline: Spline,
    ratio: jax.Array,
    start_vel: jax.Array,
    end_vel: jax.Array,
    start_acc: jax.Array,
    end_acc: jax.Array,
) -> Spline:
    """EGO ``reparamBspline``: stretch time by ``ratio``, resample uniformly and refit.

    The stretched (non-uniform) curve is sampled at ``n - 2`` uniform times over its new duration
    and refitted with :func:`fit_waypoints` and the original boundary derivatives, giving the same
    number of control points on the new uniform interval ``dt' = T' / (n - 3)``.
    """
    knots = lengthen_knots(uniform_knots(spline), spline.n, ratio)
    return _refit_on_knots(spline, knots, start_vel, end_vel, start_acc, end_acc)


def boundary_points(
    position: jax.Array, velocity: jax.Array, acc: jax.Array, dt: jax.Array
) -> jax.Array:
    """The three control points (3, 3) that give a curve end exactly this state.

    At a uniform cubic spline's start ``p = (Q0 + 4 Q1 + Q2) / 6``, ``v = (Q2 - Q0) / (2 dt)``
    and ``a = (Q0 - 2 Q1 + Q2) / dt^2``; the same holds for the last three points at its end.
    """
    q1 = position - acc * dt * dt / 6.0
    return jnp.stack(
        [q1 - velocity * dt + acc * dt * dt / 2.0, q1, q1 + velocity * dt + acc * dt * dt / 2.0]
    )


def stretch_uniformly(spline: Spline, ratio: jax.Array, start: jax.Array, end: jax.Array) -> Spline:
    """Every knot interval times ``ratio``, the end states re-imposed exactly.

    Unlike :func:`reallocate` (which leaves the first and last five knots alone, so a short
    curve that is all boundary barely slows down), this slows the whole curve: the interior
    control points stay, so velocity drops by ``ratio`` and acceleration by ``ratio**2``; the
    first and last three are solved from the boundary states (rows position, velocity,
    acceleration), so the curve still starts and ends exactly there (no least-squares drift).
    """
    dt = spline.dt * jnp.maximum(ratio, 1.0)
    ctrl = spline.ctrl.at[:ORDER].set(boundary_points(*start, dt))
    ctrl = lax.dynamic_update_slice(ctrl, boundary_points(*end, dt), (spline.n - ORDER, 0))
    return Spline(ctrl=ctrl, n=spline.n, dt=dt)


def _refit_on_knots(
    spline: Spline,
    knots: jax.Array,
    start_vel: jax.Array,
    end_vel: jax.Array,
    start_acc: jax.Array,
    end_acc: jax.Array,
) -> Spline:
    """Samples the curve on ``knots`` at ``n - 2`` uniform times and refits a uniform spline."""
    n = spline.n
    new_duration = knots[n] - knots[ORDER]
    new_dt = new_duration / (n - ORDER).astype(spline.dt.dtype)
    cap = spline.ctrl.shape[0]
    j = jnp.arange(cap - 2)
    times = jnp.minimum(j, n - ORDER).astype(new_dt.dtype) * new_dt
    pts = jax.vmap(lambda t: evaluate_knots(spline.ctrl, knots, n, t))(times)
    ctrl = fit_waypoints(pts, n - 2, new_dt, start_vel, end_vel, start_acc, end_acc)
    return Spline(ctrl=ctrl, n=n, dt=new_dt)
