"""The onboard run log: every stage's records as JSON lines, optionally a rerun recording.

One line per record: ``{"t": monotonic seconds since start, "stage": ..., "kind": ..., ...}``.
The stages are ``camera``, ``grounding``, ``supervisor``, ``planner``, ``setpoint``, ``bridge``
and ``runtime``. Writes are thread-safe and flushed, so a crash loses nothing before it. With
``rerun_path``, the vehicle position, the setpoints, the goals and the camera images are also
logged to a ``.rrd`` file with ``rerun-sdk``, which is imported only then.
"""

from __future__ import annotations

import json
import math
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np


def _jsonable(value: Any) -> Any:
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_jsonable(v) for v in value]
    if isinstance(value, np.ndarray):
        return _jsonable(value.tolist())
    if isinstance(value, np.generic):
        return _jsonable(value.item())
    if isinstance(value, float) and not math.isfinite(value):
        return None  # JSON has no NaN/inf
    return value


class RunLog:
    """A JSON-lines log (and optional rerun recording) of one onboard run."""

    def __init__(self, path: str | Path, rerun_path: str | Path | None = None) -> None:
        """Opens the log.

        Raises:
            ValueError: If ``rerun_path`` is given but rerun-sdk is not installed.
        """
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._file = self.path.open("a")
        self._lock = threading.Lock()
        self._t0 = time.monotonic()
        self.counts: dict[str, int] = {}
        self._rr = None
        if rerun_path is not None:
            try:
                import rerun as rr  # optional: only when a recording is asked for
            except ImportError as err:
                raise ValueError("--rerun needs rerun-sdk: `pip install rerun-sdk`") from err
            rr.init("jaxfly_onboard")
            rr.save(str(rerun_path))
            self._rr = rr

    def record(self, stage: str, kind: str, /, **fields: Any) -> None:
        """Writes one record (fields named ``t``, ``stage`` or ``kind`` get a trailing ``_``)."""
        t = time.monotonic() - self._t0
        fields = {(f"{k}_" if k in ("t", "stage", "kind") else k): v for k, v in fields.items()}
        line = json.dumps(_jsonable({"t": round(t, 4), "stage": stage, "kind": kind, **fields}))
        with self._lock:
            self._file.write(line + "\n")
            self._file.flush()
            self.counts[stage] = self.counts.get(stage, 0) + 1

    def points(self, name: str, positions: Any) -> None:
        """Logs 3D points to rerun (vehicle, setpoint, goal); no-op without rerun."""
        if self._rr is not None:
            self._rr.set_time("t", duration=time.monotonic() - self._t0)
            self._rr.log(name, self._rr.Points3D(np.atleast_2d(np.asarray(positions))))

    def image(self, name: str, rgb: np.ndarray) -> None:
        """Logs an image to rerun; no-op without rerun."""
        if self._rr is not None:
            self._rr.set_time("t", duration=time.monotonic() - self._t0)
            self._rr.log(name, self._rr.Image(rgb))

    def close(self) -> None:
        """Closes the log (and flushes the rerun recording to its file)."""
        with self._lock:
            self._file.close()
        if self._rr is not None:
            self._rr.disconnect()


def read_log(path: str | Path) -> list[dict[str, Any]]:
    """All records of a run log (for tests and analysis)."""
    return [json.loads(line) for line in Path(path).read_text().splitlines() if line.strip()]
