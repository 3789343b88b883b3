"""The onboard runtime's own pieces: replayable recordings, the run log, the stand-off."""

import math
import time
from pathlib import Path

import numpy as np
import pytest

from jaxfly.grounding.backends import make_backend
from jaxfly.grounding.replay_server import ReplayServer, ScriptedReply
from jaxfly.hw.onboard.camera import (
    Frame,
    FrameRecorder,
    ReplayCamera,
    SimCamera,
    default_scene,
    open_camera,
)
from jaxfly.hw.onboard.grounding_stage import GroundingConfig, GroundingStage, standoff
from jaxfly.hw.onboard.planner_stage import PlannerStage
from jaxfly.hw.onboard.runlog import RunLog, read_log
from jaxfly.planner.occupancy import is_occupied
from jaxfly.world.camera import camera_extrinsic, from_pinhole, make_camera_pose


def _frame(rng: np.random.Generator, t: float) -> Frame:

    rgb = rng.integers(0, 256, (24, 32, 3), dtype=np.uint8)
    depth = rng.uniform(0.3, 5.0, (24, 32)).astype(np.float32)
    depth[0, :5] = np.nan  # no data
    seg = rng.random((24, 32)) < 0.2
    return Frame(
        t, rgb, depth, from_pinhole(rgb.shape[1], rgb.shape[0], 30.5, 30.5, 15.5, 11.5), seg
    )


def test_recording_replays_frame_for_frame(tmp_path: Path) -> None:
    rng = np.random.default_rng(0)
    frames = [_frame(rng, 10.0 + 0.1 * k) for k in range(3)]
    recorder = FrameRecorder(tmp_path)
    for f in frames:
        recorder.write(f)
    recorder.close()
    replay = ReplayCamera(tmp_path, realtime=False)
    for f in frames:
        got = replay.read()
        np.testing.assert_array_equal(got.rgb, f.rgb)  # lossless PNG
        # 16-bit millimetres: half a unit of rounding; no-data stays no-data.
        np.testing.assert_allclose(got.depth, f.depth, atol=0.5e-3 + 1e-6)
        np.testing.assert_array_equal(np.isnan(got.depth), np.isnan(f.depth))
        np.testing.assert_array_equal(got.segmentation, f.segmentation)
        assert float(got.intrinsics.fy) == pytest.approx(30.5)
    assert replay.read() is None  # end of the recording


def test_replay_errors_are_actionable(tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError, match="frames.jsonl"):
        ReplayCamera(tmp_path)
    (tmp_path / "frames.jsonl").write_text('{"t": 0, "rgb": "a.png"}\n')
    with pytest.raises(ValueError, match="line 1"):
        ReplayCamera(tmp_path)
    with pytest.raises(ValueError, match="sim, realsense or replay:DIR"):
        open_camera("webcam", lambda: (np.zeros(3), np.array([1.0, 0, 0, 0])))


def test_realsense_without_pyrealsense2_says_how_to_install() -> None:
    try:
        import pyrealsense2  # noqa: F401
    except ImportError:
        with pytest.raises(ValueError, match="pip install pyrealsense2"):
            open_camera("realsense", lambda: (np.zeros(3), np.array([1.0, 0, 0, 0])))
    else:
        pytest.skip("pyrealsense2 is installed: the error path cannot be reached")


def test_run_log_is_json_lines_without_nan(tmp_path: Path) -> None:
    log = RunLog(tmp_path / "run.jsonl")
    log.record("grounding", "ok", stage="ok", confidence=math.nan, goal=np.array([1.0, 2.0, 3.0]))
    log.record("bridge", "link_lost", detail="0.31 s")
    log.close()
    records = read_log(tmp_path / "run.jsonl")
    assert [r["stage"] for r in records] == ["grounding", "bridge"]
    assert records[0]["stage_"] == "ok" and records[0]["confidence"] is None
    assert records[0]["goal"] == [1.0, 2.0, 3.0]
    assert log.counts == {"grounding": 1, "bridge": 1}


def test_standoff_pulls_back_horizontally_and_never_past_the_camera() -> None:
    goal = standoff(np.array([3.0, 4.0, 1.2]), np.array([0.0, 0.0, 1.0]), 1.0)
    np.testing.assert_allclose(goal, [2.4, 3.2, 1.2])  # 5 m away -> 4 m, height kept
    near = standoff(np.array([0.3, 0.0, 1.0]), np.array([0.0, 0.0, 1.0]), 1.0)
    np.testing.assert_allclose(near, [0.0, 0.0, 1.0])


def test_sim_camera_and_grounding_stage_find_the_referent() -> None:

    position, quaternion = np.array([0.0, 0.0, 1.0]), np.array([1.0, 0.0, 0.0, 0.0])
    camera = SimCamera(lambda: (position, quaternion), defects=False)
    frame = camera.read()
    assert frame.rgb.shape == (240, 320, 3) and frame.segmentation.any()
    # The first query compiles the projection, seconds after the frame: not a stale answer here.
    config = GroundingConfig(standoff_m=0.6, seed=3, max_age_s=60.0)
    stage = GroundingStage(make_backend("oracle"), config)
    pose = make_camera_pose(position, quaternion, *camera_extrinsic())
    referent_xy = np.asarray(default_scene().cylinders[0, :2])  # the bin
    for _ in range(30):  # the oracle reports the present referent not visible ~half the time
        result, raw = stage.query(camera.read(), pose)  # a fresh frame: answers must not be stale
        if raw.valid:
            break
    assert raw.valid, raw.reason
    # The raw goal is the cell centre's ray at the cell's median depth: near the bin, not on its
    # axis (a 3 x 3 cell of 320 x 240 spans ~0.8 m at 2.4 m).
    offset = np.hypot(raw.goal[0] - referent_xy[0], raw.goal[1] - referent_xy[1])
    assert offset < 0.6
    # The stand-off pulls it 0.6 m back towards the camera, keeping its height.
    pulled = np.subtract(raw.goal[:2], result.goal[:2])
    assert np.linalg.norm(pulled) == pytest.approx(0.6, abs=1e-6)
    assert result.goal[2] == raw.goal[2]


def test_rerun_recording_holds_the_logged_entities(tmp_path: Path) -> None:
    rrd = tmp_path / "run.rrd"
    log = RunLog(tmp_path / "run.jsonl", rrd)
    log.points("world/vehicle", [0.0, 0.0, 1.0])
    log.points("world/setpoint", [[0.5, 0.0, 1.0]])
    log.image("camera/rgb", np.zeros((24, 32, 3), np.uint8))
    log.record("runtime", "start")
    log.close()
    data = rrd.read_bytes()
    assert data[:4] == b"RRF2"  # rerun's file format
    for entity in (b"world/vehicle", b"world/setpoint", b"camera/rgb"):
        assert entity in data
    assert read_log(tmp_path / "run.jsonl")[0]["stage"] == "runtime"


def test_an_answer_older_than_max_age_is_no_goal() -> None:

    reply = ScriptedReply(content='{"region": "center", "confidence": 0.9}', delay_s=0.4)
    with ReplayServer([reply]) as server, make_backend("openai", url=server.openai_url) as vlm:
        warm_up = GroundingStage(vlm, GroundingConfig())
        warm_up.query(_frame(np.random.default_rng(0), 0.0), make_camera_pose())  # compiles
        results = {}
        for max_age_s in (3.0, 0.3):  # the VLM answers 0.4 s after the frame
            stage = GroundingStage(vlm, GroundingConfig(max_age_s=max_age_s))
            frame = _frame(np.random.default_rng(0), time.monotonic())
            results[max_age_s] = stage.query(frame, make_camera_pose())
    fresh, _ = results[3.0]
    assert fresh.stage == "ok" and fresh.valid and fresh.goal is not None
    stale, raw = results[0.3]
    assert stale is raw and not stale.valid and stale.goal is None
    assert stale.stage == "backend" and stale.reason.startswith("stale answer: its frame is 0.4")


def test_planner_stage_fuses_sim_frames_and_keeps_its_map_on_a_lost_pose() -> None:

    position, quaternion = np.array([0.0, 0.0, 1.0]), np.array([1.0, 0.0, 0.0, 0.0])
    camera = SimCamera(lambda: (position, quaternion), defects=False)
    stage = PlannerStage(position, 0.0)  # jits lazily: only the fusion compiles here
    for _ in range(6):  # EGO's log-odds: six hits take an unknown voxel past "occupied"
        stage.fuse(camera.read(), make_camera_pose(position, quaternion, *camera_extrinsic()))
    bin_x, bin_y, bin_r = np.asarray(default_scene().cylinders[0, :3], np.float64)
    inside_face = [bin_x - bin_r + 0.05, bin_y, 0.4]  # just behind the face the camera sees
    on_the_way = [1.0, 0.2, 0.8]  # between the camera and the bin
    occupied = np.asarray(is_occupied(stage.grid, np.array([inside_face, on_the_way])))
    assert occupied.tolist() == [True, False]
    before = stage.grid
    lost = make_camera_pose([np.nan, 0.0, 1.0], quaternion, *camera_extrinsic())
    stage.fuse(camera.read(), lost)  # a lost odometry fix: the frame is not fused
    np.testing.assert_array_equal(stage.grid.occupied, before.occupied)
