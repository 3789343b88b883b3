"""The CLI's persistent compilation cache (``jaxfly.compile_cache``)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from jaxfly import compile_cache
from jaxfly.cli import main

# Counts JAX's cache events in a fresh process that runs the CLI (the cache is per process).
_COUNTING_CLI = """
import sys, jax
events = {}
jax.monitoring.register_event_listener(
    lambda name, **_: events.__setitem__(name, events.get(name, 0) + 1))
from jaxfly.cli import main
code = main(sys.argv[1:])
print("HITS", events.get("/jax/compilation_cache/cache_hits", 0),
      "MISSES", events.get("/jax/compilation_cache/cache_misses", 0))
raise SystemExit(code)
"""


def test_resolve_reads_the_option_then_the_environment(tmp_path: Path) -> None:
    assert compile_cache.resolve(None, {}) == Path("~/.cache/jaxfly/xla").expanduser()
    assert compile_cache.resolve(None, {compile_cache.ENV: str(tmp_path)}) == tmp_path
    assert compile_cache.resolve(None, {compile_cache.ENV: " OFF "}) is None
    for off in ("off", "none", "0", "false", "no"):
        assert compile_cache.resolve(off, {compile_cache.ENV: str(tmp_path)}) is None
    # The option wins over the environment.
    assert compile_cache.resolve(str(tmp_path / "a"), {compile_cache.ENV: "off"}) == tmp_path / "a"
    assert compile_cache.resolve("~/x", {}) == Path("~/x").expanduser()


def test_enable_rejects_a_directory_it_cannot_create(tmp_path: Path) -> None:
    blocker = tmp_path / "a_file"
    blocker.write_text("")
    with pytest.raises(ValueError, match="--compile-cache DIR or off"):
        compile_cache.enable(blocker / "cache")
    assert compile_cache.enable(None) is None


def test_only_a_named_directory_that_fails_is_an_error(tmp_path: Path, monkeypatch, capsys) -> None:
    blocker = tmp_path / "a_file"
    blocker.write_text("")
    monkeypatch.setattr(compile_cache, "DEFAULT_DIR", blocker / "cache")
    # The default directory: a warning, and no cache.
    assert compile_cache.configure(None, env={}) is None
    assert "running without it" in capsys.readouterr().err
    # Named by the environment: an error.
    with pytest.raises(ValueError, match="JAXFLY_COMPILE_CACHE"):
        compile_cache.configure(None, env={compile_cache.ENV: str(blocker / "cache")})
    assert compile_cache.configure("off", env={}) is None


def test_a_second_cli_run_loads_its_programs_from_the_cache(tmp_path: Path) -> None:
    cache = tmp_path / "xla"
    argv = ["--compile-cache", str(cache), "--compile-cache-min-s", "0", "bench", "sim"]
    argv += ["--backend", "analytic", "--batch", "2", "--steps", "2", "--min-seconds", "0.01"]
    argv += ["--json", str(tmp_path / "sim.json")]

    def run() -> tuple[int, int]:
        done = subprocess.run(
            [sys.executable, "-c", _COUNTING_CLI, *argv],
            capture_output=True,
            text=True,
            timeout=300,
            check=False,
        )
        assert done.returncode == 0, done.stderr[-2000:]
        words = done.stdout.split()
        return int(words[words.index("HITS") + 1]), int(words[words.index("MISSES") + 1])

    hits, misses = run()
    assert hits == 0 and misses > 0
    written = sorted(p.name for p in cache.iterdir())
    assert len(written) == misses  # with no minimum compile time, every program is kept
    # The report says its first call's time may be a load (warm cache), not a compile.
    assert json.loads((tmp_path / "sim.json").read_text())["compile_cache"] == str(cache)
    # The same command in a new process compiles nothing: each program is read back.
    assert run() == (misses, 0)
    assert sorted(p.name for p in cache.iterdir()) == written


def test_cli_reports_an_unusable_cache_directory(tmp_path: Path, capsys) -> None:

    blocker = tmp_path / "a_file"
    blocker.write_text("")
    argv = ["--compile-cache", str(blocker / "cache"), "bench", "sim", "--backend", "analytic"]
    assert main(argv) == 2
    assert "compilation cache" in capsys.readouterr().err
