"""Onboard loop timing: the 400 Hz policy and the MAVLink bridge, idle and under load.

The run has two phases of ``--duration`` s each. In both, the main thread runs the registry policy
in closed loop with the dynamics at ``--rate`` (RAPTOR's 400 Hz PX4 mode by default), on a fixed
schedule. Each tick sleeps, then spins the last ``--spin-us`` to the scheduled instant, and records:

- the wake-up jitter (actual minus scheduled),
- the policy step latency (jitted ``step`` plus fetching the action),
- the whole tick,
- after the deadline check, two references: the same policy step again on the same inputs
  (``policy_hot``: caches and the core warm, as back-to-back calls are) and a no-op jitted call
  of 4 floats (``floor``: what dispatch alone costs on this machine). The tick's policy step
  runs first after a sleep, which on a virtual machine costs more than the computation.

A tick that ends after the next scheduled instant is a deadline miss.

A :class:`~jaxfly.hw.mavlink.MavlinkBridge` streams setpoints at 50 Hz the whole time, to a
``jaxfly sitl`` vehicle in a subprocess (the flight controller is another computer onboard). Its
stream rate and interval jitter come from the bridge's send times.

The first phase is the reference. In the second, the planner replans at ``--planner-hz`` and
grounding runs at ``--grounding-hz``, each in its own thread, through the real modules
(:mod:`jaxfly.bench.onboard_load`). The report gives the loaded figures, the idle ones, and their
ratio. Targets: policy step p99 <= 100 us, < 0.1 % missed deadlines at 400 Hz.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import time
from typing import Any

import jax
import numpy as np

from jaxfly import compile_cache, xla_cpu
from jaxfly.bench.common import device_description, print_table, write_report
from jaxfly.bench.onboard_load import ProcessLoads, start_loads
from jaxfly.dynamics import get_preset, hover_state, step
from jaxfly.dynamics.setpoint import hold
from jaxfly.hw.mavlink import MavlinkBridge
from jaxfly.hw.telemetry import make_setpoint
from jaxfly.policy.registry import get_policy

COLUMNS = (
    "phase", "ticks", "policy_p50_us", "policy_p99_us", "jitter_p99_us", "tick_p99_us",
    "misses", "miss_pct", "hot_p99_us", "floor_p99_us", "bridge_hz", "bridge_gap_p99_ms",
)  # fmt: skip


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Adds this benchmark's options."""
    parser.add_argument("--policy", default="raptor", help="registry policy (default: raptor)")
    parser.add_argument("--checkpoint", default=None, help="RAPTOR checkpoint.h5")
    parser.add_argument("--airframe", default="x500", help="airframe preset of the closed loop")
    parser.add_argument("--rate", type=int, default=400, help="policy rate [Hz] (100 or 400)")
    parser.add_argument(
        "--device",
        default="cpu",
        help="device of the policy loop: cpu (default, as onboard) or default",
    )
    parser.add_argument("--duration", type=float, default=10.0, help="seconds per phase")
    parser.add_argument(
        "--spin-us",
        type=float,
        default=0.0,
        help="busy-wait this long before each tick (holds the GIL: threads starve)",
    )
    parser.add_argument(
        "--switch-interval-us",
        type=float,
        default=500.0,
        help="Python's GIL switch interval during the run (CPython default 5000)",
    )
    parser.add_argument(
        "--load-in",
        choices=("process", "thread"),
        default="process",
        help="run planner and grounding in a child process or in threads",
    )
    parser.add_argument("--planner-hz", type=float, default=20.0, help="replanning rate")
    parser.add_argument("--grounding-hz", type=float, default=2.0, help="grounding query rate")
    parser.add_argument(
        "--no-vehicle",
        action="store_true",
        help="skip the bridge and the sitl subprocess (policy loop only)",
    )
    parser.add_argument("--json", default=None, help="write the report here")


def _stats(values_s: np.ndarray, scale: float = 1e6) -> dict[str, float]:
    if values_s.size == 0:
        return {"p50": float("nan"), "p99": float("nan"), "max": float("nan")}
    v = values_s * scale
    return {"p50": float(np.percentile(v, 50)), "p99": float(np.percentile(v, 99)),
            "max": float(np.max(v))}  # fmt: skip


class ClosedLoop:
    """The policy and the dynamics, compiled ahead of time and separately.

    Separate executables let the policy be timed alone. Both run on ``device`` (default the CPU: a
    2k-parameter policy is dispatch-bound, and a GPU would add a transfer to every step).
    """

    def __init__(self, policy_name: str, checkpoint: str | None, airframe: str, rate: int,
                 device: str = "cpu") -> None:  # fmt: skip

        options: dict[str, Any] = {"control_rate_hz": rate}
        if checkpoint is not None:
            options["checkpoint"] = checkpoint
        policy, shared = get_policy(policy_name, **options)
        self.device = jax.devices(device)[0] if device != "default" else jax.devices()[0]
        put = lambda tree: jax.device_put(tree, self.device)  # noqa: E731
        self.airframe = put(get_preset(airframe))
        self.params = put(policy.bind(policy.config, shared, self.airframe))
        self.state = put(hover_state(self.airframe, jax.numpy.array([0.0, 0.0, 1.0])))
        self.carry = put(policy.init(policy.config, self.params, self.airframe, self.state))
        self.setpoint = put(hold(jax.numpy.array([0.1, -0.1, 1.0])))
        dt = 1.0 / rate

        def policy_fn(p: Any, c: Any, s: Any, sp: Any) -> Any:
            return policy.step(policy.config, p, c, s, sp)

        def dynamics_fn(af: Any, s: Any, a: Any) -> Any:
            return step(af, s, a, dt)

        # Ahead-of-time executables: the call skips jit's cache lookup and argument checks.
        self._policy = jax.jit(policy_fn).lower(
            self.params, self.carry, self.state, self.setpoint).compile()  # fmt: skip
        action = jax.device_put(np.zeros(4, np.float32), self.device)
        self._dynamics = jax.jit(dynamics_fn).lower(self.airframe, self.state, action).compile()
        # The reference: the cheapest possible call (4 floats in, 4 out) under the same schedule.
        self._floor = jax.jit(lambda a: a + 1.0).lower(action).compile()
        self._floor_input = action
        self.tick()  # first calls outside the timed loop
        self.tick()

    def tick(self) -> float:
        """One closed-loop tick; returns the policy step's latency [s]."""
        t0 = time.perf_counter()
        self.carry, action = self._policy(self.params, self.carry, self.state, self.setpoint)
        action = np.asarray(action)  # the action leaves the device, as it would to the motors
        latency = time.perf_counter() - t0
        self.state = self._dynamics(self.airframe, self.state, action)
        return latency

    def reference_calls(self) -> tuple[float, float]:
        """Latencies [s] of the policy step again, hot (result dropped), and of a no-op call."""
        t0 = time.perf_counter()
        np.asarray(self._policy(self.params, self.carry, self.state, self.setpoint)[1])
        t1 = time.perf_counter()
        np.asarray(self._floor(self._floor_input))
        return t1 - t0, time.perf_counter() - t1


def run_phase(loop: ClosedLoop, rate: int, duration: float, spin_s: float) -> dict[str, Any]:
    """Runs the fixed-rate loop for ``duration`` s and returns its timing statistics."""
    period = 1.0 / rate
    n = int(duration * rate)
    jitter, policy, tick = np.zeros(n), np.zeros(n), np.zeros(n)
    hot, floor = np.zeros(n), np.zeros(n)
    misses = 0
    start = time.perf_counter() + 0.01
    for k in range(n):
        scheduled = start + k * period
        sleep = scheduled - time.perf_counter() - spin_s
        if sleep > 0:
            time.sleep(sleep)
        while time.perf_counter() < scheduled:
            pass
        woke = time.perf_counter()
        policy[k] = loop.tick()
        done = time.perf_counter()
        jitter[k], tick[k] = woke - scheduled, done - woke
        if done > scheduled + period:
            misses += 1
        hot[k], floor[k] = loop.reference_calls()  # after the deadline check: not in the tick
    return {
        "ticks": n,
        "policy_us": _stats(policy),
        "jitter_us": _stats(jitter),
        "tick_us": _stats(tick),
        "policy_hot_us": _stats(hot),
        "floor_us": _stats(floor),
        "deadline_misses": misses,
        "miss_rate": misses / n,
    }


def bridge_stats(times: list[float], since: float, until: float) -> dict[str, float]:
    """Stream rate [Hz] and send-interval percentiles [ms] between two instants."""
    t = np.array([x for x in times if since <= x <= until])
    if t.size < 2:
        return {"hz": 0.0, "gap_p50_ms": float("nan"), "gap_p99_ms": float("nan")}
    gaps = np.diff(t) * 1e3
    return {"hz": (t.size - 1) / (t[-1] - t[0]), "gap_p50_ms": float(np.percentile(gaps, 50)),
            "gap_p99_ms": float(np.percentile(gaps, 99))}  # fmt: skip


def _start_vehicle(bridge_port: int) -> subprocess.Popen:
    # Runs until terminated: the load process may take a while to compile on a busy machine.
    cmd = [
        sys.executable,
        "-m",
        "jaxfly",
        "sitl",
        "--udp",
        f"127.0.0.1:{bridge_port}",
        "--bind",
        "127.0.0.1:0",
        "--controller",
        "cascade",
    ]
    return subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)


def run(args: argparse.Namespace) -> int:
    """Runs both phases and reports."""
    xla_cpu.hoist_small_loops()  # before JAX starts: one plan per call (see jaxfly.xla_cpu)
    # A fixed-rate loop: no worker-thread wake-up per call.
    args.synchronous_dispatch = xla_cpu.synchronous_dispatch()

    if args.rate not in (100, 400) or args.duration <= 0:
        raise ValueError("--rate must be 100 or 400 and --duration > 0")
    if args.switch_interval_us <= 0:
        raise ValueError("--switch-interval-us must be > 0")
    previous_interval = sys.getswitchinterval()
    sys.setswitchinterval(args.switch_interval_us * 1e-6)
    try:
        return _run(args, ProcessLoads if args.load_in == "process" else start_loads)
    finally:
        sys.setswitchinterval(previous_interval)


def _run(args: argparse.Namespace, start_loads: Any) -> int:
    """Both phases with the load started by ``start_loads(planner_hz, grounding_hz)``."""
    loop = ClosedLoop(args.policy, args.checkpoint, args.airframe, args.rate, args.device)
    bridge = vehicle = None
    if not args.no_vehicle:
        bridge = MavlinkBridge("udpin:127.0.0.1:0").start()
        vehicle = _start_vehicle(bridge.endpoint.transport.local_address[1])
        bridge.wait_vehicle(timeout=60.0)
        bridge.start_offboard()
        bridge.arm()
        bridge.set_setpoint(make_setpoint([0.0, 0.0, 1.0]))
    rows, phases = [], {}
    t_start = time.monotonic()
    try:
        for phase in ("idle", "loaded"):
            loads = start_loads(args.planner_hz, args.grounding_hz) if phase == "loaded" else None
            t0 = time.monotonic()
            result = run_phase(loop, args.rate, args.duration, args.spin_us * 1e-6)
            t1 = time.monotonic()
            if loads is not None:
                result["loads"] = loads.stop()
            if bridge is not None:
                result["bridge"] = bridge_stats(list(bridge.setpoint_times), t0, t1)
                result["bridge"]["events"] = [e.kind for e in bridge.events if t0 <= e.time <= t1]
            phases[phase] = result
            rows.append(_row(phase, result))
    finally:
        if bridge is not None:
            bridge.close()
        if vehicle is not None:
            vehicle.terminate()
            vehicle.wait(timeout=10)
    idle_p99, loaded_p99 = (phases[p]["policy_us"]["p99"] for p in ("idle", "loaded"))
    report = {
        "device": device_description(),
        "compile_cache": compile_cache.in_use(),
        "policy_device": str(loop.device),
        "policy": args.policy,
        "rate_hz": args.rate,
        "duration_s": args.duration,
        "load_in": args.load_in,
        "switch_interval_us": args.switch_interval_us,
        "phases": phases,
        "policy_p99_loaded_over_idle": loaded_p99 / idle_p99,
        "policy_p99_over_floor_p99": idle_p99 / phases["idle"]["floor_us"]["p99"],
        "synchronous_dispatch": args.synchronous_dispatch,
        "targets": {"policy_p99_us": 100.0, "miss_rate": 0.001},
        "bridge_events": []
        if bridge is None
        else [(round(e.time - t_start, 3), e.kind, e.detail) for e in bridge.events],
    }
    print_table(rows, COLUMNS)
    print(f"policy p99 loaded / idle: {report['policy_p99_loaded_over_idle']:.2f}")
    print(f"policy p99 / no-op call p99 (idle): {report['policy_p99_over_floor_p99']:.2f}")
    write_report(args.json, report)
    return 0


def _row(phase: str, r: dict[str, Any]) -> dict[str, Any]:
    bridge = r.get("bridge", {"hz": float("nan"), "gap_p99_ms": float("nan")})
    return {
        "phase": phase,
        "ticks": r["ticks"],
        "policy_p50_us": round(r["policy_us"]["p50"], 1),
        "policy_p99_us": round(r["policy_us"]["p99"], 1),
        "jitter_p99_us": round(r["jitter_us"]["p99"], 1),
        "tick_p99_us": round(r["tick_us"]["p99"], 1),
        "misses": r["deadline_misses"],
        "miss_pct": round(100.0 * r["miss_rate"], 3),
        "hot_p99_us": round(r["policy_hot_us"]["p99"], 1),
        "floor_p99_us": round(r["floor_us"]["p99"], 1),
        "bridge_hz": round(bridge["hz"], 1),
        "bridge_gap_p99_ms": round(bridge["gap_p99_ms"], 2),
    }
