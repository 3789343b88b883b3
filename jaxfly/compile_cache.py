"""A persistent XLA compilation cache for the command line.

The planner and the flat batch take 15-45 s to compile on a CPU, the onboard stack compiles its
planner, policy and grounding before it can fly, and every ``jaxfly`` process started from
scratch pays that again. JAX can keep compiled executables on disk, keyed on the program, the
device, the compile options and ``XLA_FLAGS``, so a second run of the same command loads them
(``jaxfly bench plan --batch 1``: 23.5 s of compilation -> 3.5 s on a 2-core CPU). The CLI turns
it on for its process (``--compile-cache`` or ``JAXFLY_COMPILE_CACHE``); library code never
touches JAX's global configuration.
"""

from __future__ import annotations

import os
import sys
from collections.abc import Mapping
from pathlib import Path

import jax

ENV = "JAXFLY_COMPILE_CACHE"
DEFAULT_DIR = Path("~/.cache/jaxfly/xla")
OFF_VALUES = frozenset({"off", "none", "0", "false", "no"})


def resolve(setting: str | None, env: Mapping[str, str] = os.environ) -> Path | None:
    """The cache directory that ``setting`` (or else ``$JAXFLY_COMPILE_CACHE``) names.

    Args:
        setting: A directory, "off" (or none, 0, false, no) for no cache, or None to use the
            environment variable, then :data:`DEFAULT_DIR`.
        env: Where to read the environment variable.

    Returns:
        The directory (``~`` expanded), or None where the cache is turned off.
    """
    value = (setting if setting is not None else env.get(ENV, "")).strip()
    if not value:
        return DEFAULT_DIR.expanduser()
    if value.lower() in OFF_VALUES:
        return None
    return Path(value).expanduser()


def configure(
    setting: str | None, min_compile_s: float = 1.0, env: Mapping[str, str] = os.environ
) -> Path | None:
    """:func:`resolve` then :func:`enable`, as the CLI does.

    A directory the user named (``setting`` or the environment) that cannot be used is an
    error; the default one only costs the cache: a warning on stderr, and the run goes on
    without it (a read-only home must not stop a benchmark or a flight).

    Returns:
        The directory in use, or None.

    Raises:
        ValueError: If a directory the user named cannot be created or written.
    """
    directory = resolve(setting, env)
    try:
        return enable(directory, min_compile_s)
    except ValueError as err:
        if setting is not None or env.get(ENV, "").strip():
            raise
        print(f"jaxfly: warning: {err}; running without it", file=sys.stderr)
        return None


def enable(directory: Path | None, min_compile_s: float = 1.0) -> Path | None:
    """Points JAX's persistent compilation cache at ``directory`` (None: leaves it off).

    Call it before the first compilation; it does not start JAX's backends, so XLA flags set
    later (``jaxfly.xla_cpu``) still apply, and they are part of every entry's key.

    Args:
        directory: Where compiled executables are kept (created if missing).
        min_compile_s: Programs that compile faster than this are not written (the many small
            op-by-op programs would cost more to store than to compile).

    Returns:
        The directory in use, or None.

    Raises:
        ValueError: If the directory cannot be created or written.
    """
    if directory is None:
        return None
    try:
        directory.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise ValueError(
            f"cannot create the compilation cache {directory} ({err.strerror}); "
            f"pass --compile-cache DIR or off, or set {ENV}"
        ) from err
    if not os.access(directory, os.W_OK):
        raise ValueError(
            f"the compilation cache {directory} is not writable; "
            f"pass --compile-cache DIR or off, or set {ENV}"
        )
    jax.config.update("jax_compilation_cache_dir", str(directory))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", min_compile_s)
    return directory


def in_use() -> str | None:
    """The directory JAX's persistent cache uses in this process, or None.

    Benchmark reports record it: with a warm cache a first call's time is mostly loading.
    """
    return jax.config.jax_compilation_cache_dir or None
