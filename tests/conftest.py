"""Shared pytest configuration for jaxfly.

Library code never touches global JAX configuration; tests that need float64 use the ``x64``
fixture, which enables it for the duration of one test.
"""

from __future__ import annotations

import os
import shutil
import tempfile
from pathlib import Path

# Tests run on the CPU even where a GPU is visible, so results do not depend on the machine.
# Set before JAX is imported: JAX reads it once.
os.environ.setdefault("JAX_PLATFORMS", "cpu")
# Tests that call the CLI in-process would otherwise turn on its persistent compilation cache
# (jaxfly.compile_cache) for the rest of the worker and write to the user's home directory.
os.environ.setdefault("JAXFLY_COMPILE_CACHE", "off")
# The compiled-program cache (jaxfly.program_cache) compiles what it keeps past JAX's cache, so
# with it on the run-wide cache below would no longer share programs between test files; its
# own tests turn it on in a directory of their own.
os.environ.setdefault("JAXFLY_PROGRAM_CACHE", "off")
# One persistent compilation cache for the whole run instead, in a directory of its own: made by
# the first process (pytest, or xdist's controller) and inherited by its workers through the
# environment, so a program that several test files compile (the single plan, ...) compiles once
# per run. Removed at the end of the run by the process that made it. Set the variable to off
# for a run without it.
_RUN_CACHE_ENV = "JAXFLY_TEST_COMPILE_CACHE"
_RUN_CACHE_OWNED = _RUN_CACHE_ENV not in os.environ
if _RUN_CACHE_OWNED:
    os.environ[_RUN_CACHE_ENV] = tempfile.mkdtemp(prefix="jaxfly-test-xla-")
# MuJoCo's renderer without a display: EGL (Mesa's on a CPU machine). MuJoCo reads it on import.
os.environ.setdefault("MUJOCO_GL", "egl")

import jax  # noqa: E402
import pytest  # noqa: E402

from jaxfly import compile_cache  # noqa: E402

compile_cache.enable(compile_cache.resolve(os.environ[_RUN_CACHE_ENV]))

REPO_ROOT = Path(__file__).resolve().parents[1]
SHARED_DIR = REPO_ROOT.parent / "shared"

# Files that take minutes on a 2-core CPU (mostly XLA compiling), longest first. They run first:
# under xdist's --dist loadfile the short files then fill the end of the run, instead of a long
# file handed out last running on alone (xdist would hand out the files with most tests first).
# The faults file goes early although shorter: its two compiles then do not overlap the real-time
# MAVLink tests (the SITL vehicle lets simulated time slip when the CPU is starved).
SLOW_FILES = (
    "test_planner_batch.py",
    "test_sim_vln_faults.py",
    "test_eval_paper.py",
    "test_sim_vln.py",
    "test_sim_vln_trace.py",
    "test_sim_episode.py",
    "test_dynamics_mjx.py",
    "test_sim_vln_sweep.py",
    "test_bench_plan.py",
    "test_hw_onboard_mission.py",
    "test_world_camera.py",
)


@pytest.fixture
def x64():
    """Enables float64 for one test, restoring the previous setting afterwards."""
    previous = jax.config.jax_enable_x64
    jax.config.update("jax_enable_x64", True)
    try:
        yield
    finally:
        jax.config.update("jax_enable_x64", previous)


@pytest.fixture(scope="session")
def shared_dir() -> Path:
    """The project's ``shared/`` folder (RAPTOR checkpoint, test vectors, notes)."""
    if not SHARED_DIR.is_dir():
        pytest.skip(f"shared/ not found next to the repository ({SHARED_DIR})")
    return SHARED_DIR


def pytest_unconfigure(config: pytest.Config) -> None:
    """Removes the run's compilation cache (in the process that made it)."""
    if _RUN_CACHE_OWNED:
        shutil.rmtree(os.environ[_RUN_CACHE_ENV], ignore_errors=True)


def pytest_configure(config: pytest.Config) -> None:
    """Keeps the order of :func:`pytest_collection_modifyitems` under --dist loadfile."""
    if hasattr(config.option, "loadscopereorder"):
        config.option.loadscopereorder = False


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    """Puts :data:`SLOW_FILES` first, in their order; the other files keep theirs."""
    rank = {name: i for i, name in enumerate(SLOW_FILES)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))
