"""The ``jaxfly`` command line: one entry point, one module of this package per subcommand.

Each subcommand's module exposes ``register(subparsers)``, which adds its parser and sets
``func`` (called with the parsed namespace, returning an exit code). The modules are light at
import time: heavy imports (jax, mujoco, brax) happen inside ``func``, so that ``jaxfly --help``
is instant. This package is the one place where imports are deferred for that reason.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from types import ModuleType

from jaxfly.cli import bench, fly, ground, onboard, sitl, sweep, train
from jaxfly.cli import eval as eval_command

# The subcommands, in the order ``jaxfly --help`` lists them: name -> the module that registers it.
COMMANDS: dict[str, ModuleType] = {
    "bench": bench,
    "sitl": sitl,
    "onboard": onboard,
    "ground": ground,
    "sweep": sweep,
    "fly": fly,
    "eval": eval_command,
    "train": train,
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
    for module in COMMANDS.values():
        module.register(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Runs the CLI and returns the process exit code."""
    parser = build_parser()
    args = parser.parse_args(argv)
    from jaxfly import compile_cache  # imports JAX: only once a command runs

    try:
        compile_cache.configure(args.compile_cache, args.compile_cache_min_s)
        return int(args.func(args) or 0)
    except (UserError, ValueError, FileNotFoundError) as err:
        print(f"jaxfly {args.command}: error: {err}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    raise SystemExit(main())
