"""Process-level XLA:CPU settings for latency-bound work (one plan, one policy step at a time).

XLA:CPU runs a compiled program as a sequence of *thunks*, one per fused kernel, with a
dispatch cost each; a ``while_loop`` whose body is a few dozen tiny kernels (an L-BFGS
iteration on 32 control points) pays that cost every iteration. XLA can instead compile a
small loop, kernels and all, into one function ("small while-loop hoisting"), but only for
loops that touch fewer bytes than a threshold (1 KiB by default) and contain no library call.
Raising the threshold to a few MiB covers one planning problem (its occupancy grid included)
and none of the batched workloads, which stay on the parallel thunk runtime.

"Library call" includes more than it says: LAPACK (``jnp.linalg.qr``, ``solve_triangular``), a
sort (``argsort``), and any matrix product XLA hands to XNNPACK/YNNPACK, which a vmapped
``vector @ matrix`` becomes, as can a broadcast multiply followed by a sum. One of them anywhere
in a loop keeps that loop and every loop around it on the thunk runtime, so the planner avoids
them (``planner/numerics/givens.py`` for its least squares, Horner and explicit weighted sums
for curve evaluation); ``tests/test_xla_cpu.py`` checks that every loop of one plan compiles whole.
Code between loops still runs as thunks; :func:`as_one_loop` puts a whole program (the
planner's ``plan``) inside one loop trip so that it, too, is compiled whole.

The setting is read when JAX starts its CPU backend, so it must be applied before the first
computation: the CLI's latency-bound commands (``jaxfly onboard``, ``jaxfly bench plan``,
``jaxfly bench onboard``) call :func:`hoist_small_loops` first. ``JAXFLY_SMALL_LOOPS=0``
turns it off.

:func:`synchronous_dispatch` is the second setting for a fixed-rate loop: with JAX's default
asynchronous CPU dispatch a call hands the work to a worker thread and the result comes back
through it, and after the loop has slept between ticks those threads have to be woken first
(measured here: policy step p50 590 us after a 2 ms pause, 285 us with synchronous dispatch,
82 us back to back).
"""

from __future__ import annotations

import functools
import os
from collections.abc import Callable, MutableMapping
from typing import Any

import jax
import jax.numpy as jnp
from jax import lax
from jax._src import xla_bridge

SMALL_LOOP_OPTION = "xla_cpu_small_while_loop_byte_threshold"
DEFAULT_THRESHOLD_BYTES = 8 << 20  # one plan touches ~1 MiB; a batch of 16 plans already more
_EXTRA = "--xla_backend_extra_options="


def _backends_started() -> bool:
    # XLA reads its flags when a backend starts, not when JAX is imported.
    return bool(xla_bridge.backends_are_initialized())


def small_loop_flags(flags: str, threshold_bytes: int) -> str:
    """``flags`` (an ``XLA_FLAGS`` value) with the hoisting threshold set, other options kept."""
    parts = flags.split()
    option = f"{SMALL_LOOP_OPTION}={threshold_bytes}"
    for i, part in enumerate(parts):
        if part.startswith(_EXTRA):
            kept = [
                kv
                for kv in part[len(_EXTRA) :].split(",")
                if kv and not kv.startswith(SMALL_LOOP_OPTION + "=")
            ]
            parts[i] = _EXTRA + ",".join([*kept, option])
            return " ".join(parts)
    return " ".join([*parts, _EXTRA + option])


def hoist_small_loops(
    threshold_bytes: int = DEFAULT_THRESHOLD_BYTES,
    environ: MutableMapping[str, str] | None = None,
) -> bool:
    """Sets the small-loop threshold in ``XLA_FLAGS`` unless turned off or too late.

    Args:
        threshold_bytes: Loops touching fewer bytes become one compiled function.
        environ: The environment to edit (``os.environ`` by default).

    Returns:
        True if the setting is (now) in ``XLA_FLAGS`` and JAX has not started its backends yet.

    Raises:
        ValueError: If ``threshold_bytes`` is negative.
    """
    if threshold_bytes < 0:
        raise ValueError(f"threshold_bytes must be >= 0, got {threshold_bytes}")
    env = os.environ if environ is None else environ
    if env.get("JAXFLY_SMALL_LOOPS", "1") == "0":
        return False
    env["XLA_FLAGS"] = small_loop_flags(env.get("XLA_FLAGS", ""), threshold_bytes)
    return environ is not None or not _backends_started()


def synchronous_dispatch() -> bool:
    """Runs CPU computations in the calling thread (``jax_cpu_enable_async_dispatch`` off).

    Returns:
        True if applied before JAX created its CPU client (otherwise it has no effect).
    """
    if os.environ.get("JAXFLY_SYNC_DISPATCH", "1") == "0":
        return False
    started = _backends_started()
    jax.config.update("jax_cpu_enable_async_dispatch", False)
    return not started


def as_one_loop(fn: Callable[..., Any]) -> Callable[..., Any]:
    """``fn`` run as the body of a one-trip ``while_loop``, so hoisting compiles all of it.

    Hoisting applies to loops only: the code between a program's loops still runs as thunks,
    and on a small CPU each of those costs a hand-over to XLA's worker threads (one plan: ~0.1
    of ~2.2 ms, more when the cores are busy). Inside one loop the whole program is one native
    function. The barriers keep XLA from seeing that the loop runs exactly once (it would
    inline the body back out). Traceable and vmappable like ``fn``; on other backends and with
    hoisting off it only adds one loop trip.

    Args:
        fn: A traceable function of arrays / pytrees.

    Returns:
        A function with the same signature and results.
    """

    @functools.wraps(fn)
    def wrapped(*args: Any) -> Any:
        shapes = jax.eval_shape(fn, *args)
        init = jax.tree_util.tree_map(lambda s: jnp.zeros(s.shape, s.dtype), shapes)

        def body(carry: tuple) -> tuple:
            trip, inputs, _ = carry
            inputs = lax.optimization_barrier(inputs)
            return trip + 1, inputs, fn(*inputs)

        start = lax.optimization_barrier(jnp.zeros((), jnp.int32))
        return lax.while_loop(lambda c: c[0] < 1, body, (start, args, init))[2]

    return wrapped
