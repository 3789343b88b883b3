"""Shared pytest configuration for jaxfly.

Library code never touches global JAX configuration; tests that need float64 use the ``x64``
fixture, which enables it for the duration of one test.
"""

from __future__ import annotations

import os
from pathlib import Path

# Tests run on the CPU even where a GPU is visible, so results do not depend on the machine.
# Set before JAX is imported: JAX reads it once.
os.environ.setdefault("JAX_PLATFORMS", "cpu")
# Tests that call the CLI in-process would otherwise turn on its persistent compilation cache
# (jaxfly.compile_cache) for the rest of the worker and write to the user's home directory.
os.environ.setdefault("JAXFLY_COMPILE_CACHE", "off")
# MuJoCo's renderer without a display: EGL (Mesa's on a CPU machine). MuJoCo reads it on import.
os.environ.setdefault("MUJOCO_GL", "egl")

import jax  # noqa: E402
import pytest  # noqa: E402

REPO_ROOT = Path(__file__).resolve().parents[1]
SHARED_DIR = REPO_ROOT.parent / "shared"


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
