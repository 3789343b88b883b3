"""``jaxfly onboard``: the onboard VLN runtime against a PX4 vehicle (or ``jaxfly sitl``)."""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any


def register(subparsers: argparse._SubParsersAction) -> None:
    """Adds the ``onboard`` subcommand."""
    parser = subparsers.add_parser(
        "onboard",
        help="fly an instruction: camera, grounding, supervisor, planner, MAVLink bridge",
        description=(
            "The onboard runtime. It takes off, grounds the instruction in the camera stream, "
            "plans to the supervised goal, tracks it with setpoints to the flight controller, "
            "then lands. Ctrl-C holds, then lands."
        ),
    )
    parser.add_argument(
        "--mavlink",
        required=True,
        metavar="URL",
        help="udpin:0.0.0.0:14540 (jaxfly sitl / PX4 SITL), /dev/ttyTHS1:921600",
    )
    parser.add_argument("--camera", default="sim", help="sim, realsense or replay:DIR")
    parser.add_argument(
        "--grounder", default="oracle", help="grounding backend: openai, ollama, oracle"
    )
    parser.add_argument("--url", default=None, help="backend URL (openai: http://HOST:8080/v1)")
    parser.add_argument("--model", default=None, help="backend model name")
    parser.add_argument("--instruction", default="go to the trash bin")
    parser.add_argument("--altitude", type=float, default=1.0, help="take-off height [m]")
    parser.add_argument(
        "--bounds", default="3.5,3.5,1.0", help="supervisor box half-extents b_x,b_y,b_z [m]"
    )
    parser.add_argument(
        "--standoff", type=float, default=0.6, help="distance kept from the referent [m]"
    )
    parser.add_argument("--grounding-hz", type=float, default=2.0, help="grounding query rate")
    parser.add_argument("--max-speed", type=float, default=1.0, help="planner speed limit [m/s]")
    parser.add_argument("--timeout", type=float, default=90.0, help="mission timeout [s]")
    parser.add_argument("--log-dir", default="out/onboard", help="run log directory")
    parser.add_argument(
        "--record-frames",
        action="store_true",
        help="also record the camera frames (replayable with --camera replay:DIR)",
    )
    parser.add_argument(
        "--rerun", default=None, metavar="PATH.rrd", help="also write a rerun recording"
    )
    parser.add_argument("--seed", type=int, default=0)
    parser.set_defaults(func=run)


def _parse_bounds(text: str) -> tuple[float, float, float]:
    parts = text.split(",")
    if len(parts) != 3:
        raise ValueError(f"--bounds must be b_x,b_y,b_z, got {text!r}")
    try:
        values = tuple(float(p) for p in parts)
    except ValueError:
        raise ValueError(f"--bounds must be three numbers, got {text!r}") from None
    return values  # type: ignore[return-value]


def run(args: argparse.Namespace) -> int:
    """Runs one mission and prints its outcome as JSON."""
    from jaxfly import xla_cpu

    xla_cpu.hoist_small_loops()  # before JAX starts: one plan per call (see jaxfly.xla_cpu)
    xla_cpu.synchronous_dispatch()  # fixed-rate loop: no worker-thread wake-up per call
    from jaxfly.grounding.backends import make_backend
    from jaxfly.hw.mavlink import MavlinkBridge
    from jaxfly.hw.onboard.camera import FrameRecorder, open_camera
    from jaxfly.hw.onboard.grounding_stage import GroundingConfig, GroundingStage
    from jaxfly.hw.onboard.runlog import RunLog
    from jaxfly.hw.onboard.runtime import OnboardRuntime, RuntimeConfig
    from jaxfly.stack.supervisor import SupervisorConfig
    from jaxfly.world.camera import camera_extrinsic

    options = {k: v for k, v in (("url", args.url), ("model", args.model)) if v is not None}
    if args.grounder == "oracle" and options:
        raise ValueError("--url/--model apply to the openai and ollama grounders, not oracle")
    backend = make_backend(args.grounder, **options)
    supervisor = SupervisorConfig(bounds_m=_parse_bounds(args.bounds))
    config = RuntimeConfig(
        takeoff_altitude_m=args.altitude,
        grounding_hz=args.grounding_hz,
        mission_timeout_s=args.timeout,
        max_speed_m_s=args.max_speed,
    )

    # Everything that can fail on user input is opened before any log exists or traffic starts.
    def on_event(event: Any) -> None:
        log.record("bridge", event.kind, detail=event.detail)

    bridge = MavlinkBridge(args.mavlink, on_event=on_event)

    def pose() -> tuple[Any, Any]:
        tele = bridge.telemetry()
        return tele.position, tele.quaternion

    try:
        camera = open_camera(args.camera, pose, seed=args.seed)
    except BaseException:
        bridge.close()
        raise
    run_dir = Path(args.log_dir) / time.strftime("%Y%m%d-%H%M%S")
    log = RunLog(run_dir / "run.jsonl", args.rerun)
    recorder = FrameRecorder(run_dir / "frames") if args.record_frames else None
    grounding = GroundingStage(backend, GroundingConfig(args.instruction, args.standoff, args.seed))
    runtime = OnboardRuntime(config, bridge, camera, grounding, supervisor, log, camera_extrinsic(),
                             recorder)  # fmt: skip
    print(
        f"jaxfly onboard: {args.instruction!r} via {args.grounder}, camera {args.camera}, "
        f"link {args.mavlink}; log {run_dir / 'run.jsonl'}",
        flush=True,
    )
    # The bridge's threads must get the GIL promptly while stages run Python: 1 ms, not 5 ms.
    previous_interval = sys.getswitchinterval()
    sys.setswitchinterval(0.001)
    bridge.start()
    try:
        outcome = runtime.run()
    finally:
        sys.setswitchinterval(previous_interval)
        camera.close()
        if recorder is not None:
            recorder.close()
        bridge.close()
        log.close()
    summary = {**outcome.__dict__, "log": str(run_dir / "run.jsonl"), "counts": log.counts}
    print(json.dumps(summary, default=str), flush=True)
    return 0 if outcome.status == "done" else 1
