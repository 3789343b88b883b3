"""The command line: help, registry and user errors (the heavy commands have their own tests)."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from jaxfly.cli import COMMANDS, main


def _run(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "jaxfly", *args], capture_output=True, text=True, timeout=300
    )


def test_help_lists_every_command():
    result = _run("--help")
    assert result.returncode == 0
    for name in COMMANDS:
        assert name in result.stdout


def test_bench_sim_help():
    result = _run("bench", "sim", "--help")
    assert result.returncode == 0
    assert "--batch" in result.stdout and "--json" in result.stdout


def test_unknown_backend_is_a_clear_error(capsys):
    code = main(["bench", "sim", "--backend", "bullet", "--batch", "1"])
    assert code == 2
    assert "unknown backend(s) ['bullet']" in capsys.readouterr().err


def test_bench_sim_writes_the_report(tmp_path):
    out = tmp_path / "sim.json"
    code = main(
        [
            "bench",
            "sim",
            "--backend",
            "analytic",
            "--batch",
            "2",
            "--steps",
            "5",
            "--min-seconds",
            "0.01",
            "--json",
            str(out),
        ]
    )
    assert code == 0
    report = json.loads(out.read_text())
    assert report["device"].startswith("cpu")
    assert report["compile_cache"] is None  # tests run with JAXFLY_COMPILE_CACHE=off (conftest)
    (row,) = report["rows"]
    assert row["backend"] == "analytic" and row["batch"] == 2
    assert row["env_steps_per_s"] > 0 and row["compile_s"] > 0 and row["step_latency_us"] > 0
    assert set(row) >= {"backend", "batch", "env_steps_per_s", "step_latency_us", "compile_s"}


@pytest.mark.parametrize("batch", ["0", "x", ""])
def test_bad_batch_is_a_clear_error(batch, capsys):
    assert main(["bench", "sim", "--backend", "analytic", "--batch", batch]) == 2
    assert "error" in capsys.readouterr().err
