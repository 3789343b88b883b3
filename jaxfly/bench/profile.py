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
import re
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


def _section(lines: list[str], name: str) -> list[str]:
    """The lines of one of the HLO text's location tables (up to the next heading)."""
    if name not in lines:
        return []
    out = []
    for line in lines[lines.index(name) + 1 :]:
        if not line.startswith(tuple("0123456789")):
            break
        out.append(line)
    return out


def _frame_files(lines: list[str]) -> dict[int, list[str]]:
    """Stack frame id -> its chain of source files, innermost first."""
    names = _section(lines, "FileNames")
    files = {int(x.split()[0]): x.split(None, 1)[1].strip('"') for x in names}
    locations = {}
    for x in _section(lines, "FileLocations"):
        m = re.match(r"(\d+) \{file_name_id=(\d+)", x)
        if m:
            locations[int(m[1])] = files.get(int(m[2]), "?")
    parents = {}
    for x in _section(lines, "StackFrames"):
        m = re.match(r"(\d+) \{file_location_id=(\d+)(?: parent_frame_id=(\d+))?", x)
        if m:
            parents[int(m[1])] = (locations.get(int(m[2]), "?"), int(m[3]) if m[3] else None)
    chains = {}
    for frame in parents:
        chain, seen, at = [], set(), frame
        while at in parents and at not in seen:
            seen.add(at)
            file, parent = parents[at]
            chain.append(file)
            at = parent
        chains[frame] = chain
    return chains


def _module(chain: list[str]) -> str:
    """The innermost jaxfly module in a frame chain (``jaxfly/dynamics/analytic.py``).

    A chain without one (JAX keeps a few frames per operation, e.g. only flax's own for its
    layers) names its innermost file, as a package path (``flax/linen/linear.py``).
    """
    for file in chain:
        if "/jaxfly/" in file:
            return "jaxfly/" + file.split("/jaxfly/")[-1]
    if not chain:
        return "other"
    return chain[0].split("site-packages/")[-1]


_INSTRUCTION = re.compile(r"^\s*(?:ROOT )?%?([\w.\-]+) = ")
_COMPUTATION = re.compile(r"^%?([\w.\-]+) .*\{$")


def hlo_sources(hlo_text: str) -> dict[str, collections.Counter]:
    """For every instruction of a compiled module, the jaxfly modules of the operations it runs.

    A fusion counts the operations of the computation it calls (and of those that one calls);
    other instructions count themselves. Keys are instruction names as the profiler's
    ``hlo_op`` gives them; values count operations per module (:func:`_module`).

    Args:
        hlo_text: ``compiled.as_text()`` of a program lowered from jaxfly code.
    """
    lines = hlo_text.splitlines()
    chains = _frame_files(lines)
    own: dict[str, collections.Counter] = collections.defaultdict(collections.Counter)
    calls: dict[str, list[str]] = collections.defaultdict(list)
    instruction_calls: dict[str, list[str]] = {}
    instruction_module: dict[str, str] = {}
    computation = None
    for line in lines:
        header = _COMPUTATION.match(line)
        if header and " = " not in line:
            computation = header[1]
            continue
        m = _INSTRUCTION.match(line)
        if not m or computation is None:
            continue
        frame = re.search(r"stack_frame_id=(\d+)", line)
        module = _module(chains.get(int(frame[1]), [])) if frame else None
        called = re.findall(r"(?:calls|to_apply|body|condition)=%?([\w.\-]+)", line)
        if module is not None and "parameter(" not in line:
            own[computation][module] += 1
            instruction_module[m[1]] = module
        calls[computation].extend(called)
        instruction_calls[m[1]] = called

    def total(comp: str, seen: frozenset = frozenset()) -> collections.Counter:
        out = collections.Counter(own.get(comp, {}))
        for sub in calls.get(comp, []):
            if sub not in seen:
                out.update(total(sub, seen | {comp}))
        return out

    sources = {}
    for name, called in instruction_calls.items():
        counter = collections.Counter()
        for comp in called:
            counter.update(total(comp))
        if not counter and name in instruction_module:
            counter[instruction_module[name]] = 1
        sources[name] = counter
    return sources


def time_by_module(profile: dict, sources: dict[str, collections.Counter]) -> dict[str, float]:
    """A profile's device time [ms] split over jaxfly modules.

    Each op's time is shared among the modules of the operations it runs, in proportion to
    their counts (ops without source information: ``unattributed``).

    Args:
        profile: From :func:`kernel_profile` (with every op: ``top=None``).
        sources: From :func:`hlo_sources` of the same program.
    """
    out: dict[str, float] = collections.defaultdict(float)
    for row in profile["top_ops"]:
        counter = sources.get(row["op"]) or sources.get(row["op"].split("/")[-1])
        if not counter:
            out["unattributed"] += row["total_ms"]
            continue
        n = sum(counter.values())
        for module, count in counter.items():
            out[module] += row["total_ms"] * count / n
    return dict(sorted(out.items(), key=lambda kv: -kv[1]))
