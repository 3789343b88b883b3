"""``--devices all`` and ``--distributed``: sharded sweeps give the single-device results.

XLA compiles a 2-airframe shard and a 13-airframe batch into differently vectorised CPU code, so
float metrics agree to float32 rounding rather than bit for bit; every discrete outcome (crash,
NaN, success) and the summary rates must be identical.
"""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
import textwrap
from pathlib import Path

import jax
import numpy as np
import pytest

from jaxfly.cli import main
from jaxfly.sim.sharding import resolve_devices
from tests.policy_fixtures import shared_raptor_dir

REPO = Path(__file__).resolve().parents[1]

SCRIPT = textwrap.dedent(
    """
    import sys
    import jax, numpy as np
    from jaxfly.sim.sweep import SweepConfig, run_sweep
    assert len(jax.devices()) == 8, jax.devices()
    common = dict(policy="raptor", scenario="recover", airframes=13, initial_states=2, seed=4,
                  checkpoint=sys.argv[1])
    one = run_sweep(SweepConfig(devices="1", **common))
    many = run_sweep(SweepConfig(devices="all", **common))
    assert one.n_devices == 1 and many.n_devices == 8
    assert one.episodes["crashed"].shape == (13, 2)
    for key in ("crashed", "nonfinite"):
        np.testing.assert_array_equal(one.episodes[key], many.episodes[key], err_msg=key)
    np.testing.assert_array_equal(one.success, many.success)
    for key in ("crash_time_s", "final_error_m", "track_error_m", "max_error_m"):
        np.testing.assert_allclose(one.episodes[key], many.episodes[key], rtol=1e-4, atol=1e-6,
                                   err_msg=key)
    for key in ("success_rate", "crash_rate"):
        assert one.summary[key] == many.summary[key], key
    print("SAME", one.summary["success_rate"])
    """
)


def test_sharded_sweep_equals_single_device_sweep() -> None:
    checkpoint = shared_raptor_dir() / "raptor_checkpoint.h5"
    env = dict(
        os.environ,
        XLA_FLAGS="--xla_force_host_platform_device_count=8",
        JAX_PLATFORMS="cpu",
        PYTHONPATH=str(REPO),
    )
    proc = subprocess.run(
        [sys.executable, "-c", SCRIPT, str(checkpoint)],
        cwd=REPO,
        env=env,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert proc.returncode == 0, proc.stderr[-4000:]
    assert "SAME" in proc.stdout


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_two_process_distributed_sweep_matches_one_process(tmp_path) -> None:
    """``--distributed``: 2 processes x 2 CPU devices over loopback == one plain process."""
    checkpoint = str(shared_raptor_dir() / "raptor_checkpoint.h5")
    common = [
        "sweep",
        "--airframes",
        "10",
        "--seed",
        "2",
        "--checkpoint",
        checkpoint,
        "--no-progress",
    ]
    env = dict(
        os.environ,
        XLA_FLAGS="--xla_force_host_platform_device_count=2",
        JAX_PLATFORMS="cpu",
        PYTHONPATH=str(REPO),
    )
    port = _free_port()
    procs = [
        subprocess.Popen(
            [
                sys.executable,
                "-m",
                "jaxfly",
                *common,
                "--out",
                str(tmp_path / "multi"),
                "--devices",
                "all",
                "--distributed",
                "--coordinator",
                f"127.0.0.1:{port}",
                "--num-processes",
                "2",
                "--process-id",
                str(i),
            ],
            cwd=REPO,
            env=env,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        for i in range(2)
    ]
    outputs = [p.communicate(timeout=600) for p in procs]
    for proc, (_, err) in zip(procs, outputs, strict=True):
        assert proc.returncode == 0, err[-4000:]
    assert main([*common, "--out", str(tmp_path / "single")]) == 0
    multi = json.loads((tmp_path / "multi" / "summary.json").read_text())
    single = json.loads((tmp_path / "single" / "summary.json").read_text())
    for key in ("success_rate", "crash_rate", "airframes", "seed"):
        assert multi[key] == single[key], key
    assert abs(multi["pos_err_median_m"] - single["pos_err_median_m"]) < 1e-5
    csv_multi = np.genfromtxt(tmp_path / "multi" / "airframes.csv", delimiter=",", names=True)
    csv_single = np.genfromtxt(tmp_path / "single" / "airframes.csv", delimiter=",", names=True)
    np.testing.assert_array_equal(csv_multi["mass_kg"], csv_single["mass_kg"])
    np.testing.assert_array_equal(csv_multi["success_rate"], csv_single["success_rate"])


def test_device_specs_resolve_or_say_what_exists() -> None:

    assert resolve_devices("all") == jax.devices()
    assert resolve_devices("1") == jax.devices()[:1]
    with pytest.raises(ValueError, match="'all' or a positive integer, got 'two'"):
        resolve_devices("two")
    with pytest.raises(ValueError, match=r"--devices 99: only \d+ cpu device\(s\) available"):
        resolve_devices("99")
