"""Table III on synthetic frames: valid-goal rate and selection jitter per grid mode.

The paper replays logged onboard depth frames through the flight pipeline; here the frames are
synthetic: a hovering, slowly swaying quadrotor looks at a trash bin (the referent) beside a
chair-sized distractor, in front of a wall beyond the trusted depth range, and the D435i's depth
defects (occlusion shadows, the left invalid band, low-texture patches, speckle, range noise) are
applied to every frame (``jaxfly.world.depth_model``). The selected cell is the one holding
most referent pixels, either always (``--selection perfect``: isolates the depth readout) or
through the oracle's Table IV commitment model (``--selection oracle``, the default: the true cell
with probability ``--p-modal`` = 0.88, otherwise a wrong cell as the oracle draws it: a neighbour of
the true cell with probability ``p_neighbour``, else another cell; "not visible" answers are
left out, as the table counts goals). The single-pixel mode reads the pixel at the referent's
visible centroid (or, on a wrong commitment, a uniformly random pixel). The same random draw
decides "right or wrong" for every mode in a frame, so the modes are compared pairwise.
Everything downstream is the real, jitted ``project_cell``/``project_pixel``.

Metrics per mode:
* depth_valid_rate: frames whose projection is valid (valid depth in range);
* valid_goal_rate: valid and within --tolerance (horizontal) of the referent's true position;
* jitter_m: mean distance between the goals of consecutive frames (both valid);
* median_error_m: median horizontal distance of valid goals from the referent.

    python scripts/grid_ablation.py --frames 200 --json out/grid_ablation.json
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

import jax  # noqa: E402 - after the path fix, so the checkout's jaxfly is the one imported

from jaxfly.grounding.project import Projection, ProjectionParams  # noqa: E402
from jaxfly.world.camera import CameraPose, Intrinsics  # noqa: E402

MODES = ("1x1", "3x3", "5x5", "pixel")


def _args(argv: list[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--frames", type=int, default=200)
    p.add_argument("--width", type=int, default=424, help="D435i stream width (424x240 mode)")
    p.add_argument("--height", type=int, default=240)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument(
        "--tolerance",
        type=float,
        default=0.5,
        help="horizontal distance from the referent that still counts as its goal [m]",
    )
    p.add_argument("--sway", type=float, default=0.3, help="lateral sway amplitude [m]")
    p.add_argument("--patches", type=float, default=3.0, help="invalid patches per frame (mean)")
    p.add_argument("--speckle", type=float, default=0.02, help="isolated dropout rate")
    p.add_argument(
        "--referent-invalid",
        type=float,
        default=0.0,
        help="fraction of the referent's pixels without depth (a low-texture or "
        "reflective referent); a scene choice, not a sensor spec",
    )
    p.add_argument("--selection", default="oracle", choices=("oracle", "perfect"))
    p.add_argument(
        "--p-modal",
        type=float,
        default=0.88,
        help="oracle selection: P(true cell) per commitment (Table IV: 0.86-0.90)",
    )
    p.add_argument("--json", default=None)
    return p.parse_args(argv)


def _pose_at(rng: np.random.Generator, i: int, n: int, sway: float) -> CameraPose:
    from jaxfly.world.camera import camera_extrinsic, make_camera_pose

    phase = 2 * math.pi * i / max(n, 1)
    y = sway * math.sin(phase) + rng.normal(0, 0.02)
    x = -0.2 * (1 - math.cos(phase)) + rng.normal(0, 0.02)
    z = 1.0 + rng.normal(0, 0.02)
    yaw = math.radians(5.0 * math.sin(2 * phase) + rng.normal(0, 1.0))
    rotation, translation = camera_extrinsic((0.08, 0.0, 0.0), math.radians(15.0))
    quaternion = (math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2))
    return make_camera_pose((x, y, z), quaternion, rotation, translation)


def _goal(
    mode: str,
    params: ProjectionParams,
    intrinsics: Intrinsics,
    depth: jax.Array,
    label: np.ndarray,
    pose: CameraPose,
    key: jax.Array,
    p_modal: float,
) -> Projection:
    import jax
    import jax.numpy as jnp

    from jaxfly.grounding.grid import GRID_MODES
    from jaxfly.grounding.oracle import OracleParams, oracle_sample, true_cell
    from jaxfly.grounding.project import project_cell, project_pixel

    k_right, k_where = jax.random.split(key)
    right = bool(jax.random.uniform(k_right) < p_modal)  # the same draw for every mode
    if mode == "pixel":
        v, u = np.nonzero(label == 0)
        pixel = jnp.asarray([u.mean(), v.mean()], jnp.float32)
        if not right:  # a wrong commitment: some other pixel
            size = jnp.array(label.shape[::-1], jnp.float32)
            pixel = jax.random.uniform(k_where, (2,)) * size - 0.5
        return project_pixel(params, intrinsics, depth, pixel, pose)
    grid = GRID_MODES[mode]
    cell, _ = true_cell(label == 0, grid, min_pixels=1)
    # The oracle's commitment model, told whether this commitment is right: wrong ones fall on a
    # neighbour of the true cell or another cell. Not-visible answers are left out.
    noise = OracleParams(p_not_visible_present=0.0, p_modal_region=1.0 if right else 0.0)
    cell = oracle_sample(noise, k_where, cell, True, grid.n_cells)[0]
    return project_cell(params, intrinsics, depth, cell, pose, grid=grid)


def run(argv: list[str] | None = None) -> dict:
    """Renders the frames, projects them in every mode, and returns the report."""
    import jax
    import jax.numpy as jnp

    from jaxfly.grounding.project import make_projection_params
    from jaxfly.world.camera import d435i_colour
    from jaxfly.world.depth_model import DepthModel, sensed_numpy
    from jaxfly.world.rooms import FIRST_OBJECT, Upright, cylinder_room

    args = _args(argv)
    rng = np.random.default_rng(args.seed)
    intrinsics = d435i_colour(args.width, args.height)
    bin_ = Upright(2.4, 0.0, 0.17, 0.55, "trash bin", (0.24, 0.24, 0.24))
    chair = Upright(2.0, 1.0, 0.25, 0.9, "chair", (0.59, 0.35, 0.16))
    scene = cylinder_room([bin_, chair], wall_x=4.0)
    defects = DepthModel(dropout=None, patches_per_frame=args.patches, speckle_rate=args.speckle)
    params = make_projection_params()
    goals = {m: [] for m in MODES}
    in_view = 0
    for i in range(args.frames):
        pose = _pose_at(rng, i, args.frames, args.sway)
        key = jax.random.fold_in(jax.random.PRNGKey(args.seed + 1), i)
        noisy, instance, _ = sensed_numpy(key, scene, pose, intrinsics, defects)
        label = instance - FIRST_OBJECT
        if not (label == 0).any():
            continue
        in_view += 1
        noisy = noisy.copy()
        noisy[(label == 0) & (rng.random(label.shape) < args.referent_invalid)] = 0.0
        depth = jnp.asarray(noisy)
        p_modal = args.p_modal if args.selection == "oracle" else 1.0
        key = jax.random.fold_in(jax.random.PRNGKey(args.seed), i)
        for mode in MODES:
            out = _goal(mode, params, intrinsics, depth, label, pose, key, p_modal)
            goals[mode].append(np.asarray(out.goal) if bool(out.valid) else None)
    rows = [_metrics(mode, goals[mode], (bin_.x, bin_.y), args.tolerance) for mode in MODES]
    return {
        "frames": args.frames,
        "frames_with_referent": in_view,
        "image": [args.width, args.height],
        "tolerance_m": args.tolerance,
        "seed": args.seed,
        "selection": args.selection,
        "p_modal": args.p_modal,
        "referent_invalid": args.referent_invalid,
        "rows": rows,
    }


def _metrics(mode: str, goals: list, referent_xy: tuple[float, float], tolerance: float) -> dict:
    n = max(len(goals), 1)
    errors = [
        math.hypot(g[0] - referent_xy[0], g[1] - referent_xy[1]) for g in goals if g is not None
    ]
    steps = [
        float(np.linalg.norm(a - b))
        for a, b in zip(goals[:-1], goals[1:], strict=True)
        if a is not None and b is not None
    ]
    return {
        "grid": mode,
        "depth_valid_rate": len(errors) / n,
        "valid_goal_rate": sum(e <= tolerance for e in errors) / n,
        "jitter_m": float(np.mean(steps)) if steps else None,
        "median_error_m": float(np.median(errors)) if errors else None,
    }


def main(argv: list[str] | None = None) -> int:
    """Prints the table and writes the JSON report."""
    report = run(argv)
    print(
        f"grid ablation on {report['frames_with_referent']} synthetic frames "
        f"{report['image'][0]}x{report['image'][1]}, selection {report['selection']} "
        f"(tolerance {report['tolerance_m']} m)"
    )
    print(f"{'grid':<8}{'depth valid':>12}{'valid goal':>12}{'jitter m':>10}{'median err m':>14}")

    def num(x: float | None, width: int) -> str:
        return f"{'n/a':>{width}}" if x is None else f"{x:>{width}.2f}"

    for r in report["rows"]:
        print(
            f"{r['grid']:<8}{num(r['depth_valid_rate'], 12)}{num(r['valid_goal_rate'], 12)}"
            f"{num(r['jitter_m'], 10)}{num(r['median_error_m'], 14)}"
        )
    args = _args(argv)
    if args.json:
        os.makedirs(os.path.dirname(os.path.abspath(args.json)), exist_ok=True)
        with open(args.json, "w") as f:
            json.dump(report, f, indent=2)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
