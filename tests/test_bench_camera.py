"""``jaxfly bench camera``: JAX frames/s against MuJoCo's mj_multiRay on the same rays, as JSON."""

from __future__ import annotations

import json

import pytest

from jaxfly.cli import main

ROW_KEYS = {"batch", "chunk", "resolution", "frames_per_s", "rays_per_s_per_core"}
ROW_KEYS |= {"mj_multiray_rays_per_s_per_core", "ratio_vs_mj_multiray", "compile_s", "cores"}


def test_the_bench_writes_a_row_per_batch_and_resolution_with_its_ratio(tmp_path):
    out = tmp_path / "camera.json"
    argv = ["bench", "camera", "--batch", "1,3", "--resolution", "32x24", "--chunk", "2"]
    argv += ["--min-seconds", "0.05", "--reference-rays", "2000", "--max-pixels", "2000"]
    assert main([*argv, "--json", str(out)]) == 0
    report = json.loads(out.read_text())
    assert report["benchmark"] == "camera" and report["device"].startswith("cpu")
    # 3 cameras of 32 x 24 are 2,304 pixels, over --max-pixels: that row is skipped and named.
    assert report["skipped"] == [{"batch": 3, "resolution": "32x24"}]
    (row,) = report["rows"]
    assert ROW_KEYS <= set(row) and row["batch"] == 1 and row["resolution"] == "32x24"
    assert row["chunk"] == 1  # never more cameras per chunk than the batch has
    assert row["frames_per_s"] > 0 and row["mj_multiray_rays_per_s_per_core"] > 0
    per_core = row["frames_per_s"] * 32 * 24 / row["cores"]
    assert row["rays_per_s_per_core"] == pytest.approx(per_core)
    assert row["ratio_vs_mj_multiray"] == pytest.approx(
        per_core / row["mj_multiray_rays_per_s_per_core"]
    )


def test_a_malformed_resolution_is_a_clear_error(capsys):
    assert main(["bench", "camera", "--batch", "1", "--resolution", "160by120"]) == 2
    assert "--resolution items are WxH, e.g. 160x120" in capsys.readouterr().err
