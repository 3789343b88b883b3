"""The command line: help, registry and user errors (the heavy commands have their own tests)."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

from jaxfly import compile_cache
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
    # mjx takes the analytic row's code path (its layout is batch-first: vmap_step, which
    # tests/test_dynamics_mjx.py checks), for ~45 s of compiling here; l2f is the reference.
    argv = ["bench", "sim", "--backend", "analytic,l2f", "--batch", "2", "--steps", "5"]
    assert main([*argv, "--min-seconds", "0.01", "--json", str(out)]) == 0
    report = json.loads(out.read_text())
    assert report["device"].startswith("cpu")
    # JAXFLY_COMPILE_CACHE=off leaves the CLI's own cache off; the report names the one in use:
    # the test run's (tests/conftest.py), or none.
    run_cache = compile_cache.resolve(os.environ["JAXFLY_TEST_COMPILE_CACHE"])
    assert report["compile_cache"] == (str(run_cache) if run_cache else None)
    rows = {row["backend"]: row for row in report["rows"]}
    assert set(rows) == {"analytic", "l2f"}
    for row in rows.values():
        assert set(row) >= {"backend", "batch", "env_steps_per_s", "step_latency_us", "vs_l2f"}
        assert row["batch"] == 2 and row["env_steps_per_s"] > 0 and row["step_latency_us"] > 0
    assert rows["analytic"]["compile_s"] > 0  # compared with l2f's rate in the same run:
    ratio = rows["analytic"]["env_steps_per_s"] / rows["l2f"]["env_steps_per_s"]
    assert rows["analytic"]["vs_l2f"] == pytest.approx(ratio)
    assert rows["l2f"]["vs_l2f"] == pytest.approx(1.0)


@pytest.mark.parametrize("batch", ["0", "x", ""])
def test_bad_batch_is_a_clear_error(batch, capsys):
    assert main(["bench", "sim", "--backend", "analytic", "--batch", batch]) == 2
    assert "error" in capsys.readouterr().err
