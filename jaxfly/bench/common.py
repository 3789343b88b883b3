"""Shared benchmark plumbing: device description, timing, tables and JSON reports."""

from __future__ import annotations

import dataclasses
import json
import os
import platform
import statistics
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import jax


def parse_list(text: str, cast: Callable[[str], Any] = str) -> list[Any]:
    """Parses ``"a,b,c"`` into a list, casting each item; raises ValueError on empty input."""
    items = [cast(item.strip()) for item in text.split(",") if item.strip()]
    if not items:
        raise ValueError(f"expected a comma-separated list, got {text!r}")
    return items


def _settable_fields(obj: Any, prefix: str = "") -> dict[str, Any]:
    """Every field of a frozen dataclass by dotted name, nested dataclasses opened."""
    out = {}
    for f in dataclasses.fields(obj):
        value = getattr(obj, f.name)
        if dataclasses.is_dataclass(value) and not isinstance(value, type):
            out.update(_settable_fields(value, f"{prefix}{f.name}."))
        else:
            out[prefix + f.name] = value
    return out


def _replaced(obj: Any, changes: dict[str, Any]) -> Any:
    """``obj`` with dotted-name ``changes`` applied through its nested dataclasses."""
    direct = {k: v for k, v in changes.items() if "." not in k}
    nested: dict[str, dict[str, Any]] = {}
    for key, value in changes.items():
        if "." in key:
            head, rest = key.split(".", 1)
            nested.setdefault(head, {})[rest] = value
    direct.update({head: _replaced(getattr(obj, head), sub) for head, sub in nested.items()})
    return dataclasses.replace(obj, **direct)


def _cast(flag: str, name: str, current: Any, value: str) -> Any:
    """``value`` parsed as the type of ``current``; ValueError naming ``flag`` otherwise."""
    if not isinstance(current, (bool, int, float, str)):
        raise ValueError(f"{flag}: {name} is not a number, flag or string; set it in code")
    try:
        if isinstance(current, bool):
            if value.strip().lower() not in ("true", "false", "1", "0"):
                raise ValueError(value)
            return value.strip().lower() in ("true", "1")
        return type(current)(value.strip())
    except ValueError as err:
        kind = {bool: "true or false", int: "an integer", float: "a number"}.get(
            type(current), "a string"
        )
        raise ValueError(f"{flag}: {name} takes {kind}, got {value!r}") from err


def parse_overrides(default: Any, text: str, flag: str) -> Any:
    """``"name=value,name=value"`` applied to a frozen dataclass instance (``""``: unchanged).

    A field of a nested dataclass is named with dots (``solver.max_refines``). Each value is
    cast to the type of the field's current value (int, float, bool or str; other fields cannot
    be set this way); the result's ``validate()`` runs when it has one. Raises ValueError naming
    ``flag`` and the fields on an unknown name, a field of another type or a value that does not
    parse.
    """
    fields = _settable_fields(default)
    changes = {}
    for item in (i.strip() for i in text.split(",")):
        if not item:
            continue
        name, sep, value = item.partition("=")
        name = name.strip()
        if not sep or name not in fields:
            raise ValueError(
                f"{flag}: expected name=value with a name among {sorted(fields)}, got {item!r}"
            )
        changes[name] = _cast(flag, name, fields[name], value)
    out = _replaced(default, changes)
    if hasattr(out, "validate"):
        out.validate()
    return out


def device_description() -> str:
    """The accelerator JAX runs on, e.g. ``"gpu: NVIDIA H100 80GB HBM3"`` or ``"cpu: 2 cores"``."""
    device = jax.devices()[0]
    if device.platform == "cpu":
        cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
        return f"cpu: {platform.processor() or platform.machine()}, {cores} cores usable"
    return f"{device.platform}: {device.device_kind}"


def block(tree: Any) -> Any:
    """Waits for every array of a pytree (so the clock measures the work, not the dispatch)."""
    return jax.block_until_ready(tree)


def time_first_call(fn: Callable[[], Any]) -> float:
    """Wall time of one blocking call [s] (for jitted functions: trace + compile + run)."""
    start = time.perf_counter()
    block(fn())
    return time.perf_counter() - start


def time_repeated(
    fn: Callable[[], Any], min_seconds: float = 0.5, min_calls: int = 3
) -> tuple[float, int]:
    """Calls ``fn`` until ``min_seconds`` and ``min_calls`` are both reached.

    Returns:
        ``(elapsed_seconds, calls)``.
    """
    calls = 0
    start = time.perf_counter()
    while True:
        block(fn())
        calls += 1
        elapsed = time.perf_counter() - start
        if elapsed >= min_seconds and calls >= min_calls:
            return elapsed, calls


def latency_samples_us(fn: Callable[[], Any], samples: int = 50) -> list[float]:
    """Per-call blocking latencies [us]."""
    out = []
    for _ in range(samples):
        start = time.perf_counter()
        block(fn())
        out.append((time.perf_counter() - start) * 1e6)
    return out


def percentile(values: Sequence[float], q: float) -> float:
    """The q-th percentile (0..100) by linear interpolation."""
    ordered = sorted(values)
    if not ordered:
        raise ValueError("percentile of an empty sequence")
    pos = (len(ordered) - 1) * q / 100.0
    lo, hi = int(pos), min(int(pos) + 1, len(ordered) - 1)
    return ordered[lo] + (ordered[hi] - ordered[lo]) * (pos - lo)


def median(values: Sequence[float]) -> float:
    """Median of a non-empty sequence."""
    return statistics.median(values)


def print_table(rows: Sequence[dict[str, Any]], columns: Sequence[str]) -> None:
    """Prints rows as an aligned text table."""

    def fmt(value: Any) -> str:
        if isinstance(value, float):
            return f"{value:.4g}"
        return "-" if value is None else str(value)

    cells = [[fmt(row.get(c)) for c in columns] for row in rows]
    widths = [
        max(len(c), *(len(r[i]) for r in cells)) if cells else len(c) for i, c in enumerate(columns)
    ]
    print("  ".join(c.rjust(w) for c, w in zip(columns, widths, strict=True)))
    for r in cells:
        print("  ".join(v.rjust(w) for v, w in zip(r, widths, strict=True)))


def write_report(path: str | None, report: dict[str, Any]) -> None:
    """Writes the JSON report (creating parent folders) when a path is given."""
    if path:
        target = Path(path)
        target.parent.mkdir(parents=True, exist_ok=True)
        target.write_text(json.dumps(report, indent=2) + "\n")
        print(f"wrote {target}")


CAMPAIGN_EXAMPLES = 5  # findings a fault campaign's report keeps


def campaign_result(inputs: int, findings: list[str], **figures: Any) -> dict[str, Any]:
    """A fault campaign's report: how many inputs, how many findings, the first few, its figures."""
    examples = findings[:CAMPAIGN_EXAMPLES]
    return {"inputs": inputs, "findings": len(findings), "examples": examples, **figures}
