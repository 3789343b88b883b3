"""Child process of ``jaxfly bench sim`` that times l2f alone.

l2f parallelises with OpenMP, whose barriers degrade badly when another thread pool (XLA's, in the
parent) competes for the same cores; timing it in a clean process measures l2f at its best.
Usage: ``python -m jaxfly.bench.l2f_worker DOCS.json STEPS MIN_SECONDS`` (DOCS.json: a list of l2f
parameter documents, one per environment, plus the actions); prints one JSON row.
"""

from __future__ import annotations

import json
import os
import sys

import numpy as np

from jaxfly.bench.common import latency_samples_us, median, time_repeated
from jaxfly.dynamics.l2f_reference import L2FBatch


def main(argv: list[str]) -> int:
    """Runs the timing described in the module docstring."""
    docs_path, steps, min_seconds = argv[0], int(argv[1]), float(argv[2])
    with open(docs_path) as f:
        payload = json.load(f)
    docs, actions = payload["documents"], np.asarray(payload["actions"], np.float32)
    sim = L2FBatch(len(docs))
    sim.set_parameter_documents(docs)

    def run() -> None:
        for _ in range(steps):
            sim.step(actions)

    elapsed, calls = time_repeated(run, min_seconds=min_seconds)
    latencies = latency_samples_us(lambda: sim.step(actions), samples=30)
    row = {
        "backend": "l2f",
        "batch": len(docs),
        "env_steps_per_s": len(docs) * steps * calls / elapsed,
        "step_latency_us": median(latencies),
        "compile_s": 0.0,
        "threads": int(os.environ.get("OMP_NUM_THREADS", "0")) or os.cpu_count(),
    }
    print(json.dumps(row))
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
