r"""``jaxfly ground``: ground one instruction in one RGB-D frame and print the 3D goal.

Example::

    jaxfly ground --image rgb.png --depth depth.png --instruction "go to the trash bin" \\
        --backend openai --url http://127.0.0.1:8080/v1 --json

With no ``--pose`` the camera sits at the world origin looking along +x. Exit status: 0 when a
valid goal came out, 1 when the query completed without one (not visible, invalid reply, no
depth, backend unreachable: the reason is printed), 2 on bad input.
"""

from __future__ import annotations

import argparse

from jaxfly.jsonsafe import json_ready

GRID_CHOICES = ("1x1", "3x3", "5x5", "pixel")


def _floats(text: str, n: int, what: str) -> tuple[float, ...]:
    try:
        values = tuple(float(x) for x in text.split(","))
    except ValueError:
        raise ValueError(f"--{what} needs {n} comma-separated numbers, got {text!r}") from None
    if len(values) != n:
        raise ValueError(f"--{what} needs {n} comma-separated numbers, got {len(values)}")
    return values


def register(subparsers: argparse._SubParsersAction) -> None:
    """Adds the ``ground`` subcommand."""
    p = subparsers.add_parser(
        "ground",
        help="ground an instruction in one RGB-D frame (VLM)",
        description=__doc__.split("\n\n")[0],
    )
    p.add_argument("--image", required=True, help="RGB image (PNG/JPEG)")
    p.add_argument(
        "--depth",
        required=True,
        help="depth aligned to the image: 16-bit PNG in depth units (0 = invalid) "
        "or .npy in metres",
    )
    p.add_argument("--instruction", required=True, help='e.g. "go to the trash bin"')
    p.add_argument("--backend", default="openai", choices=("openai", "ollama", "oracle"))
    p.add_argument(
        "--url",
        default=None,
        help="server URL (openai: http://HOST:8080/v1; ollama: http://HOST:11434)",
    )
    p.add_argument("--model", default=None, help="model name sent to the server")
    p.add_argument("--api-key", default=None, help="bearer token for the openai backend")
    p.add_argument("--timeout", type=float, default=10.0, help="query time limit [s]")
    p.add_argument("--no-stream", action="store_true", help="do not stream (no TTFT)")
    p.add_argument(
        "--structured",
        default="json_schema",
        choices=("json_schema", "grammar", "none"),
        help="constrained decoding (openai backend; ollama: json_schema or none)",
    )
    p.add_argument("--image-max-side", type=int, default=None, help="downscale the frame sent")
    p.add_argument("--grid", default="3x3", choices=GRID_CHOICES)
    p.add_argument(
        "--intrinsics",
        default=None,
        help="fx,fy,cx,cy of the colour image (default: D435i 640x480, scaled)",
    )
    p.add_argument(
        "--pose",
        default=None,
        help="x,y,z,qw,qx,qy,qz: body position (world ENU) and body->world quaternion",
    )
    p.add_argument("--camera-offset", default="0,0,0", help="camera position in the body (FLU)")
    p.add_argument("--camera-pitch-deg", type=float, default=0.0, help="camera tilt down [deg]")
    p.add_argument("--depth-scale", type=float, default=0.001, help="metres per PNG depth unit")
    p.add_argument("--depth-min", type=float, default=None, help="closest trusted depth [m]")
    p.add_argument("--depth-max", type=float, default=None, help="farthest trusted depth [m]")
    p.add_argument(
        "--altitude-band",
        type=float,
        default=0.3,
        help="half-width of the altitude band around the current altitude [m]",
    )
    p.add_argument(
        "--reject-altitude",
        action="store_true",
        help="reject goals outside the altitude band instead of clamping them",
    )
    p.add_argument(
        "--segmentation",
        default=None,
        help="oracle backend: referent mask image (non-zero = referent)",
    )
    p.add_argument("--seed", type=int, default=0, help="oracle backend: PRNG seed")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=run)


def _backend_options(args: argparse.Namespace) -> dict:
    if args.backend == "oracle":
        return {}
    options = {
        "timeout_s": args.timeout,
        "stream": not args.no_stream,
        "image_max_side": args.image_max_side,
    }
    if args.url:
        options["url"] = args.url
    if args.model:
        options["model"] = args.model
    if args.backend == "openai":
        options.update(structured=args.structured, api_key=args.api_key)
    else:
        options["structured"] = args.structured != "none"
    return options


def _pose(args: argparse.Namespace) -> object:
    import numpy as np

    from jaxfly.world.camera import camera_extrinsic, make_camera_pose

    values = _floats(args.pose, 7, "pose") if args.pose else (0, 0, 0, 1, 0, 0, 0)
    offset = _floats(args.camera_offset, 3, "camera-offset")
    rotation, translation = camera_extrinsic(offset, np.deg2rad(args.camera_pitch_deg))
    return make_camera_pose(values[:3], values[3:], rotation, translation)


def _print_text(result: dict, backend: str) -> None:
    def ms(key: str) -> str:
        value = result["timings"].get(key)
        return "n/a" if value is None else f"{value * 1e3:.1f} ms"

    conf = result["confidence"]
    print(f"backend     {backend}")
    print(
        f"region      {result['region']} (cell {result['cell']})   "
        f"confidence {'n/a' if conf is None else f'{conf:.2f}'}"
    )
    if result["goal"] is not None:
        x, y, z = result["goal"]
        clamp = " (altitude clamped)" if result["altitude_clamped"] else ""
        print(
            f"goal        [{x:.3f}, {y:.3f}, {z:.3f}] m world{clamp}   "
            f"depth {result['depth_m']:.3f} m at pixel {tuple(result['pixel'])}"
        )
    verdict = "yes" if result["valid"] else "no"
    print(f"valid       {verdict} ({result['stage']}: {result['reason']})")
    print(
        f"timings     encode {ms('encode')} | ttft {ms('ttft')} | total {ms('total')} | "
        f"parse {ms('parse')} | project {ms('project')}"
    )


def run(args: argparse.Namespace) -> int:
    """Handler of ``jaxfly ground``."""
    import json

    import cv2

    from jaxfly.grounding.backend_types import GroundingRequest
    from jaxfly.grounding.backends import make_backend, oracle_key
    from jaxfly.grounding.grid import get_grid_mode
    from jaxfly.grounding.imageio import load_depth, load_rgb
    from jaxfly.grounding.pipeline import ground_once
    from jaxfly.grounding.project import make_projection_params
    from jaxfly.world.camera import d435i_colour, from_pinhole

    image = load_rgb(args.image)
    depth = load_depth(args.depth, args.depth_scale)
    height, width = image.shape[:2]
    if args.intrinsics:
        intrinsics = from_pinhole(width, height, *_floats(args.intrinsics, 4, "intrinsics"))
    else:
        intrinsics = d435i_colour(width, height)
    range_options = {
        k: v
        for k, v in (("depth_min_m", args.depth_min), ("depth_max_m", args.depth_max))
        if v is not None
    }
    params = make_projection_params(
        altitude_band_m=args.altitude_band, clamp_altitude=not args.reject_altitude, **range_options
    )
    segmentation, key = None, None
    if args.backend == "oracle":
        if not args.segmentation:
            raise ValueError("--backend oracle needs --segmentation MASK.png (non-zero = referent)")
        mask = cv2.imread(args.segmentation, cv2.IMREAD_GRAYSCALE)
        if mask is None:
            raise ValueError(f"cannot read the segmentation {args.segmentation}")
        segmentation, key = mask > 0, oracle_key(args.seed, 0)
    request = GroundingRequest(
        image=image,
        instruction=args.instruction,
        grid=get_grid_mode(args.grid),
        segmentation=segmentation,
        key=key,
    )
    with make_backend(args.backend, **_backend_options(args)) as backend:
        result = ground_once(backend, request, depth, intrinsics, _pose(args), params).to_dict()
    if args.json:
        nonfinite: list[str] = []
        ready = json_ready({k: v for k, v in result.items() if k != "t"}, nonfinite=nonfinite)
        if nonfinite:  # JSON has no NaN or infinity: the values are null, and this says why
            ready["nonfinite"] = nonfinite
        print(json.dumps(ready, allow_nan=False))
    else:
        _print_text(result, args.backend)
    return 0 if result["valid"] else 1
