"""The ``jaxfly`` command line: one entry point, one subcommand per module.

Each subcommand lives in its own module exposing ``register(subparsers)``; that function adds its
parser and sets ``func`` (called with the parsed namespace, returning an exit code). Modules are
kept light at import time: heavy imports (jax, mujoco) happen inside ``func`` so that
``jaxfly --help`` is instant.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Sequence

from jaxfly import compile_cache

# One plain registry: subcommand name -> module that registers it.
COMMANDS: dict[str, str] = {
    "bench": "jaxfly.bench.cli",
    "sitl": "jaxfly.hw.sitl.cli",
    "onboard": "jaxfly.hw.onboard.cli",
    "ground": "jaxfly.ground_cli",
    "sweep": "jaxfly.sim.cli",
    "fly": "jaxfly.sim.fly_cli",
    "eval": "jaxfly.eval.cli",
    "train": "jaxfly.sim.train_cli",
}


class UserError(Exception):
    """An error caused by the user's input; printed without a traceback."""


def build_parser() -> argparse.ArgumentParser:
    """Builds the top-level parser with every registered subcommand."""
    parser = argparse.ArgumentParser(
        prog="jaxfly",
        description="JAX-vectorized quadrotor simulation, policy sweeps and the onboard VLN stack.",
    )
    parser.add_argument(
        "--compile-cache",
        default=None,
        metavar="DIR|off",
        help="keep compiled XLA programs here for later runs (default: $JAXFLY_COMPILE_CACHE, "
        "else ~/.cache/jaxfly/xla; off: none)",
    )
    parser.add_argument(
        "--compile-cache-min-s",
        type=float,
        default=1.0,
        metavar="S",
        help="cache only programs that take at least this long to compile (default 1 s)",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    for module_name in COMMANDS.values():
        importlib.import_module(module_name).register(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Runs the CLI and returns the process exit code."""
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        compile_cache.configure(args.compile_cache, args.compile_cache_min_s)
        return int(args.func(args) or 0)
    except (UserError, ValueError, FileNotFoundError) as err:
        print(f"jaxfly {args.command}: error: {err}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    raise SystemExit(main())
