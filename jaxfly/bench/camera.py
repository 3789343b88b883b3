"""Camera throughput: JAX frames/s for batches of cameras, against MuJoCo's mj_multiRay (C).

Each row renders ``batch`` cameras at once (one jitted, vmapped program) on as many generated
layouts, each camera at the take-off pose moved by a random offset, and reports frames/s and rays/s
per core. A frame is depth and instance ids (``--rgb`` adds the shaded RGB). The anchor, measured
in the same run: ``mujoco.mj_multiRay`` casting the same pixel rays on the exported MJCF of the
first layout, on one core (it is single-threaded), so ``ratio_vs_mj_multiray`` compares rays/s
per core. Rows whose frames would exceed ``--max-pixels`` per call are skipped (listed in the
report) so that a CPU run of the default grid stays within memory.

    jaxfly bench camera --batch 1,256,4096 --resolution 160x120,640x480 --json out/camera.json
"""

from __future__ import annotations

import argparse
import os
import time

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from jaxfly.bench.common import (
    device_description,
    parse_list,
    print_table,
    time_first_call,
    time_repeated,
    write_report,
)
from jaxfly.world import camera, layouts, mjcf, rendering


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Flags of ``jaxfly bench camera``."""
    parser.add_argument("--batch", default="1,256,4096", help="cameras per call, comma-separated")
    parser.add_argument("--resolution", default="160x120,640x480", help="WxH list (4:3 sizes)")
    parser.add_argument("--scene", default="lab", help="scene generator (lab, lab_clutter, forest)")
    parser.add_argument("--rgb", action="store_true", help="also shade RGB in every frame")
    parser.add_argument("--min-seconds", type=float, default=1.0, help="timing window per row")
    parser.add_argument("--max-pixels", type=float, default=2e8, help="skip rows above this")
    parser.add_argument("--reference-rays", type=int, default=200_000, help="mj_multiRay budget")
    parser.add_argument(
        "--chunk", type=int, default=4096, help="cameras per vectorised chunk (bounds memory)"
    )
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--json", default=None, help="write the report here")


def _resolution(text: str) -> tuple[int, int]:
    width, sep, height = text.partition("x")
    if not sep or not width.isdigit() or not height.isdigit():
        raise ValueError(f"--resolution items are WxH, e.g. 160x120; got {text!r}")
    return int(width), int(height)


def _cores() -> int:
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1


def mj_multiray_rays_per_s(scene: object, pose: object, intrinsics: object, budget: int) -> float:
    """Rays/s of ``mujoco.mj_multiRay`` casting one camera's pixel rays on the scene's MJCF."""
    model = mujoco.MjModel.from_xml_string(mjcf.scene_mjcf(scene).xml)
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    origin, r_wc = (np.asarray(a, np.float64) for a in camera.camera_frame(pose))
    rays = (np.asarray(camera.pixel_rays(intrinsics), np.float64).reshape(-1, 3) @ r_wc.T).ravel()
    n = rays.size // 3
    geom, dist = np.zeros(n, np.int32), np.zeros(n)
    calls = max(1, budget // n)
    start = time.perf_counter()
    for _ in range(calls):
        mujoco.mj_multiRay(model, data, origin, rays, None, 1, -1, geom, dist, None, n, 1e6)
    return calls * n / (time.perf_counter() - start)


def _row(args: argparse.Namespace, batch: int, width: int, height: int) -> dict:
    intr = camera.d435i_colour(width, height)
    cfg = rendering.RenderConfig(rgb=args.rgb)
    key = jax.random.key(args.seed)
    k_layout, k_pose = jax.random.split(key)
    scenes = layouts.generate(args.scene, k_layout, count=batch).scene
    offsets = jax.random.uniform(k_pose, (batch, 3), minval=-0.3, maxval=0.3)
    positions = offsets + jnp.asarray([0.0, 0.0, 1.2])
    quat = jnp.asarray([1.0, 0.0, 0.0, 0.0])
    poses = jax.vmap(lambda p: camera.mounted_pose(p, quat, camera.VLN_MOUNT))(positions)
    chunk = min(batch, args.chunk) if args.chunk > 0 else batch
    fn = jax.jit(lambda s, p: rendering.render_batch(s, p, intr, cfg, chunk))
    compile_s = time_first_call(lambda: fn(scenes, poses))
    elapsed, calls = time_repeated(lambda: fn(scenes, poses), min_seconds=args.min_seconds)
    frames_per_s = batch * calls / elapsed
    first = jax.tree.map(lambda x: x[0], (scenes, poses))
    reference = mj_multiray_rays_per_s(first[0], first[1], intr, args.reference_rays)
    cores = _cores() if jax.devices()[0].platform == "cpu" else 1
    per_core = frames_per_s * width * height / cores
    return {
        "batch": batch,
        "chunk": chunk,
        "resolution": f"{width}x{height}",
        "compile_s": compile_s,
        "frames_per_s": frames_per_s,
        "rays_per_s": frames_per_s * width * height,
        "rays_per_s_per_core": per_core,
        "cores": cores,
        "mj_multiray_rays_per_s_per_core": reference,
        "ratio_vs_mj_multiray": per_core / reference,
    }


def run(args: argparse.Namespace) -> int:
    """Runs the rows, prints a table, writes the JSON report."""
    batches = parse_list(args.batch, int)
    sizes = [_resolution(r) for r in parse_list(args.resolution)]
    rows, skipped = [], []
    for width, height in sizes:
        for batch in batches:
            if batch * width * height > args.max_pixels:
                skipped.append({"batch": batch, "resolution": f"{width}x{height}"})
                continue
            rows.append(_row(args, batch, width, height))
            print_table(rows[-1:], list(rows[-1]))
            write_report(args.json, _report(args, rows, skipped))  # kept if a later row fails
    columns = [
        "batch",
        "resolution",
        "compile_s",
        "frames_per_s",
        "rays_per_s_per_core",
        "ratio_vs_mj_multiray",
    ]
    print_table(rows, columns)
    if skipped:
        print(f"skipped (over --max-pixels {args.max_pixels:g}): {skipped}")
    write_report(args.json, _report(args, rows, skipped))
    return 0


def _report(args: argparse.Namespace, rows: list[dict], skipped: list[dict]) -> dict:
    """The JSON report of the rows so far."""
    return {
        "benchmark": "camera",
        "device": device_description(),
        "scene": args.scene,
        "rgb": args.rgb,
        "frame": "depth + instance ids" + (" + rgb" if args.rgb else ""),
        "reference": "mujoco.mj_multiRay on the exported MJCF, one core, same rays",
        "rows": rows,
        "skipped": skipped,
    }
