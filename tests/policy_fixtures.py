"""Helpers shared by the policy and sweep tests (not a conftest: the lead owns that)."""

from __future__ import annotations

import functools
from pathlib import Path

import pytest

from jaxfly.policy import raptor


def shared_raptor_dir() -> Path:
    """``shared/raptor`` of the project, or skip with the reason.

    ``Path(__file__).resolve().parents[2] / "shared" / "raptor"`` is the location for a checkout
    whose parent folder also holds ``shared/``; from a checkout one level deeper the same folder
    is one ancestor further up, so every ancestor is tried in turn, nearest first.
    """
    here = Path(__file__).resolve()
    candidates = [here.parents[2] / "shared" / "raptor"]
    candidates += [parent / "shared" / "raptor" for parent in here.parents]
    for candidate in candidates:
        if (candidate / "raptor_checkpoint.h5").is_file():
            return candidate
    pytest.skip(
        f"shared/raptor with the official RAPTOR test vectors not found (looked at "
        f"{candidates[0]} and every ancestor of {here.parent})"
    )


@functools.cache
def raptor_params() -> dict:
    """RAPTOR's flax variables from the shared checkpoint (loaded once per session)."""
    return raptor.load_params(shared_raptor_dir() / "raptor_checkpoint.h5")
