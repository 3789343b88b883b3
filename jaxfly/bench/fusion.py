"""Map fusion throughput: ms per lane-frame of ``stack.fusion.fuse`` vmapped over lanes.

Each row fuses one 5 Hz camera frame into ``lanes`` local maps at once (one jitted, vmapped
call of :func:`jaxfly.stack.fusion.fuse` with the batched runner's map, ``LAB_MAP``: recentre,
EGO ray casting, inflate). The frames are sensed depth of generated layouts, rendered from the
VLN camera mount at random poses around the take-off area; each map has fused ``--warm`` frames
first so the timed call updates a map that already holds obstacles and free space.

    jaxfly bench fusion --lanes 16,256 --json out/fusion.json
"""

from __future__ import annotations

import argparse

import jax
import jax.numpy as jnp

from jaxfly.bench.common import (
    device_description,
    parse_list,
    print_table,
    time_first_call,
    time_repeated,
    write_report,
)
from jaxfly.sim.episode import LAB_MAP
from jaxfly.stack import fusion
from jaxfly.world import camera, depth_model, layouts


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Flags of ``jaxfly bench fusion``."""
    parser.add_argument("--lanes", default="16,256", help="maps fused per call, comma-separated")
    parser.add_argument("--scene", default="lab_clutter", help="scene generator (lab, ...)")
    parser.add_argument("--image-scale", type=float, default=0.25, help="of 640 x 480 (160 x 120)")
    parser.add_argument("--warm", type=int, default=3, help="frames fused before timing")
    parser.add_argument("--min-seconds", type=float, default=2.0, help="timing window per row")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--json", default=None, help="write the report here")


def _row(args: argparse.Namespace, lanes: int) -> dict:
    intr = camera.D435I_COLOUR_640X480.scaled(args.image_scale)
    k_layout, k_pose, k_sense = jax.random.split(jax.random.key(args.seed), 3)
    scenes = layouts.generate(args.scene, k_layout, count=lanes).scene
    frames = args.warm + 1
    lo, hi = jnp.asarray([-0.5, -1.0, 0.6]), jnp.asarray([1.5, 1.0, 1.4])
    positions = jax.random.uniform(k_pose, (frames, lanes, 3), minval=lo, maxval=hi)
    yaws = jax.random.uniform(
        jax.random.fold_in(k_pose, 1), (frames, lanes), minval=-1.5, maxval=1.5
    )

    def sense(key: jax.Array, scene: object, pos: jax.Array, yaw: jax.Array) -> tuple:
        quat = jnp.stack([jnp.cos(yaw / 2), 0.0 * yaw, 0.0 * yaw, jnp.sin(yaw / 2)])
        pose = camera.mounted_pose(pos, quat, camera.VLN_MOUNT)
        return pose, depth_model.sensed_frame(key, scene, pose, intr, rgb=False)[1]

    sensed = jax.jit(jax.vmap(sense))
    fuse = jax.jit(jax.vmap(lambda m, d, p: fusion.fuse(LAB_MAP, m, d, p, intr)))
    maps = jax.vmap(lambda c: fusion.empty(LAB_MAP, c)[0])(positions[0])
    inputs = [
        sensed(
            jax.random.split(jax.random.fold_in(k_sense, f), lanes), scenes, positions[f], yaws[f]
        )
        for f in range(frames)
    ]
    compile_s = time_first_call(lambda: fuse(maps, inputs[0][1], inputs[0][0]))
    for pose, depth in inputs[:-1]:
        maps, _ = fuse(maps, depth, pose)
    pose, depth = inputs[-1]
    elapsed, calls = time_repeated(lambda: fuse(maps, depth, pose), min_seconds=args.min_seconds)
    per_call = elapsed / calls
    return {
        "lanes": lanes,
        "image": f"{intr.width}x{intr.height}",
        "compile_s": compile_s,
        "ms_per_call": per_call * 1e3,
        "ms_per_lane_frame": per_call * 1e3 / lanes,
        "lane_frames_per_s": lanes / per_call,
        "calls": calls,
    }


def run(args: argparse.Namespace) -> int:
    """Runs the rows, prints a table, writes the JSON report."""
    rows = []
    for lanes in parse_list(args.lanes, int):
        if lanes <= 0:
            raise ValueError(f"--lanes must be positive, got {lanes}")
        rows.append(_row(args, lanes))
        print_table(rows[-1:], list(rows[-1]))
        write_report(args.json, _report(args, rows))  # kept if a later row fails
    print_table(rows, ["lanes", "image", "compile_s", "ms_per_call", "ms_per_lane_frame"])
    write_report(args.json, _report(args, rows))
    return 0


def _report(args: argparse.Namespace, rows: list[dict]) -> dict:
    """The JSON report of the rows so far."""
    return {
        "benchmark": "fusion",
        "device": device_description(),
        "scene": args.scene,
        "map": {"shape": list(LAB_MAP.shape), "resolution": LAB_MAP.resolution},
        "warm_frames": args.warm,
        "rows": rows,
    }
