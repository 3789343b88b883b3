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
thousands of times per plan (the memory, and the ways to update and apply it, are in
:mod:`jaxfly.planner.numerics.lbfgs_memory`). The line search is the weak-Wolfe bisection of Lewis &
Overton (the one LBFGS-Lite ships), which nearly always accepts the first trial.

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

from jaxfly.planner.numerics.lbfgs_memory import (
    PRODUCTS,
    Memory,
    empty_memory,
    inverse_hessian_product,
    push,
    push_and_product,
    used_rows,
)

__all__ = [
    "LbfgsConfig",
    "LbfgsResult",
    "Memory",
    "SolverState",
    "empty_memory",
    "inverse_hessian_product",
    "minimize",
    "push",
    "push_and_product",
    "result",
    "start",
    "trial_step",
    "used_rows",
]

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
        products: How a trial updates the memory and takes ``H g`` (one of
            :data:`jaxfly.planner.numerics.lbfgs_memory.PRODUCTS`): ``"separate"`` products (the
            fastest on a CPU) or ``"fused"`` / ``"fused_reduce"`` passes over the stored pairs
            (fewer reads of them; meant for batches on a GPU). Same results up to rounding.
    """

    memory: int = 16
    max_iterations: int = 200
    g_epsilon: float = 0.01
    max_linesearch: int = 40
    armijo: float = 1e-4
    wolfe: float = 0.9
    products: str = "separate"

    def validate(self) -> LbfgsConfig:
        """Raises ValueError on settings the solver cannot run."""
        if self.memory < 1 or self.max_iterations < 1 or self.max_linesearch < 1:
            raise ValueError(
                "memory, max_iterations and max_linesearch must be >= 1, got"
                f" {self.memory}, {self.max_iterations}, {self.max_linesearch}"
            )
        if self.products not in PRODUCTS:
            raise ValueError(f"products must be one of {PRODUCTS}, got {self.products!r}")
        return self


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
    if cfg.products == "separate":
        mem = push(st.mem, s, y, keep)
        hg = inverse_hessian_product(g_t, mem)
    else:
        reduce = cfg.products == "fused_reduce"
        mem, hg = push_and_product(st.mem, s, y, keep, g_t, (s_dot_y, y_dot_y), reduce)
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
