"""``jaxfly bench NAME``: the benchmarks of :mod:`jaxfly.bench` (``add_arguments``, ``run``).

A benchmark's module imports JAX and what it measures at its top, so its parser is built only
when that benchmark is asked for (run or ``--help``): ``jaxfly --help`` and ``jaxfly bench
--help`` read the one-line summaries from the modules' docstrings without importing them.
"""

from __future__ import annotations

import argparse
import ast
import importlib
import importlib.util
from collections.abc import Sequence
from typing import Any

# benchmark name -> its module: add_arguments(parser) and run(args) -> int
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


class BenchParser(argparse.ArgumentParser):
    """One benchmark's parser: its module's options are added the first time it is used."""

    def __init__(self, *args: Any, module: str = "", **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self._module_name = module

    def _load(self) -> None:
        if self._module_name:
            module = importlib.import_module(self._module_name)
            self._module_name = ""
            module.add_arguments(self)
            self.set_defaults(func=module.run)

    def parse_known_args(
        self, args: Sequence[str] | None = None, namespace: argparse.Namespace | None = None
    ) -> tuple[argparse.Namespace, list[str]]:
        """Adds the benchmark's options, then parses as argparse does."""
        self._load()
        return super().parse_known_args(args, namespace)

    def format_help(self) -> str:
        """The benchmark's help, its options included."""
        self._load()
        return super().format_help()


def summary(module_name: str) -> str:
    """The first line of a module's docstring, read from its file (the module is not run)."""
    spec = importlib.util.find_spec(module_name)
    if spec is None or spec.origin is None:
        raise ImportError(f"benchmark module {module_name} not found")
    with open(spec.origin, encoding="utf-8") as source:
        doc = ast.get_docstring(ast.parse(source.read())) or module_name
    return doc.splitlines()[0]


def register(subparsers: argparse._SubParsersAction) -> None:
    """Adds ``bench`` and one sub-subcommand per benchmark."""
    parser = subparsers.add_parser("bench", help="run a benchmark, print a table, write JSON")
    bench_sub = parser.add_subparsers(dest="benchmark", metavar="NAME", parser_class=BenchParser)
    bench_sub.required = True
    for name, module_name in BENCHMARKS.items():
        bench_sub.add_parser(name, help=summary(module_name), module=module_name)
