"""Where a compiled call spends its device time: one call under ``jax.profiler``, summed per op.

``jaxfly bench plan --profile`` uses it to take a ``plan_batch`` step apart on a GPU without
TensorBoard: the trace is read back with ``jax.profiler.ProfileData`` and every kernel (GPU) or
XLA thunk (CPU) is summed under the HLO op that launched it. XLA:GPU launches sequences of
kernels as command buffers (CUDA graphs), whose kernels the trace names after the buffer; set
``XLA_FLAGS=--xla_gpu_enable_command_buffer=`` before JAX starts to see every kernel by its op.
"""

from __future__ import annotations

import collections
import glob
import os
import tempfile
from collections.abc import Callable
from typing import Any

import jax


def _leaves(events: list) -> list:
    """The events of one trace line that contain no other.

    A CPU thunk for a loop or a conditional spans the thunks it runs: counting both would count
    their time twice.
    """
    events = sorted(events, key=lambda e: e.start_ns)
    ends = [e.start_ns + e.duration_ns for e in events]
    return [
        e for i, e in enumerate(events) if i + 1 == len(events) or events[i + 1].start_ns >= ends[i]
    ]


def _events(data: Any) -> list[tuple[str, float]]:  # noqa: ANN401 - jax.profiler.ProfileData
    """(op, duration ns) of every device kernel, or of every XLA thunk on a CPU-only trace."""
    device, host = [], []
    for plane in data.planes:
        on_device = plane.name.startswith("/device:")
        for line in plane.lines:
            if on_device:
                if "Stream" not in line.name:
                    continue  # a device's other lines repeat its stream events (per op, module)
                for event in line.events:
                    op = dict(event.stats).get("hlo_op")
                    device.append((str(op if op is not None else event.name), event.duration_ns))
            else:  # only XLA's thunks carry an op (markers and Python frames do not)
                thunks = [e for e in line.events if "hlo_op" in dict(e.stats)]
                for event in _leaves(thunks):
                    host.append((str(dict(event.stats)["hlo_op"]), event.duration_ns))
    return device or host


def kernel_profile(fn: Callable[..., Any], *args: Any, top: int | None = 25) -> dict:
    """Runs ``fn(*args)`` once under the profiler (compile it first) and sums time per op.

    Args:
        fn: A jitted function, already compiled for ``args``.
        *args: Its arguments.
        top: Ops to list, by total time (None: all of them).

    Returns:
        ``{"events", "busy_ms", "top_ops": [{"op", "count", "total_ms", "mean_us", "share"}]}``
        with ``busy_ms`` the summed event time (kernels on a GPU, XLA thunks on a CPU).

    Raises:
        RuntimeError: If the profiler wrote no trace.
    """
    with tempfile.TemporaryDirectory() as trace_dir:
        with jax.profiler.trace(trace_dir):
            jax.block_until_ready(fn(*args))
        found = glob.glob(os.path.join(trace_dir, "**", "*.xplane.pb"), recursive=True)
        if not found:
            raise RuntimeError(f"jax.profiler wrote no trace under {trace_dir}")
        data = jax.profiler.ProfileData.from_file(found[0])
        events = _events(data)
    by_op: dict[str, list[float]] = collections.defaultdict(lambda: [0, 0.0])
    for op, ns in events:
        by_op[op][0] += 1
        by_op[op][1] += ns
    busy = sum(total for _, total in by_op.values())
    ranked = sorted(by_op.items(), key=lambda kv: -kv[1][1])[:top]
    return {
        "events": len(events),
        "busy_ms": busy * 1e-6,
        "top_ops": [
            {
                "op": op,
                "count": int(count),
                "total_ms": total * 1e-6,
                "mean_us": total * 1e-3 / count,
                "share": total / busy if busy > 0 else 0.0,
            }
            for op, (count, total) in ranked
        ],
    }
