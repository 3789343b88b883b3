"""``--devices all``: the airframe axis sharded over 8 (virtual CPU) devices gives the same results."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]

SCRIPT = textwrap.dedent(
    """
    import jax, numpy as np
    from jaxfly.sim.sweep import SweepConfig, run_sweep
    assert len(jax.devices()) == 8, jax.devices()
    common = dict(policy="cascade", scenario="recover", airframes=13, initial_states=2, seed=4)
    one = run_sweep(SweepConfig(devices="1", **common))
    many = run_sweep(SweepConfig(devices="all", **common))
    assert one.n_devices == 1 and many.n_devices == 8
    for key in one.episodes:
        np.testing.assert_array_equal(one.episodes[key], many.episodes[key], err_msg=key)
    for key in ("success_rate", "crash_rate", "pos_err_median_m", "track_err_mean_m"):
        assert one.summary[key] == many.summary[key], key
    print("IDENTICAL", one.summary["success_rate"])
    """
)


def test_sharded_sweep_equals_single_device_sweep() -> None:
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=8",
               JAX_PLATFORMS="cpu", PYTHONPATH=str(REPO))
    proc = subprocess.run([sys.executable, "-c", SCRIPT], cwd=REPO, env=env, capture_output=True,
                          text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-4000:]
    assert "IDENTICAL" in proc.stdout
