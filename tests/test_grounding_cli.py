"""``jaxfly ground`` and ``jaxfly bench ground`` through the real CLI entry point."""

from __future__ import annotations

import json
import re
import signal
import subprocess
import sys
import time

import cv2
import numpy as np
import pytest

import jaxfly.cli as cli
from jaxfly.grounding.backend_types import GroundingRequest
from jaxfly.grounding.backends import make_backend
from jaxfly.grounding.grid import GRID_MODES, cell_names
from jaxfly.grounding.imageio import check_rgb, encode_jpeg, load_depth, load_rgb, save_depth_png
from jaxfly.grounding.oracle import true_cell
from jaxfly.grounding.replay_server import ReplayServer, ScriptedReply, closed_port
from tests.grounding_fixtures import bin_frame


@pytest.fixture(scope="module")
def frame_files(tmp_path_factory):
    root = tmp_path_factory.mktemp("frame")
    rgb, depth, label, intr, _ = bin_frame()
    cv2.imwrite(str(root / "rgb.png"), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
    save_depth_png(root / "depth.png", np.where(depth <= 3.0, depth, 0.0))
    np.save(root / "depth.npy", np.where(depth <= 3.0, depth, 0.0).astype(np.float32))
    cv2.imwrite(str(root / "mask.png"), (label == 0).astype(np.uint8) * 255)
    cell = int(true_cell(label == 0, GRID_MODES["3x3"])[0])
    intrinsics = f"{float(intr.fx)},{float(intr.fy)},{float(intr.cx)},{float(intr.cy)}"
    return root, cell, intrinsics


def _ground(capsys, root, *extra):
    argv = [
        "ground",
        "--image",
        str(root / "rgb.png"),
        "--depth",
        str(root / "depth.png"),
        "--instruction",
        "go to the trash bin",
        *extra,
    ]
    code = cli.main(argv)
    return code, capsys.readouterr()


def test_depth_png_round_trip_keeps_millimetres_and_invalid(tmp_path):
    depth = np.array([[0.0, 1.2345], [np.nan, 2.0]], np.float32)
    save_depth_png(tmp_path / "d.png", depth)
    raw = cv2.imread(str(tmp_path / "d.png"), cv2.IMREAD_UNCHANGED)
    assert raw.dtype == np.uint16 and raw.tolist() == [[0, 1234], [0, 2000]]
    back = load_depth(tmp_path / "d.png")
    assert np.isnan(back[0, 0]) and np.isnan(back[1, 0]) and back[1, 1] == pytest.approx(2.0)


def test_ground_json_against_a_replay_server(capsys, frame_files):
    root, cell, intrinsics = frame_files
    reply = json.dumps({"region": cell_names(GRID_MODES["3x3"])[cell], "confidence": 0.8})
    with ReplayServer([ScriptedReply(content=reply)]) as server:
        code, out = _ground(
            capsys,
            root,
            "--url",
            server.openai_url,
            "--json",
            "--intrinsics",
            intrinsics,
            "--pose",
            "0,0,1,1,0,0,0",
            "--camera-pitch-deg",
            "15",
        )
    assert code == 0, out.err
    result = json.loads(out.out)
    assert {"region", "confidence", "valid", "reason", "goal"} <= set(result)
    assert result["valid"] and result["cell"] == cell and result["confidence"] == 0.8
    assert np.hypot(result["goal"][0] - 2.5, result["goal"][1]) < 0.45
    assert result["timings"]["ttft"] is not None


def test_ground_text_output_and_default_pose(capsys, frame_files):
    root, _, _ = frame_files
    with ReplayServer([ScriptedReply(content='{"region":"center","confidence":0.9}')]) as server:
        code, out = _ground(capsys, root, "--url", server.openai_url)
    assert code == 0, out.err
    assert "region      center (cell 4)" in out.out and "goal" in out.out
    assert "ttft" in out.out
    # No --pose: camera at the origin looking along +x, so the goal is ahead on the x axis.
    with ReplayServer([ScriptedReply(content='{"region":"center","confidence":0.9}')]) as server:
        code, out = _ground(capsys, root, "--url", server.openai_url, "--json")
    goal = json.loads(out.out)["goal"]
    assert goal[0] > 1.0 and abs(goal[1]) < 0.3 and abs(goal[2]) <= 0.3 + 1e-6


def test_ground_reports_failures_with_exit_1(capsys, frame_files):
    root, _, _ = frame_files
    code, out = _ground(capsys, root, "--url", f"http://127.0.0.1:{closed_port()}/v1", "--json")
    result = json.loads(out.out)
    assert code == 1 and result["stage"] == "backend" and result["goal"] is None
    with ReplayServer([ScriptedReply(content='{"region":"not_visible","confidence":0.7}')]) as s:
        code, out = _ground(capsys, root, "--url", s.url, "--json", "--backend", "ollama")
    assert code == 1 and json.loads(out.out)["stage"] == "not_visible"


def test_ground_oracle_with_npy_depth(capsys, frame_files):
    root, cell, intrinsics = frame_files
    argv = [
        "ground",
        "--image",
        str(root / "rgb.png"),
        "--depth",
        str(root / "depth.npy"),
        "--instruction",
        "go to the trash bin",
        "--backend",
        "oracle",
        "--segmentation",
        str(root / "mask.png"),
        "--json",
        "--seed",
        "0",
    ]
    code = cli.main(argv)
    result = json.loads(capsys.readouterr().out)
    # The oracle may say "not visible" (Table IV); whatever it says is a contract answer.
    assert result["stage"] in ("ok", "not_visible") and code == (0 if result["valid"] else 1)


@pytest.mark.parametrize(
    "extra, message",
    [
        (["--pose", "1,2,3"], "--pose needs 7"),
        (["--intrinsics", "a,b,c,d"], "--intrinsics needs 4"),
        (["--backend", "oracle"], "--segmentation"),
        (["--depth-min", "2", "--depth-max", "1"], "depth_min"),
    ],
)
def test_user_errors_exit_2_with_a_message(capsys, frame_files, extra, message):
    root, _, _ = frame_files
    code, out = _ground(capsys, root, *extra)
    assert code == 2 and message in out.err and "Traceback" not in out.err


def test_missing_file_is_a_user_error(capsys, tmp_path):
    code = cli.main(
        ["ground", "--image", str(tmp_path / "none.png"), "--depth", "x.png", "--instruction", "go"]
    )
    assert code == 2 and "no image" in capsys.readouterr().err


def test_bench_ground_runs_and_writes_json(capsys, tmp_path):
    out = tmp_path / "bench.json"
    argv = "bench ground --queries 5 --width 160 --height 120 --vlm-queries 3"
    code = cli.main([*argv.split(), "--replay-ttft-ms", "50", "--json", str(out)])
    assert code == 0
    report = json.loads(out.read_text())
    assert report["all_replies_ok"] and report["queries"] == 5
    stages = {"encode", "parse_strict", "project", "project_numpy_ref", "http_loopback"}
    assert stages | {"supervisor_step"} <= set(report["stages"])
    assert report["pipeline_ms_median"] > 0 and "pipeline without model" in capsys.readouterr().out
    vlm = report["vlm_timing"]  # the timing machinery recovers the scripted 50 ms prefill
    assert vlm["ok"] == 3 and 0.05 <= vlm["ttft"]["median_s"] < vlm["total"]["median_s"]


def test_image_files_that_cannot_be_used_say_why(tmp_path):
    with pytest.raises(FileNotFoundError, match="no image at"):
        load_rgb(tmp_path / "missing.png")
    with pytest.raises(FileNotFoundError, match="no depth image at"):
        load_depth(tmp_path / "missing.png")
    text = tmp_path / "notes.png"
    text.write_text("not an image")
    with pytest.raises(ValueError, match="not an image OpenCV can read"):
        load_rgb(text)
    with pytest.raises(ValueError, match="not an image OpenCV can read"):
        load_depth(text)
    eight_bit = tmp_path / "depth8.png"
    cv2.imwrite(str(eight_bit), np.full((4, 6), 7, np.uint8))
    with pytest.raises(ValueError, match="16-bit single channel"):
        load_depth(eight_bit)
    cube = tmp_path / "depth.npy"
    np.save(cube, np.ones((2, 4, 6), np.float32))
    with pytest.raises(ValueError, match="must be 2-D metres"):
        load_depth(cube)
    with pytest.raises(ValueError, match=r"\(H, W, 3\) uint8"):
        check_rgb(np.zeros((4, 6, 3), np.float32))
    # A strong reduction (INTER_AREA) keeps the aspect ratio: 640 x 480 to 160 x 120.
    jpeg = encode_jpeg(np.zeros((480, 640, 3), np.uint8), max_side=160)
    small = cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_COLOR)
    assert small.shape == (120, 160, 3)


def test_replay_server_command_serves_its_replies_in_turn() -> None:
    # README: `python -m jaxfly.grounding.replay_server` stands in for a VLM without weights.
    replies = ['{"region": "top-left", "confidence": 0.4}', '{"region": "not visible"}']
    argv = [sys.executable, "-m", "jaxfly.grounding.replay_server", "--port", "0"]
    argv += ["--delay", "0.05"] + [arg for reply in replies for arg in ("--reply", reply)]
    server = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        banner = server.stdout.readline()  # printed once the socket is bound
        found = re.search(r"at (http://127\.0\.0\.1:\d+/v1) ", banner)
        assert found, banner
        request = GroundingRequest(image=np.zeros((48, 64, 3), np.uint8), instruction="the bin")
        with make_backend("openai", url=found.group(1)) as backend:
            texts = [backend.query(request).text for _ in range(3)]
        assert texts == [*replies, replies[0]]  # cycled
    finally:
        server.send_signal(signal.SIGINT)  # Ctrl-C: stops serving and exits 0
        code = server.wait(timeout=10)
    assert code == 0, server.stderr.read()


def test_ground_json_prints_json_with_non_finite_numbers_as_null(capsys, frame_files):
    # A reply whose confidence overflows to infinity, and server timings that are NaN.
    content = json.dumps('{"region": "center", "confidence": 1e999}')
    timings = '"timings": {"prompt_ms": NaN}'  # Python's json writes NaN, llama.cpp could too
    body = f'{{"choices": [{{"message": {{"content": {content}}}}}], {timings}}}'
    with ReplayServer([ScriptedReply(raw_body=body.encode())]) as server:
        code, out = _ground(capsys, frame_files[0], "--url", server.openai_url, "--no-stream",
                            "--json")  # fmt: skip
    assert code == 1, out.err
    result = json.loads(out.out)  # strict JSON: no NaN or Infinity tokens
    assert result["stage"] == "parse" and "not finite" in result["reason"]
    assert result["confidence"] is None and result["server_timings"]["prompt_ms"] is None
    assert sorted(result["nonfinite"]) == ["confidence was inf", "server_timings.prompt_ms was nan"]


def test_ground_timeout_bounds_a_trickled_body(capsys, frame_files):
    # A plain JSON body a byte every 50 ms (~5 s in all): each wait is short, the whole is not.
    body = json.dumps({"choices": [{"message": {"content": '{"region": "center"}'}}]}).encode()
    trickle = ScriptedReply(raw_body=body, trickle_bytes=1, token_delay_s=0.05)
    with ReplayServer([trickle]) as server:
        t0 = time.perf_counter()
        code, out = _ground(capsys, frame_files[0], "--url", server.openai_url, "--no-stream",
                            "--timeout", "1.5", "--json")  # fmt: skip
        waited = time.perf_counter() - t0
    result = json.loads(out.out)
    assert code == 1 and result["stage"] == "backend" and "timeout after 1.5 s" in result["reason"]
    assert result["goal"] is None and waited < 1.5 + 1.0  # the deadline plus loading the frame
