"""``jaxfly bench NAME``: a registry of benchmarks (modules with ``add_arguments`` and ``run``)."""

from __future__ import annotations

import argparse
import importlib

# benchmark name -> module exposing add_arguments(parser) and run(args) -> int
BENCHMARKS: dict[str, str] = {
    "sim": "jaxfly.bench.sim",
    "onboard": "jaxfly.bench.onboard",
    "ground": "jaxfly.bench.ground",
    "sweep": "jaxfly.bench.sweep",
    "plan": "jaxfly.bench.plan",
    "camera": "jaxfly.bench.camera",
    "faults": "jaxfly.bench.faults",
    "vln": "jaxfly.bench.vln",
    "fusion": "jaxfly.bench.fusion",
    "train": "jaxfly.bench.train",
}


def register(subparsers: argparse._SubParsersAction) -> None:
    """Adds ``bench`` and one sub-subcommand per registered benchmark."""
    parser = subparsers.add_parser("bench", help="run a benchmark, print a table, write JSON")
    bench_sub = parser.add_subparsers(dest="benchmark", metavar="NAME")
    bench_sub.required = True
    for name, module_name in BENCHMARKS.items():
        module = importlib.import_module(module_name)
        bench_parser = bench_sub.add_parser(name, help=module.__doc__.splitlines()[0])
        module.add_arguments(bench_parser)
        bench_parser.set_defaults(func=module.run)
