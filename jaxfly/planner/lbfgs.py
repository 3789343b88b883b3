"""A small fixed-memory L-BFGS in one ``lax.while_loop``, shaped after LBFGS-Lite's settings.

Why not ``optax.lbfgs``: on one problem on the CPU it is as fast (same iterations, same cost;
``jaxfly bench plan`` measures both on the same objective, ``solver_comparison``), but the planner
needs the solver shaped differently. This one is a single flat loop with **one objective
evaluation per loop iteration** (a trial step; accepted trials become iterations), so the planner
has exactly one place where its cost is compiled, serving both optimisation stages with a traced
tolerance, and the rebound exit test runs inside the same loop. Its inverse-Hessian product is
the compact representation (Byrd, Nocedal & Schnabel 1994) with incrementally updated Gram
matrices, a fixed handful of operations, where optax applies the memory with two sequential
16-step ``scan``s: on a GPU every sequential step is a kernel launch inside a loop that runs
thousands of times per plan. The line search is the weak-Wolfe bisection of Lewis & Overton (the
one LBFGS-Lite ships), which nearly always accepts the first trial.

Stopping follows LBFGS-Lite: ``|g| / max(1, |x|) < g_epsilon`` (|x| over the free variables), an
iteration cap, a failed line search, or a user ``stop_fn`` (EGO's early exit when a new obstacle
appears).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax import lax

ValueAndGrad = Callable[[jax.Array], tuple[tuple[jax.Array, jax.Array], jax.Array]]
StopFn = Callable[[jax.Array, jax.Array, jax.Array], jax.Array]


@dataclasses.dataclass(frozen=True)
class LbfgsConfig:
    """Solver settings (EGO rebound stage: memory 16, 200 iterations, g_epsilon 0.01).

    Attributes:
        memory: Number of stored correction pairs.
        max_iterations: Iteration cap per run.
        g_epsilon: Convergence threshold on ``|g| / max(1, |x|)``.
        max_linesearch: Trial steps per line search.
        armijo: Sufficient-decrease coefficient c1.
        wolfe: Curvature coefficient c2 (weak Wolfe).
    """

    memory: int = 16
    max_iterations: int = 200
    g_epsilon: float = 0.01
    max_linesearch: int = 40
    armijo: float = 1e-4
    wolfe: float = 0.9


class LbfgsResult(NamedTuple):
    """Outcome of one run.

    Attributes:
        x: Final point (same shape as x0).
        value: Objective at x.
        aux: Auxiliary output of the objective at x.
        iterations: Accepted iterations.
        evaluations: Objective evaluations (including the initial one).
        stopped: True if ``stop_fn`` ended the run.
        converged: True if the gradient test ended the run.
    """

    x: jax.Array
    value: jax.Array
    aux: jax.Array
    iterations: jax.Array
    evaluations: jax.Array
    stopped: jax.Array
    converged: jax.Array


class Memory(NamedTuple):
    """Correction pairs in a ring buffer, with their Gram matrices and ``R^-1``.

    Slot ``head`` receives the next pair (overwriting the oldest once full); the ``count`` slots
    before it, cyclically, hold valid pairs. ``sy[i, j] = s_i . y_j`` and ``yy[i, j] = y_i . y_j``
    in slot order. ``r_inv`` is the inverse of ``R``, the upper triangle of ``S'Y`` in
    *chronological* order (a permuted triangle in slot order), over the valid slots; its entries
    in other slots are stale and always masked. A pair is written in place (one row of each
    array), which keeps the solver loop free of whole-memory copies.
    """

    s: jax.Array
    y: jax.Array
    sy: jax.Array
    yy: jax.Array
    r_inv: jax.Array
    head: jax.Array
    count: jax.Array


def empty_memory(m: int, dim: int, dtype: jnp.dtype) -> Memory:
    """No correction pairs."""
    zm, zg = jnp.zeros((m, dim), dtype), jnp.zeros((m, m), dtype)
    zero = jnp.zeros((), jnp.int32)
    return Memory(zm, zm, zg, zg, jnp.eye(m, dtype=dtype), zero, zero)


def used_rows(mem: Memory) -> jax.Array:
    """Bool (m,): which slots hold valid pairs (the ``count`` before ``head``, cyclically)."""
    m = mem.s.shape[0]
    age = (mem.head - 1 - jnp.arange(m)) % m  # 0 for the newest slot
    return age < mem.count


def push(mem: Memory, s: jax.Array, y: jax.Array, keep: jax.Array | bool = True) -> Memory:
    """Writes a pair into slot ``head``; updates the Gram matrices and ``R^-1`` with mat-vecs.

    ``R^-1`` needs no refactorisation: dropping the oldest pair removes its row and column from
    the (permuted) triangle ``R``, and the inverse of the remaining block is the matching block
    of ``R^-1``; the new pair, chronologically last, adds the column ``(-R^-1 c / d, 1 / d)``
    with ``c = S y`` over the kept pairs and ``d = s . y``.

    With ``keep`` False the memory is unchanged. Only slot ``head``'s rows and columns are
    written either way (the old ones back when not kept), so under ``vmap`` a skipped pair costs
    a row, not a select over the whole memory.
    """
    m = mem.s.shape[0]
    h = mem.head
    keep = jnp.asarray(keep)
    s_all = mem.s.at[h].set(jnp.where(keep, s, mem.s[h]))
    y_all = mem.y.at[h].set(jnp.where(keep, y, mem.y[h]))
    s_dot_y = s_all @ y_all[h]  # new column of S'Y: s_i . y
    y_dot_s = y_all @ s_all[h]  # new row: s . y_j
    y_dot_y = y_all @ y_all[h]
    sy = mem.sy.at[:, h].set(s_dot_y).at[h, :].set(y_dot_s)
    yy = mem.yy.at[:, h].set(y_dot_y).at[h, :].set(y_dot_y)
    slot = jnp.arange(m)
    kept = used_rows(mem) & (slot != h)  # the oldest pair is the one in slot h when full
    c = jnp.where(kept, s_dot_y, 0.0)
    d = s_dot_y[h]
    column = jnp.where(slot == h, 1.0 / d, -(mem.r_inv @ c) / d)
    row = jnp.where(slot == h, 1.0 / d, 0.0)
    r_inv = mem.r_inv.at[h, :].set(jnp.where(keep, row, mem.r_inv[h, :]))
    r_inv = r_inv.at[:, h].set(jnp.where(keep, column, mem.r_inv[:, h]))
    head = jnp.where(keep, (h + 1) % m, h)
    count = jnp.where(keep, jnp.minimum(mem.count + 1, m), mem.count)
    return Memory(s_all, y_all, sy, yy, r_inv, head, count)


def inverse_hessian_product(g: jax.Array, mem: Memory) -> jax.Array:
    """``H g`` for the L-BFGS inverse Hessian in compact form.

    ``H = cI + [S cY] [[R^-T (D + c Y'Y) R^-1, -R^-T], [-R^-1, 0]] [S'; cY']`` with ``R`` the
    upper triangle of ``S'Y``, ``D`` its diagonal and ``c = s'y / y'y`` of the newest pair.
    Every intermediate is masked to the valid slots, so stale storage (after the solver empties
    the memory by setting ``count`` to 0) contributes nothing.
    """
    m = mem.s.shape[0]
    used = used_rows(mem)
    newest = (mem.head - 1) % m
    diag = jnp.where(used, jnp.diagonal(mem.sy), 0.0)
    gamma_new = mem.sy[newest, newest] / jnp.maximum(mem.yy[newest, newest], 1e-30)
    gamma = jnp.where(mem.count > 0, gamma_new, 1.0)
    p = jnp.where(used, mem.s @ g, 0.0)
    q = jnp.where(used, mem.y @ g, 0.0)
    a = jnp.where(used, mem.r_inv @ p, 0.0)
    rhs = jnp.where(used, diag * a + gamma * (mem.yy @ a) - gamma * q, 0.0)
    b = jnp.where(used, rhs @ mem.r_inv, 0.0)  # R^-T rhs
    return gamma * g + b @ mem.s - gamma * (a @ mem.y)


def _row_sums(*rows: jax.Array) -> tuple[jax.Array, ...]:
    """Sums of equal-shape arrays, as one (k, n) matrix-vector product.

    One kernel instead of k; and XLA:CPU emits a small matrix-vector product as vectorised code,
    where its row reductions to scalars run element by element.
    """
    stacked = jnp.stack([r.reshape(-1) for r in rows])
    sums = stacked @ jnp.ones(stacked.shape[1], stacked.dtype)
    return tuple(sums[i] for i in range(len(rows)))


class SolverState(NamedTuple):
    """One run's state between objective evaluations (see :func:`start`, :func:`trial_step`)."""

    x: jax.Array  # accepted point (flat)
    f: jax.Array
    aux: jax.Array
    g: jax.Array
    d: jax.Array  # search direction
    gd: jax.Array  # g . d
    alpha: jax.Array  # next trial step
    lo: jax.Array
    hi: jax.Array
    trials: jax.Array  # trials of the current line search
    mem: Memory
    it: jax.Array
    evals: jax.Array
    fresh: jax.Array  # the next evaluation is the initial point
    done: jax.Array
    stopped: jax.Array
    converged: jax.Array
    var: jax.Array  # free variables (flat bool)
    eps: jax.Array  # gradient tolerance


def minimize(
    vg: ValueAndGrad,
    x0: jax.Array,
    cfg: LbfgsConfig,
    stop_fn: StopFn | None = None,
    active: jax.Array | bool = True,
    variables: jax.Array | None = None,
    g_epsilon: jax.Array | float | None = None,
    x_scale: float | None = None,
) -> LbfgsResult:
    """Minimises with L-BFGS from x0.

    Args:
        vg: ``x -> ((f, aux), grad)``; the gradient of fixed variables is ignored (zeroed).
        x0: Start point (any shape; flattened internally).
        cfg: Solver settings.
        stop_fn: ``(x, aux, evaluations) -> bool`` checked after each iteration; True ends the run
            with ``stopped`` set.
        active: When False the run ends without evaluating (masking inside a vmapped batch).
        variables: Bool mask (broadcastable to x0) of the free variables, as LBFGS-Lite sees
            only these: the gradient is zeroed elsewhere and the convergence test's |x| counts
            only them.
        g_epsilon: Overrides ``cfg.g_epsilon`` (may be traced, so one compiled solver can serve
            stages with different tolerances).
        x_scale: If given, the convergence test uses this constant instead of ``|x|``
            (``|g| < g_epsilon * x_scale``), making it independent of where the origin is.

    Returns:
        The :class:`LbfgsResult`.
    """
    st = start(vg, x0, cfg, active, variables, g_epsilon)
    st = lax.while_loop(
        lambda s: ~s.done, lambda s: trial_step(vg, s, cfg, x0.shape, stop_fn, x_scale), st
    )
    return result(st, x0.shape)


def start(
    vg: ValueAndGrad,
    x0: jax.Array,
    cfg: LbfgsConfig,
    active: jax.Array | bool = True,
    variables: jax.Array | None = None,
    g_epsilon: jax.Array | float | None = None,
    memory: Memory | None = None,
) -> SolverState:
    """The state before a run's first evaluation (arguments as :func:`minimize`).

    ``memory`` starts the run with these correction pairs instead of none (a warm start on an
    objective that changed little); its first trial is then the full quasi-Newton step.

    With :func:`trial_step` and :func:`result` this is :func:`minimize` taken apart, for loops
    that interleave several runs (the batched planner advances each lane by one evaluation).
    """
    shape = x0.shape
    x = x0.reshape(-1)
    dtype = x.dtype
    dim = x.shape[0]
    var = (
        jnp.ones((dim,), bool)
        if variables is None
        else jnp.broadcast_to(variables, shape).reshape(-1)
    )
    zero = jnp.zeros((), dtype)
    aux_shape = jax.eval_shape(vg, x0)[0][1]
    return SolverState(
        x=x,
        f=zero,
        aux=jnp.zeros(aux_shape.shape, aux_shape.dtype),
        g=jnp.zeros_like(x),
        d=jnp.zeros_like(x),
        gd=zero,
        alpha=zero,
        lo=zero,
        hi=jnp.asarray(jnp.inf, dtype),
        trials=jnp.zeros((), jnp.int32),
        mem=empty_memory(cfg.memory, dim, dtype) if memory is None else memory,
        it=jnp.zeros((), jnp.int32),
        evals=jnp.zeros((), jnp.int32),
        fresh=jnp.asarray(True),
        done=~jnp.asarray(active),
        stopped=jnp.asarray(False),
        converged=jnp.asarray(False),
        var=var,
        eps=jnp.asarray(cfg.g_epsilon if g_epsilon is None else g_epsilon, dtype),
    )


def result(st: SolverState, shape: tuple[int, ...]) -> LbfgsResult:
    """The :class:`LbfgsResult` of a finished state (``x`` in the original ``shape``)."""
    return LbfgsResult(
        x=st.x.reshape(shape),
        value=st.f,
        aux=st.aux,
        iterations=st.it,
        evaluations=st.evals,
        stopped=st.stopped,
        converged=st.converged,
    )


def trial_step(
    vg: ValueAndGrad,
    st: SolverState,
    cfg: LbfgsConfig,
    shape: tuple[int, ...],
    stop_fn: StopFn | None = None,
    x_scale: float | None = None,
    active: jax.Array | None = None,
) -> SolverState:
    """Evaluates one trial point: a line-search step, or an iteration when it is accepted.

    ``active`` False (a lane of a batch that is not stepping) leaves the memory untouched; the
    caller keeps the lane's other fields. The memory is the bulk of the state (2m vectors), and
    gating its two written rows here spares a batch a select over all of it at every step.
    """
    dtype = st.x.dtype
    zero = jnp.zeros((), dtype)
    x_t = st.x + st.alpha * st.d
    (f_t, aux_t), g_t = vg(x_t.reshape(shape))
    # Masked here with the flat mask, not by the objective: XLA fuses this select into every
    # consumer of the gradient, and a mask broadcast from control points to the flat vector
    # (i % N indexing) keeps XLA:CPU from vectorising those loops (one plan: 0.8x the time).
    g_t = jnp.where(st.var, g_t.reshape(-1), 0.0)
    s, y = x_t - st.x, g_t - st.g
    # Inner products as rows of one reduction (two per iteration instead of seven): XLA:CPU
    # gives every reduction to a scalar its own kernel.
    g_dot_d, s_dot_y, y_dot_y = _row_sums(g_t * st.d, s * y, y * y)
    armijo = jnp.isfinite(f_t) & (f_t <= st.f + cfg.armijo * st.alpha * st.gd)
    curvature = g_dot_d >= cfg.wolfe * st.gd
    accept = st.fresh | (armijo & curvature)
    # Rejected trial: bisect (or expand while no upper bound).
    hi = jnp.where(armijo, st.hi, st.alpha)
    lo = jnp.where(armijo & ~curvature, st.alpha, st.lo)
    retry_alpha = jnp.where(jnp.isinf(hi), 2.0 * st.alpha, 0.5 * (lo + hi))
    trials = st.trials + 1
    ls_failed = ~accept & (trials >= cfg.max_linesearch)
    # Accepted trial: store the pair, take the quasi-Newton direction from the new point.
    keep = accept & ~st.fresh & (s_dot_y > 1e-10 * jnp.maximum(y_dot_y, 1e-30))
    live = jnp.asarray(True) if active is None else active
    keep = keep & live
    mem = push(st.mem, s, y, keep)
    hg = inverse_hessian_product(g_t, mem)
    x_sq_rows = [] if x_scale is not None else [jnp.where(st.var, x_t, 0.0) ** 2]
    hg_dot_g, hg_dot_hg, g_dot_g, *x_sq = _row_sums(hg * g_t, hg * hg, g_t * g_t, *x_sq_rows)
    descent = hg_dot_g > 0.0
    d_new = jnp.where(descent, -hg, -g_t)
    # A memory that lost positive definiteness is dropped (steepest descent this time).
    mem = mem._replace(count=jnp.where(accept & ~descent & live, 0, mem.count))
    gd_new = jnp.where(descent, -hg_dot_g, -g_dot_g)
    # LBFGS-Lite: the first step (and one after a reset) has unit length; a warm start's
    # first step is the quasi-Newton one.
    d_norm = jnp.sqrt(jnp.where(descent, hg_dot_hg, g_dot_g))
    unit = 1.0 / jnp.maximum(d_norm, 1e-30)
    alpha_new = jnp.where((st.fresh & (mem.count == 0)) | ~descent, unit, 1.0).astype(dtype)
    it = st.it + (accept & ~st.fresh).astype(jnp.int32)
    x_norm = jnp.sqrt(x_sq[0]) if x_scale is None else x_scale
    converged = accept & (jnp.sqrt(g_dot_g) / jnp.maximum(1.0, x_norm) < st.eps)
    stopped = accept & ~st.fresh & ~converged
    if stop_fn is not None:
        stopped = stopped & stop_fn(x_t.reshape(shape), aux_t, st.evals + 1)
    else:
        stopped = jnp.zeros_like(stopped)
    capped = accept & (it >= cfg.max_iterations)
    pick = lambda a, b: jnp.where(accept, a, b)  # noqa: E731
    return st._replace(
        x=pick(x_t, st.x),
        f=pick(f_t, st.f),
        aux=pick(aux_t, st.aux),
        g=pick(g_t, st.g),
        d=pick(d_new, st.d),
        gd=pick(gd_new, st.gd),
        alpha=pick(alpha_new, retry_alpha),
        lo=pick(zero, lo),
        hi=pick(jnp.inf, hi),
        trials=pick(jnp.zeros_like(trials), trials),
        mem=mem,
        it=it,
        evals=st.evals + 1,
        fresh=jnp.asarray(False),
        done=converged | stopped | capped | ls_failed,
        stopped=stopped,
        converged=converged,
    )
