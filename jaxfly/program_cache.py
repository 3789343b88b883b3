"""Compiled programs kept on disk under what they are built from, so a warm start skips tracing.

JAX's persistent compilation cache (:mod:`jaxfly.compile_cache`) saves XLA's compile, but a
program still has to be traced and lowered before its cache key is known: for the sweep's
closed loop and sampler that Python work is most of a warm start (~0.6 s of ~1.1 s for 4,096
airframes on a 2-core CPU). Here a compiled executable is stored under a key made of what
determines it *before* tracing: the program's name, a description of its static inputs
(policy, backend and scenario, by value and by the qualified names of their functions), the
argument shapes, dtypes and shardings, the devices, JAX's version and flags, and a digest of
jaxfly's own source files. A warm start loads the executable without tracing anything.

Programs are kept only when JAX's persistent cache is on (in ``<cache dir>/programs``), and
only when every function they are built from is jaxfly's own (code defined elsewhere is not
in the source digest, so its programs are always traced). Values a program holds as
constants (weights it closes over) must be among the described inputs. A missing, unreadable
or stale entry is compiled again and rewritten; a failed write only costs the cache (a
warning). Like JAX's cache, entries are loaded with ``pickle``: keep the directory private.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import importlib.metadata
import os
import pickle
import secrets
import sys
import tempfile
import types
from collections.abc import Callable
from pathlib import Path
from typing import Any

import jax
import numpy as np
from jax._src import config as jax_config  # compile_fresh's per-thread setting
from jax.experimental import serialize_executable

from jaxfly import compile_cache

PACKAGE = Path(__file__).resolve().parent
SUBDIR = "programs"
ENV = "JAXFLY_PROGRAM_CACHE"


class Uncacheable(Exception):
    """Raised by :func:`describe` for inputs it cannot describe by value."""


@functools.cache
def source_digest() -> str:
    """SHA-256 of the jaxfly package's files (paths and contents: code and data files)."""
    h = hashlib.sha256()
    for path in sorted(PACKAGE.rglob("*")):
        if not path.is_file() or "__pycache__" in path.parts or path.suffix == ".pyc":
            continue
        h.update(str(path.relative_to(PACKAGE)).encode())
        h.update(path.read_bytes())
    return h.hexdigest()


def _function(fn: Callable) -> str:
    module = getattr(fn, "__module__", None) or ""
    if module != "jaxfly" and not module.startswith("jaxfly."):
        raise Uncacheable(f"{fn!r} is not jaxfly's code")
    code = getattr(fn, "__code__", None)
    line = code.co_firstlineno if code is not None else 0
    return f"<fn {module}.{getattr(fn, '__qualname__', repr(fn))}:{line}>"


def describe(obj: Any) -> str:
    """A description of ``obj`` that is the same in every process for the same value.

    Raises:
        Uncacheable: For functions outside jaxfly and objects that are neither plain values,
            containers, dataclasses, named tuples nor arrays.
    """
    if obj is None or isinstance(obj, bool | int | float | str | bytes | np.generic):
        return repr(obj)
    if isinstance(obj, np.dtype):
        return f"dtype({obj})"
    if isinstance(obj, functools.partial):
        return f"partial({_function(obj.func)}, {describe(obj.args)}, {describe(obj.keywords)})"
    if isinstance(obj, types.FunctionType | types.BuiltinFunctionType | types.MethodType):
        return _function(obj)
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        fields = ", ".join(
            f"{f.name}={describe(getattr(obj, f.name))}" for f in dataclasses.fields(obj)
        )
        return f"{type(obj).__qualname__}({fields})"
    if isinstance(obj, tuple) and hasattr(obj, "_fields"):
        fields = ", ".join(f"{k}={describe(v)}" for k, v in zip(obj._fields, obj, strict=True))
        return f"{type(obj).__qualname__}({fields})"
    if isinstance(obj, list | tuple):
        return f"{type(obj).__name__}[{', '.join(describe(x) for x in obj)}]"
    if isinstance(obj, dict):
        items = sorted((describe(k), describe(v)) for k, v in obj.items())
        return "{" + ", ".join(f"{k}: {v}" for k, v in items) + "}"
    if isinstance(obj, jax.ShapeDtypeStruct):
        return f"aval({obj.shape}, {obj.dtype}, {obj.sharding})"
    if isinstance(obj, np.ndarray | jax.Array) and not isinstance(obj, jax.core.Tracer):
        a = np.asarray(obj)
        return f"array({a.shape}, {a.dtype}, {hashlib.sha256(a.tobytes()).hexdigest()})"
    raise Uncacheable(f"cannot describe a {type(obj).__qualname__} by value")


def shapes_of(tree: Any) -> Any:
    """Each leaf (array or scalar) as the ``jax.ShapeDtypeStruct`` JAX would trace it as."""

    def one(x: Any) -> jax.ShapeDtypeStruct:
        dtype = jax.dtypes.canonicalize_dtype(np.asarray(x).dtype)
        return jax.ShapeDtypeStruct(np.shape(x), dtype)

    return jax.tree_util.tree_map(one, tree)


def key(name: str, *parts: Any) -> str | None:
    """The cache key of program ``name`` built from ``parts`` (None: not cacheable)."""
    try:
        text = describe(parts)
    except Uncacheable:
        return None
    devices = [(d.platform, d.device_kind, d.id, d.process_index) for d in jax.devices()]
    context = (
        jax.__version__,
        _version("jaxlib"),
        jax.config.jax_enable_x64,
        jax.config.jax_default_matmul_precision,
        os.environ.get("XLA_FLAGS", ""),
        devices,
        jax.process_count(),
        source_digest(),
    )
    h = hashlib.sha256(f"{name}\n{text}\n{context!r}".encode())
    return f"{name}-{h.hexdigest()[:40]}"


def compile_fresh(lowered: Any, options: dict | None = None) -> Any:
    """``lowered.compile(options)`` by XLA itself, never taken from JAX's persistent cache.

    An XLA:CPU executable that JAX loaded from its own cache serializes without its kernels
    (loaded again it fails with "Function ... not found"), so programs meant for :func:`store`
    are compiled afresh: a debug option that only bounds a debug printout, set to a value of
    its own, gives the compile a cache key nothing else has, and JAX's per-thread minimum
    compile time keeps that one-off entry out of its cache.
    """
    nonce = {"xla_debug_buffer_assignment_show_max": 10**9 + secrets.randbelow(10**9)}
    with jax_config.persistent_cache_min_compile_time_secs(1e12):
        return lowered.compile({**(options or {}), **nonce})


def keeps(entry: str | None) -> bool:
    """Whether :func:`store` would keep programs under ``entry`` (a key, the cache on)."""
    return entry is not None and directory() is not None


def compile_for(entry: str | None, lowered: Any, options: dict | None = None) -> Any:
    """``lowered.compile(options)``, afresh (:func:`compile_fresh`) where ``entry`` is kept."""
    return compile_fresh(lowered, options) if keeps(entry) else lowered.compile(options)


def _version(package: str) -> str:
    try:
        return importlib.metadata.version(package)
    except importlib.metadata.PackageNotFoundError:
        return ""


def directory() -> Path | None:
    """Where entries are kept: inside JAX's persistent cache directory, or None (off).

    ``JAXFLY_PROGRAM_CACHE=off`` turns it off while JAX's cache stays on.
    """
    if os.environ.get(ENV, "").strip().lower() in compile_cache.OFF_VALUES:
        return None
    base = compile_cache.in_use()
    return Path(base) / SUBDIR if base else None


def _warn(message: str) -> None:
    print(f"jaxfly: warning: {message}", file=sys.stderr)


def load(entry: str | None, devices: list | None = None) -> tuple[list, Any] | None:
    """The compiled programs and extra data stored under ``entry``, or None.

    Args:
        entry: A :func:`key` (None: nothing to load).
        devices: The devices the programs run on (default: all of the default backend's).
    """
    root = directory()
    if entry is None or root is None:
        return None
    path = root / f"{entry}.pkl"
    if not path.is_file():
        return None
    try:
        payloads, extra = pickle.loads(path.read_bytes())
        programs = [
            serialize_executable.deserialize_and_load(
                payload, in_tree, out_tree, execution_devices=devices
            )
            for payload, in_tree, out_tree in payloads
        ]
    except Exception as err:  # noqa: BLE001 - any failure means: compile again
        _warn(f"ignoring the unreadable compiled program {path} ({err}); compiling it again")
        return None
    return programs, extra


def _zeros(shapes: Any) -> Any:
    """Host zeros placed like ``shapes`` (``jax.ShapeDtypeStruct`` leaves with shardings)."""

    def one(s: jax.ShapeDtypeStruct) -> jax.Array:
        if jax.dtypes.issubdtype(s.dtype, jax.dtypes.prng_key):  # typed keys: zero key data
            data = jax.random.key_data(jax.random.key(0))
            x = jax.random.wrap_key_data(np.zeros((*s.shape, *data.shape), data.dtype))
        else:
            x = np.zeros(s.shape, s.dtype)
        return jax.device_put(x, s.sharding) if s.sharding is not None else jax.device_put(x)

    return jax.tree_util.tree_map(one, shapes)


def _check(entry: str, devices: list | None, arg_shapes: list) -> str | None:
    """Why the stored entry does not load back and run each program on zeros (None: it does).

    An executable that serialized without its kernels (see :func:`compile_fresh`) loads but
    fails to run ("Function ... not found"): each entry is tried once before it is trusted.
    """
    loaded = load(entry, devices)
    if loaded is None:
        return "it did not load"
    try:
        for program, shapes in zip(loaded[0], arg_shapes, strict=True):
            jax.block_until_ready(program(*_zeros(shapes)))
    except Exception as err:  # noqa: BLE001 - any failure: the entry is not kept
        return str(err).splitlines()[0][:200]
    return None


def store(
    entry: str | None,
    programs: list,
    extra: Any = None,
    arg_shapes: list | None = None,
    devices: list | None = None,
) -> bool:
    """Writes compiled programs (and picklable ``extra``) under ``entry``; False if not kept.

    Args:
        entry: A :func:`key` (None: nothing is kept).
        programs: Compiled programs (compile them with :func:`compile_fresh`).
        extra: Picklable data returned with them by :func:`load`.
        arg_shapes: For each program its arguments' shapes (a tuple of pytrees of
            ``jax.ShapeDtypeStruct``): the entry is loaded back and run once on zeros, and
            removed if that fails. None: not checked.
        devices: The devices the programs run on (for the check).
    """
    if not keeps(entry):
        return False
    root = directory()
    path, tmp = root / f"{entry}.pkl", None
    try:
        blob = pickle.dumps(([serialize_executable.serialize(c) for c in programs], extra))
        root.mkdir(parents=True, exist_ok=True)
        # Written beside and renamed: a reader never sees half an entry.
        fd, tmp = tempfile.mkstemp(dir=root, suffix=".tmp")
        with os.fdopen(fd, "wb") as f:
            f.write(blob)
        os.replace(tmp, path)
    except Exception as err:  # noqa: BLE001 - the cache is an optimisation, never fatal
        _warn(f"could not keep the compiled program {entry} ({err})")
        if tmp is not None and os.path.exists(tmp):
            os.unlink(tmp)
        return False
    failure = None if arg_shapes is None else _check(entry, devices, arg_shapes)
    if failure is not None:
        path.unlink(missing_ok=True)
        _warn(f"the compiled program {entry} did not run when loaded back ({failure}); not kept")
        return False
    return True
