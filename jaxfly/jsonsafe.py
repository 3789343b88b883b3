"""Values made JSON-safe: reports and episode records hold NaN and numpy scalars, JSON does not."""

from __future__ import annotations

import math


def json_ready(value: object, path: str = "", nonfinite: list[str] | None = None) -> object:
    """``value`` with every non-finite number as None (its path and value noted in ``nonfinite``).

    JSON has no NaN or infinity: a reply's confidence can be ``1e999`` and a server's timings NaN,
    and ``--json`` must print JSON all the same. Other non-JSON leaves become their ``str``.
    """
    notes = [] if nonfinite is None else nonfinite
    if isinstance(value, dict):
        return {
            str(k): json_ready(v, f"{path}.{k}" if path else str(k), notes)
            for k, v in value.items()
        }
    if isinstance(value, list | tuple):
        return [json_ready(v, f"{path}[{i}]", notes) for i, v in enumerate(value)]
    if value is None or isinstance(value, str | bool):
        return value
    if isinstance(value, int):
        return int(value)
    try:
        number = float(value)  # floats, numpy scalars
    except (TypeError, ValueError):
        return str(value)
    if not math.isfinite(number):
        notes.append(f"{path} was {number}")
        return None
    return number
