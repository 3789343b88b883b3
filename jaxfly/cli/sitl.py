"""``jaxfly sitl``: a MAVLink vehicle (PX4's offboard subset) over jaxfly's dynamics."""

from __future__ import annotations

import argparse
import time


def register(subparsers: argparse._SubParsersAction) -> None:
    """Adds the ``sitl`` subcommand."""
    parser = subparsers.add_parser(
        "sitl",
        help="run a simulated PX4 vehicle over MAVLink/UDP (fly it with pymavlink, MAVSDK, jaxfly)",
        description=(
            "A MAVLink vehicle backed by jaxfly's dynamics with RAPTOR tracking the offboard "
            "setpoints. Like PX4 SITL it sends to --udp and answers whoever talks back: listen "
            "with pymavlink 'udpin:0.0.0.0:14540' or MAVSDK 'udpin://0.0.0.0:14540'."
        ),
    )
    parser.add_argument(
        "--udp",
        default="127.0.0.1:14540",
        metavar="HOST:PORT",
        help="where to send telemetry (default: PX4's offboard port)",
    )
    parser.add_argument(
        "--bind",
        default="0.0.0.0:0",
        metavar="HOST:PORT",
        help="local address (default: an ephemeral port, as PX4 instance ports)",
    )
    parser.add_argument("--airframe", default="x500", help="airframe preset (default: x500)")
    parser.add_argument(
        "--controller",
        default="raptor",
        help="low-level controller from the registry (default: raptor)",
    )
    parser.add_argument(
        "--checkpoint",
        default=None,
        help="RAPTOR checkpoint.h5 (default: the one foundation-policy installs)",
    )
    parser.add_argument("--system-id", type=int, default=1, help="MAVLink system id (MAV_SYS_ID)")
    parser.add_argument(
        "--duration",
        type=float,
        default=None,
        help="stop after this many seconds (default: run until Ctrl-C)",
    )
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Runs the vehicle until Ctrl-C or ``--duration``."""
    from jaxfly import xla_cpu

    xla_cpu.synchronous_dispatch()  # a fixed-rate loop (see jaxfly.xla_cpu)
    from jaxfly.dynamics import get_preset
    from jaxfly.hw.link import parse_host_port
    from jaxfly.hw.sitl.controllers import get_controller
    from jaxfly.hw.sitl.vehicle import SitlConfig, SitlVehicle

    if not 1 <= args.system_id <= 250:
        raise ValueError(f"--system-id must be in 1..250, got {args.system_id}")
    if args.duration is not None and args.duration <= 0:
        raise ValueError(f"--duration must be > 0, got {args.duration}")
    config = SitlConfig(
        target=parse_host_port(args.udp),
        bind=parse_host_port(args.bind),
        system_id=args.system_id,
        airframe=args.airframe,
    )
    controller = get_controller(args.controller, get_preset(args.airframe), args.checkpoint)
    vehicle = SitlVehicle(config, controller)
    host, port = vehicle.local_address
    print(
        f"jaxfly sitl: {args.airframe} flown by {controller.name}, system {args.system_id}, "
        f"sending to {args.udp} from {host}:{port}",
        flush=True,
    )
    start = time.monotonic()
    try:
        vehicle.run(duration=args.duration)
    except KeyboardInterrupt:
        pass
    finally:
        vehicle.endpoint.close()
    wall = time.monotonic() - start
    rate = vehicle.steps / wall if wall > 0 else 0.0
    print(
        f"jaxfly sitl: {vehicle.steps} steps in {wall:.1f} s ({rate:.0f} Hz), "
        f"{vehicle.overruns} overrun steps, link {vehicle.endpoint.counters.as_dict()}",
        flush=True,
    )
    return 0
