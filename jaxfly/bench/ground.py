"""Grounding overhead: everything of a grounding query except the model itself.

Per query: JPEG + base64 encoding of the frame, the HTTP round trip to a zero-delay replay server
on loopback (client + protocol cost; the model's own time is what the replay server does *not*
spend), parsing, the back-projection and one supervisor step. The back-projection is timed twice:
``project`` (jitted ``project_cell`` on the whole image, host-to-device copy included) and
``project_host`` (the onboard path ``ground_once`` uses: the cell is cut on the host and only its
pixels go through the same jitted core). The reference in the same run is a plain numpy
back-projection of the same cell (``np.median`` over the valid pixels, the same transforms); its
ratio to each jitted path is reported.
Target: <= 2 ms a query on CPU for everything but the model and the network.

The second table is the paper's Table II (VLM inference timing: time-to-first-token and total,
median / p95 / max) for a VLM server: ``--vlm-url`` (e.g. llama-server on a Jetson), or by
default the replay server scripted with ``--replay-ttft-ms`` and ``--replay-decode-ms``, which
checks the timing machinery itself (the measured TTFT must come out at the scripted delay).
"""

from __future__ import annotations

import argparse
import json
import time
from collections.abc import Callable
from typing import TYPE_CHECKING

import jax
import jax.numpy as jnp
import numpy as np

from jaxfly.grounding.backend_types import GroundingRequest
from jaxfly.grounding.backends import make_backend
from jaxfly.grounding.grid import axis_centres, axis_starts, get_grid_mode
from jaxfly.grounding.host import project_cell_host
from jaxfly.grounding.imageio import jpeg_base64
from jaxfly.grounding.parse import parse_reply
from jaxfly.grounding.pipeline import assemble_result
from jaxfly.grounding.project import make_projection_params, project_cell
from jaxfly.grounding.replay_server import GOOD_REPLY, ReplayServer, ScriptedReply
from jaxfly.stack.supervisor import SupervisorConfig, init_supervisor, supervisor_step
from jaxfly.world.camera import camera_extrinsic, d435i_colour, make_camera_pose
from jaxfly.world.depth_model import sensed_numpy
from jaxfly.world.rooms import FIRST_OBJECT, Upright, cylinder_room

if TYPE_CHECKING:  # annotations only: heavy imports stay inside run() so --help is instant
    from jaxfly.grounding.grid import GridSpec
    from jaxfly.grounding.project import Projection, ProjectionParams
    from jaxfly.world.camera import CameraPose, Intrinsics


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``jaxfly bench ground``."""
    parser.add_argument("--queries", type=int, default=200, help="timed queries per stage")
    parser.add_argument("--width", type=int, default=640)
    parser.add_argument("--height", type=int, default=480)
    parser.add_argument("--grid", default="3x3", choices=("1x1", "3x3", "5x5", "pixel"))
    parser.add_argument(
        "--image-max-side", type=int, default=None, help="downscale the frame before JPEG encoding"
    )
    parser.add_argument("--vlm-url", default=None, help="time a real VLM server (Table II)")
    parser.add_argument("--vlm-backend", default="openai", choices=("openai", "ollama"))
    parser.add_argument("--vlm-model", default=None, help="model name for --vlm-url")
    parser.add_argument("--vlm-queries", type=int, default=20, help="queries for Table II")
    parser.add_argument(
        "--replay-ttft-ms",
        type=float,
        default=0.0,
        help="without --vlm-url: scripted prefill delay of the replay server",
    )
    parser.add_argument(
        "--replay-decode-ms",
        type=float,
        default=0.0,
        help="without --vlm-url: scripted delay between streamed pieces",
    )
    parser.add_argument("--json", default=None, help="write the report here")


def _stats(samples: list[float]) -> dict:
    arr = np.asarray(samples) * 1e3
    return {"median_ms": float(np.median(arr)), "p90_ms": float(np.percentile(arr, 90))}


def _latency(samples: list[float]) -> dict:
    """Table II statistics in seconds."""
    arr = np.asarray(samples)
    return {
        "median_s": float(np.median(arr)),
        "p95_s": float(np.percentile(arr, 95)),
        "max_s": float(np.max(arr)),
    }


def _vlm_timing(args: argparse.Namespace, request: object) -> dict:
    """TTFT and total time of ``--vlm-queries`` streamed queries (Table II)."""

    def measure(url: str, backend_name: str, model: str | None) -> list:
        options = {"url": url} | ({"model": model} if model else {})
        with make_backend(backend_name, **options) as backend:
            backend.query(request)  # warm-up: connection, server-side caches
            return [backend.query(request) for _ in range(args.vlm_queries)]

    if args.vlm_url:
        replies = measure(args.vlm_url, args.vlm_backend, args.vlm_model)
        server = args.vlm_url
    else:
        script = ScriptedReply(
            content=GOOD_REPLY,
            delay_s=args.replay_ttft_ms / 1e3,
            token_delay_s=args.replay_decode_ms / 1e3,
        )
        with ReplayServer([script]) as replay:
            replies = measure(replay.openai_url, "openai", None)
        server = f"replay (scripted TTFT {args.replay_ttft_ms} ms)"
    ok = [r for r in replies if r.ok and r.ttft_s is not None]
    report = {"server": server, "queries": len(replies), "ok": len(ok)}
    if ok:
        report["ttft"] = _latency([r.ttft_s for r in ok])
        report["total"] = _latency([r.total_s for r in ok])
    errors = sorted({r.error for r in replies if not r.ok})
    return report | ({"errors": errors} if errors else {})


def numpy_project(
    depth: np.ndarray,
    grid: GridSpec,
    intrinsics: Intrinsics,
    pose: CameraPose,
    params: ProjectionParams,
    cell: int,
) -> np.ndarray:
    """Reference back-projection in numpy (median valid depth, eq. 1, camera -> world)."""
    h, w = depth.shape
    row, col = divmod(cell, grid.cols)
    v0, v1 = axis_starts(h, grid.rows)[row : row + 2]
    u0, u1 = axis_starts(w, grid.cols)[col : col + 2]
    window = depth[v0:v1, u0:u1]
    lo, hi = float(params.depth_min_m), float(params.depth_max_m)
    valid = window[np.isfinite(window) & (window >= lo) & (window <= hi) & (window > 0)]
    d = float(np.median(valid))
    u, v = axis_centres(w, grid.cols)[col], axis_centres(h, grid.rows)[row]
    fx, fy, cx, cy = (
        float(x) for x in (intrinsics.fx, intrinsics.fy, intrinsics.cx, intrinsics.cy)
    )
    p_cam = d * np.array([(u - cx) / fx, (v - cy) / fy, 1.0])
    qw, qx, qy, qz = np.asarray(pose.quaternion, np.float64)
    r_wb = np.array(
        [
            [1 - 2 * (qy * qy + qz * qz), 2 * (qx * qy - qw * qz), 2 * (qx * qz + qw * qy)],
            [2 * (qx * qy + qw * qz), 1 - 2 * (qx * qx + qz * qz), 2 * (qy * qz - qw * qx)],
            [2 * (qx * qz - qw * qy), 2 * (qy * qz + qw * qx), 1 - 2 * (qx * qx + qy * qy)],
        ]
    )
    p_body = np.asarray(pose.cam_rotation) @ p_cam + np.asarray(pose.cam_translation)
    return r_wb @ p_body + np.asarray(pose.position)


def _frame(width: int, height: int) -> tuple:
    intrinsics = d435i_colour(width, height)
    rotation, translation = camera_extrinsic((0.05, 0.0, 0.0), np.deg2rad(15.0))
    pose = make_camera_pose((0.0, 0.0, 1.0), (1, 0, 0, 0), rotation, translation)
    scene = cylinder_room([Upright(2.5, 0.0, 0.2, 0.6)])
    depth, instance, rgb = sensed_numpy(jax.random.key(0), scene, pose, intrinsics)
    label = instance - FIRST_OBJECT  # 0 on the referent, as the report's segmentation expects
    return rgb, np.where(depth > 0, depth, np.nan).astype(np.float32), label, intrinsics, pose


def _time(fn: Callable[[], object], n: int) -> list[float]:
    samples = []
    for _ in range(n):
        t0 = time.perf_counter()
        fn()
        samples.append(time.perf_counter() - t0)
    return samples


def _print_vlm(vlm: dict) -> None:
    print(
        f"VLM inference timing (Table II) against {vlm['server']}: {vlm['ok']}/{vlm['queries']} ok"
    )
    for stage in ("ttft", "total"):
        if stage in vlm:
            t = vlm[stage]
            print(
                f"{stage:<20}median {t['median_s']:.3f} s  p95 {t['p95_s']:.3f} s  "
                f"max {t['max_s']:.3f} s"
            )
    for error in vlm.get("errors", []):
        print(f"error: {error}")


def run(args: argparse.Namespace) -> int:
    """Runs the benchmark, prints a table and optionally writes JSON."""
    if args.queries < 1 or args.vlm_queries < 1:
        raise ValueError("--queries and --vlm-queries must be >= 1")
    grid = get_grid_mode(args.grid)
    rgb, depth, _, intrinsics, pose = _frame(args.width, args.height)
    params = make_projection_params()
    cell = grid.n_cells // 2
    reply_text = json.dumps({"region": "center", "confidence": 0.9})
    request = GroundingRequest(image=rgb, instruction="go to the trash bin", grid=grid)
    n = args.queries

    def project() -> Projection:
        out = project_cell(params, intrinsics, jnp.asarray(depth), cell, pose, grid=grid)
        out.valid.block_until_ready()
        return out

    def project_host() -> Projection:
        out = project_cell_host(params, intrinsics, depth, cell, pose, grid)
        out.valid.block_until_ready()
        return out

    projection = project()  # compile once, outside the timing
    project_host()
    stages = {
        "encode": _time(lambda: jpeg_base64(rgb, 90, args.image_max_side), n),
        "parse_strict": _time(lambda: parse_reply(reply_text, grid), n),
        "parse_forgiving": _time(lambda: parse_reply("```json\n" + reply_text + "\n```", grid), n),
        "project": _time(project, n),
        "project_host": _time(project_host, n),
        "project_numpy_ref": _time(
            lambda: numpy_project(depth, grid, intrinsics, pose, params, cell), n
        ),
    }
    with ReplayServer([ScriptedReply(content=reply_text)]) as server:
        backend = make_backend("openai", url=server.openai_url, image_max_side=args.image_max_side)
        backend.query(request)  # warm the connection
        replies = [backend.query(request) for _ in range(n)]
        backend.close()
    stages["http_loopback"] = [r.total_s for r in replies]
    result = assemble_result(
        0.0, replies[-1], parse_reply(reply_text, grid), projection, {"parse": 0.0}
    )
    config, state = SupervisorConfig(n_cells=grid.n_cells), init_supervisor((0.0, 0.0, 1.0))
    stages["supervisor_step"] = _time(lambda: supervisor_step(config, state, result), n)
    stats = {name: _stats(samples) for name, samples in stages.items()}
    # What ground_once runs for one query: the host path (only the cell's pixels go to JAX).
    non_model = ("encode", "parse_strict", "project_host", "supervisor_step")
    total_ms = sum(stats[k]["median_ms"] for k in non_model)
    report = {
        "device": str(jax.devices()[0]),
        "image": [args.width, args.height],
        "grid": args.grid,
        "queries": n,
        "stages": stats,
        "pipeline_ms_median": total_ms,
        "pipeline_with_loopback_http_ms_median": total_ms + stats["http_loopback"]["median_ms"],
        "project_speedup_vs_numpy": stats["project_numpy_ref"]["median_ms"]
        / stats["project"]["median_ms"],
        "project_host_speedup_vs_numpy": stats["project_numpy_ref"]["median_ms"]
        / stats["project_host"]["median_ms"],
        "target_ms": 2.0,
        "meets_target": total_ms <= 2.0,
        "all_replies_ok": all(r.ok for r in replies),
        "vlm_timing": _vlm_timing(args, request),
    }
    size = f"{args.width}x{args.height}"
    print(f"jaxfly bench ground on {report['device']}, {size}, grid {args.grid}")
    print(f"{'stage':<20}{'median ms':>12}{'p90 ms':>12}")
    for name, s in stats.items():
        print(f"{name:<20}{s['median_ms']:>12.3f}{s['p90_ms']:>12.3f}")
    print(
        f"pipeline without model and network: {total_ms:.3f} ms (target <= 2 ms: "
        f"{'met' if report['meets_target'] else 'NOT met'}); with loopback HTTP: "
        f"{report['pipeline_with_loopback_http_ms_median']:.3f} ms; speed vs the numpy "
        f"reference: jitted full-image {report['project_speedup_vs_numpy']:.2f}x, host path "
        f"{report['project_host_speedup_vs_numpy']:.2f}x"
    )
    _print_vlm(report["vlm_timing"])
    if args.json:
        with open(args.json, "w") as f:
            json.dump(report, f, indent=2)
    return 0 if report["all_replies_ok"] and report["vlm_timing"]["ok"] else 1
