"""Compiled programs on disk by what they are built from: a warm sweep traces nothing."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import jax
import numpy as np
import pytest

from jaxfly import compile_cache, program_cache
from jaxfly.dynamics.backends import get_backend
from jaxfly.policy.registry import get_policy
from jaxfly.sim import sweep_loop, vln
from jaxfly.sim.scenarios import get_scenario
from jaxfly.sim.sweep import SweepConfig, run_sweep, sample_problem
from tests.policy_fixtures import shared_raptor_dir

CHECKPOINT = str(shared_raptor_dir() / "raptor_checkpoint.h5")


@pytest.fixture
def cache_dir(tmp_path: Path, monkeypatch) -> Path:
    """A fresh persistent-cache directory as the CLI's ``--compile-cache`` would name it.

    Only what jaxfly reads of it is patched: JAX's own cache (process-wide) stays as it is.
    """
    monkeypatch.setattr(compile_cache, "in_use", lambda: str(tmp_path))
    monkeypatch.delenv(program_cache.ENV, raising=False)  # the test run turns it off
    return tmp_path


def _sweep(**options: object):
    config = {"airframes": 6, "seed": 5, "checkpoint": CHECKPOINT, **options}
    return run_sweep(SweepConfig(**config))


def _same_outcomes(a, b) -> None:
    for name, values in a.episodes.items():
        np.testing.assert_array_equal(values, b.episodes[name], err_msg=name)


def test_a_second_sweep_loads_its_programs_and_flies_the_same(cache_dir: Path) -> None:
    first = _sweep()
    entries = sorted(p.name.split("-")[1] for p in (cache_dir / "programs").glob("*.pkl"))
    assert entries == ["loop", "sampler"]
    second = _sweep()
    assert not first.summary["programs_loaded"]
    assert second.summary["programs_loaded"]
    _same_outcomes(first, second)
    other = _sweep(airframes=7)  # other shapes: other programs, compiled and kept beside
    assert not other.summary["programs_loaded"]
    assert len(list((cache_dir / "programs").glob("*.pkl"))) == 4


def test_an_unreadable_entry_is_compiled_again(cache_dir: Path, capsys) -> None:
    """A garbage entry is compiled again and rewritten, and the new entry loads and runs.

    It is recompiled while JAX's persistent cache (the test run's) holds the programs: an
    executable JAX loaded from its cache would not serialize whole.
    """
    first = _sweep()
    for entry in (cache_dir / "programs").glob("*.pkl"):
        entry.write_bytes(b"not a pickle")
    again = _sweep()
    assert not again.summary["programs_loaded"]
    err = capsys.readouterr().err
    assert "compiling it again" in err
    _same_outcomes(first, again)
    third = _sweep()  # from the entries the recompiling run rewrote, where they ran loaded back
    _same_outcomes(first, third)
    assert third.summary["programs_loaded"] or "not kept" in err


def test_an_entry_that_does_not_run_loaded_back_is_not_kept(cache_dir: Path, capsys) -> None:
    lowered = jax.jit(lambda x: x * 2.0).lower(jax.ShapeDtypeStruct((3,), np.float32))
    compiled = program_cache.compile_fresh(lowered)
    good = [(jax.ShapeDtypeStruct((3,), np.float32),)]
    bad = [(jax.ShapeDtypeStruct((4,), np.float32),)]  # the loaded program refuses these
    assert program_cache.store("double-ok", [compiled], arg_shapes=good)
    assert not program_cache.store("double-bad", [compiled], arg_shapes=bad)
    assert "did not run when loaded back" in capsys.readouterr().err
    assert sorted(p.name for p in (cache_dir / "programs").iterdir()) == ["double-ok.pkl"]
    (loaded,), _ = program_cache.load("double-ok")
    np.testing.assert_array_equal(loaded(np.ones(3, np.float32)), np.full(3, 2.0, np.float32))


def test_nothing_is_kept_without_a_persistent_cache(monkeypatch, tmp_path: Path) -> None:
    monkeypatch.setenv(program_cache.ENV, "off")
    monkeypatch.setattr(compile_cache, "in_use", lambda: str(tmp_path))
    assert program_cache.directory() is None  # switched off on its own
    monkeypatch.delenv(program_cache.ENV)
    monkeypatch.setattr(compile_cache, "in_use", lambda: None)
    assert program_cache.directory() is None
    assert not _sweep().summary["programs_loaded"]
    assert not _sweep().summary["programs_loaded"]


def test_keys_follow_every_static_input_and_the_source(monkeypatch) -> None:
    policy, _ = get_policy("raptor", checkpoint=CHECKPOINT)
    backend, scenario = get_backend("analytic"), get_scenario("recover")
    base = program_cache.key("loop", policy, backend, scenario, 50)
    assert base == program_cache.key("loop", policy, backend, get_scenario("recover"), 50)
    other_config = dataclasses.replace(
        policy, config=dataclasses.replace(policy.config, network="fused")
    )
    variants = [
        program_cache.key("loop", other_config, backend, scenario, 50),
        program_cache.key("loop", policy, backend, get_scenario("step"), 50),
        program_cache.key("loop", policy, backend, scenario, 25),
    ]
    monkeypatch.setattr(program_cache, "source_digest", lambda: "edited")
    variants.append(program_cache.key("loop", policy, backend, scenario, 50))
    assert None not in variants and len({base, *variants}) == 5


def test_code_from_outside_jaxfly_is_never_cached() -> None:
    policy, _ = get_policy("raptor", checkpoint=CHECKPOINT)
    foreign = dataclasses.replace(policy, step=lambda *args: args)  # defined in this test
    with pytest.raises(program_cache.Uncacheable, match="not jaxfly's code"):
        program_cache.describe(foreign)
    assert program_cache.key("loop", foreign) is None
    assert "0x" not in program_cache.describe((policy, get_backend("analytic")))


def test_a_loop_holding_parameter_values_is_never_kept() -> None:
    """MJX's programs hold the first airframe's model values: shapes alone do not name them."""
    policy, shared = get_policy("raptor", checkpoint=CHECKPOINT)
    config = SweepConfig(airframes=2, seed=1)
    scenario = get_scenario(config.scenario)
    airframes, states = sample_problem(config, scenario)
    keys = {}
    for name in ("analytic", "mjx"):
        backend = get_backend(name)
        batch = sweep_loop._batch(policy, shared, backend, airframes, states, "1", "auto")
        keys[name] = sweep_loop._loop_key(batch, policy, backend, scenario, 50, 1)
    assert keys["analytic"] is not None and keys["mjx"] is None


def test_a_second_vln_run_loads_the_batch_programs_and_flies_the_same(cache_dir: Path) -> None:
    cfg = vln.VlnConfig(duration_s=4.0, plan_lanes=2)
    episodes = vln.make_episodes([0, 3])
    vln._cached_program.cache_clear()  # a process's first run of this config
    first = vln.run_vln(cfg, episodes)
    assert len(list((cache_dir / "programs").glob("vln-*.pkl"))) == 1
    vln._cached_program.cache_clear()  # as a new process would: nothing compiled in memory
    second = vln.run_vln(cfg, episodes)
    assert not first["programs_loaded"] and second["programs_loaded"]
    assert vln.records(first) == vln.records(second)
    longer = vln._program(dataclasses.replace(cfg, duration_s=6.0))  # the same programs
    longer.compiled(episodes, vln._normalised(None))
    assert longer.loaded(episodes, vln._normalised(None))
    assert len(list((cache_dir / "programs").glob("vln-*.pkl"))) == 1
