"""Fault campaigns: ``jaxfly sitl``, the reply parser and the HTTP backends under seeded fuzzing.

``jaxfly bench faults --fuzz`` runs the full-size campaigns the tests run small (1e5 inputs each by
default; the tests take a few thousand):

- ``sitl``: seeded MAVLink datagrams (:mod:`jaxfly.hw.sitl.fuzz`) against a flying in-process
  vehicle over loopback UDP. Findings: the vehicle's loop ending, telemetry that is not finite or
  does not re-pack, messages that could not be packed, a stream that does not come back at its
  default rate afterwards.
- ``parse``: seeded replies (:mod:`jaxfly.grounding.fuzz`) through ``parse_reply``. Findings: an
  exception, a valid parse outside the contract; the slowest parse is reported.
- ``http``: seeded payload mutations served verbatim by the replay server on 127.0.0.1 to both
  backends. Findings: an exception out of ``query``, a reply that is neither text nor an error.
- ``closed_loop`` (not run unless named): ``--episodes`` batched lab episodes, each with one
  injected fault (VLM garbage, timeouts and latency spikes, depth dropouts and NaNs, odometry
  loss and jumps, link loss; :mod:`jaxfly.bench.faults_closed_loop`). Findings: an unsafe commit,
  a collision; the report counts episodes by fault and outcome.

The exit status is 1 when any campaign found something (the report lists the first few).
"""

from __future__ import annotations

import argparse
import random
import time
from collections import Counter
from typing import Any

import numpy as np

from jaxfly import xla_cpu
from jaxfly.bench import faults_closed_loop
from jaxfly.bench.common import (
    CAMPAIGN_EXAMPLES,
    campaign_result,
    device_description,
    percentile,
    print_table,
    write_report,
)
from jaxfly.dynamics import get_preset
from jaxfly.grounding.backend_types import GroundingRequest
from jaxfly.grounding.backends import make_backend
from jaxfly.grounding.fuzz import JSON, contract_problem, payload_mutations, random_reply
from jaxfly.grounding.grid import GRID_MODES
from jaxfly.grounding.parse import parse_reply
from jaxfly.grounding.replay_server import ReplayServer, ScriptedReply
from jaxfly.hw import px4
from jaxfly.hw.sitl.client import SitlClient
from jaxfly.hw.sitl.controllers import get_controller
from jaxfly.hw.sitl.fuzz import campaign, telemetry_problems
from jaxfly.hw.sitl.telemetry_out import DEFAULT_RATES
from jaxfly.hw.sitl.vehicle import SitlConfig, SitlVehicle
from jaxfly.sim.vln_faults import FAULTS

CAMPAIGNS = ("sitl", "parse", "http", "closed_loop")
DEFAULT_CAMPAIGNS = ("sitl", "parse", "http")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The command line of ``jaxfly bench faults``."""
    parser.add_argument("--fuzz", action="store_true", help="run the seeded fuzz campaigns")
    parser.add_argument("--inputs", type=int, default=100_000, help="inputs per campaign")
    parser.add_argument("--seed", type=int, default=0, help="seed of every campaign")
    parser.add_argument(
        "--campaigns", default=",".join(DEFAULT_CAMPAIGNS), help=f"comma-separated, of {CAMPAIGNS}"
    )
    parser.add_argument(
        "--episodes", type=int, default=10_000, help="closed_loop: faulted episodes"
    )
    parser.add_argument(
        "--batch", type=int, default=4096, help="closed_loop: episodes per compiled batch"
    )
    parser.add_argument(
        "--duration", type=float, default=30.0, help="closed_loop: episode timeout [s]"
    )
    parser.add_argument(
        "--faults", default=",".join(FAULTS), help=f"closed_loop: fault kinds, of {FAULTS}"
    )
    parser.add_argument("--controller", default="cascade", help="the sitl vehicle's controller")
    parser.add_argument("--json", default=None, help="write the report here")


def _parse_campaign(n: int, seed: int) -> dict[str, Any]:
    grid, rng = GRID_MODES["3x3"], random.Random(seed)
    findings, seconds, slowest, valid = [], [], (0.0, 0), 0
    for _ in range(n):
        text = random_reply(rng)
        t0 = time.perf_counter()
        try:
            parsed = parse_reply(text, grid)
        except Exception as err:  # noqa: BLE001 - an exception is the finding
            findings.append(f"{type(err).__name__}: {err} on {text[:60]!r}")
            continue
        dt = time.perf_counter() - t0
        seconds.append(dt)
        slowest = max(slowest, (dt, len(text)))
        valid += parsed.valid
        if (problem := contract_problem(parsed, grid)) is not None:
            findings.append(f"{problem} on {text[:60]!r}")
    return campaign_result(
        n,
        findings,
        valid=valid,
        parse_p50_us=percentile(seconds, 50) * 1e6,
        parse_p99_us=percentile(seconds, 99) * 1e6,
        parse_max_ms=slowest[0] * 1e3,
        slowest_chars=slowest[1],
    )


def _http_campaign(n: int, seed: int) -> dict[str, Any]:
    image = np.random.default_rng(seed).integers(0, 255, size=(48, 64, 3), dtype=np.uint8)
    request = GroundingRequest(image=image, instruction="go to the trash bin")
    cases = payload_mutations(random.Random(seed), n)
    findings, outcomes, seconds = [], Counter(), []
    with ReplayServer() as server:
        for name in ("openai", "ollama"):
            for stream in (True, False):
                part = [c for c in cases if c[0] == name and (c[1] != JSON) == stream]
                url = server.openai_url if name == "openai" else server.url
                with make_backend(name, url=url, stream=stream, timeout_s=2.0) as backend:
                    for start in range(0, len(part), 500):  # the server cycles a script of 500
                        batch = part[start : start + 500]
                        server.set_replies([ScriptedReply(raw_body=b, raw_content_type=t)
                                            for _, t, b in batch])  # fmt: skip
                        for _, _, body in batch:
                            t0 = time.perf_counter()
                            try:
                                reply = backend.query(request)
                            except Exception as err:  # noqa: BLE001 - the finding
                                findings.append(f"{type(err).__name__}: {err} on {body[:60]!r}")
                                continue
                            seconds.append(time.perf_counter() - t0)
                            outcomes["text" if reply.ok else "error"] += 1
                            if reply.ok != (reply.error is None) or not (reply.ok or reply.error):
                                findings.append(f"neither text nor error: {reply!r}")
    return campaign_result(
        len(cases),
        findings,
        **dict(outcomes),
        query_p50_ms=percentile(seconds, 50) * 1e3 if seconds else None,
        query_max_ms=max(seconds) * 1e3 if seconds else None,
    )


def _sitl_campaign(n: int, seed: int, controller_name: str) -> dict[str, Any]:
    xla_cpu.synchronous_dispatch()  # as `jaxfly sitl` runs

    client = SitlClient()
    controller = get_controller(controller_name, get_preset("x500"))
    vehicle = SitlVehicle(SitlConfig(target=client.address, bind=("127.0.0.1", 0)), controller)
    findings: list[str] = []
    try:
        vehicle.start()
        client.take_off(1.5)
        t0, steps = time.monotonic(), vehicle.steps
        sent, received = campaign(client, n, seed)
        wall, stepped = time.monotonic() - t0, vehicle.steps - steps
        alive = vehicle._thread is not None and vehicle._thread.is_alive()
        if not alive:
            findings.append("the vehicle's loop ended")
        findings += telemetry_problems(received, client.mav)
        for mid in DEFAULT_RATES:  # every stream back at its default: all of them must come
            client.command(px4.MAV_CMD_SET_MESSAGE_INTERVAL, float(mid), 0.0)
        tail = client.collect(2.2)
        findings += telemetry_problems(tail, client.mav)
        missing = {name for name, _ in DEFAULT_RATES.values()} - {m.get_type() for m in tail}
        if missing:
            findings.append(f"streams missing after the campaign: {sorted(missing)}")
        if vehicle.streams.pack_failures:
            findings.append(f"{vehicle.streams.pack_failures} messages could not be packed")
        return campaign_result(
            sent,
            findings,
            wall_s=wall,
            real_time_factor=stepped * vehicle.config.dt / wall,  # sim time over wall time
            link=vehicle.endpoint.counters.as_dict(),
            rejected=vehicle.rejected,
            top_rejections=vehicle.rejections.most_common(CAMPAIGN_EXAMPLES),
            crashes=vehicle.crashes[:CAMPAIGN_EXAMPLES],
            crash_count=len(vehicle.crashes),
        )
    finally:
        vehicle.stop()
        client.close()


def run(args: argparse.Namespace) -> int:
    """Runs the campaigns, prints a table and writes the JSON report; 1 if anything was found."""
    if not args.fuzz:
        raise ValueError("jaxfly bench faults runs fault campaigns: pass --fuzz")
    if args.inputs < 1:
        raise ValueError(f"--inputs must be >= 1, got {args.inputs}")
    chosen = [c.strip() for c in args.campaigns.split(",") if c.strip()]
    unknown = sorted(set(chosen) - set(CAMPAIGNS))
    if unknown or not chosen:
        raise ValueError(f"--campaigns: unknown {unknown}; choose from {CAMPAIGNS}")
    results: dict[str, dict[str, Any]] = {}
    for name in chosen:
        t0 = time.perf_counter()
        if name == "sitl":
            results[name] = _sitl_campaign(args.inputs, args.seed, args.controller)
        elif name == "parse":
            results[name] = _parse_campaign(args.inputs, args.seed)
        elif name == "closed_loop":
            kinds = tuple(k.strip() for k in args.faults.split(",") if k.strip())
            results[name] = faults_closed_loop.campaign(
                args.episodes, args.seed, args.batch, args.duration, kinds
            )
        else:
            results[name] = _http_campaign(args.inputs, args.seed)
        results[name]["campaign_s"] = time.perf_counter() - t0
    rows = [{"campaign": k, **{f: v.get(f) for f in ("inputs", "findings", "campaign_s")}}
            for k, v in results.items()]  # fmt: skip
    print_table(rows, ["campaign", "inputs", "findings", "campaign_s"])
    if "closed_loop" in results:
        table = faults_closed_loop.outcome_table(results["closed_loop"])
        print_table(table, ["fault", *faults_closed_loop.OUTCOMES, "episodes"])
    for name, result in results.items():
        for example in result["examples"]:
            print(f"{name}: {example}")
    report = {"benchmark": "faults", "device": device_description(), "seed": args.seed,
              "campaigns": results}  # fmt: skip
    write_report(args.json, report)
    return 1 if any(r["findings"] for r in results.values()) else 0
