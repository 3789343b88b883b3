"""``jaxfly sitl`` survives every datagram: extreme setpoints, crashes, and a seeded fuzz campaign.

Over loopback UDP, as a client would: setpoints that overflow or exceed any speed are rejected with
their reason and never flown; fast ones are flown at PX4's limits; crashes (the floor at speed,
leaving the world, a non-finite state) are states the vehicle reports, not process exits; and a few
thousand random datagrams (random bytes, every message with random and extreme fields, frames of
the wrong length) leave the vehicle running with finite, packable telemetry.
"""

from __future__ import annotations

import itertools
import math
import subprocess
import sys
from collections.abc import Iterator

import jax.numpy as jnp
import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink

from jaxfly.dynamics import get_preset
from jaxfly.hw import px4
from jaxfly.hw.sitl import params
from jaxfly.hw.sitl.client import VELOCITY_MASK, SitlClient
from jaxfly.hw.sitl.fuzz import REBOOT, campaign, finite, telemetry_problems
from jaxfly.hw.sitl.physics import Controller
from jaxfly.hw.sitl.telemetry_out import DEFAULT_RATES, MAV_STATE_EMERGENCY, MAV_STATE_STANDBY
from jaxfly.hw.sitl.vehicle import SitlConfig, SitlVehicle
from tests.onboard_fixtures import geometric_controller, geometric_step

FORCE = float(px4.ARM_FORCE_MAGIC)


def _vehicle(controller: Controller, client: SitlClient, **config: object) -> SitlVehicle:
    cfg = SitlConfig(target=client.address, bind=("127.0.0.1", 0), **config)
    return SitlVehicle(cfg, controller).start()


@pytest.fixture(scope="module")
def flying() -> Iterator[tuple[SitlClient, SitlVehicle]]:
    client = SitlClient()
    vehicle = _vehicle(geometric_controller(get_preset("x500")), client)
    try:
        client.take_off(1.5)
        yield client, vehicle
    finally:
        vehicle.stop()
        client.close()


def _speeds(msgs: list, last: int | None = None) -> tuple[float, float, float]:
    """Largest horizontal speed, climb and sink rates in LOCAL_POSITION_NED (the ``last`` few)."""
    pos = [m for m in msgs if m.get_type() == "LOCAL_POSITION_NED"][-last if last else 0 :]
    assert pos and all(finite(m) for m in pos)
    return (max(math.hypot(m.vx, m.vy) for m in pos), max(-m.vz for m in pos),
            max(m.vz for m in pos))  # fmt: skip


def test_overflowing_setpoints_are_rejected_with_a_reason_and_never_flown(flying) -> None:  # noqa: ANN001
    client, vehicle = flying
    hover = client.setpoint(z=-1.5)
    for vx in (3.4e38, 400.0):  # the reported ones: overflow, and faster than telemetry can say
        before = vehicle.rejected
        alternate = itertools.cycle([client.setpoint(VELOCITY_MASK, vx=vx), hover])
        msgs = client.stream(1.5, lambda alternate=alternate: next(alternate))
        assert vehicle.rejected - before >= 30, vehicle.rejections
        assert any(f"setpoint: vx {vx:.3g} outside" in key for key in vehicle.rejections)
        horizontal, climb, sink = _speeds(msgs)
        assert horizontal < 0.5 and climb < 0.5 and sink < 0.5  # still hovering
    assert vehicle._thread.is_alive() and not vehicle.crashes
    assert any("rejected setpoint: vx" in m.text for m in client.statustext)
    assert client.latest["HEARTBEAT"].custom_mode == px4.encode_custom_mode(px4.MODES["OFFBOARD"])


def test_fast_setpoints_are_flown_at_px4s_limits(flying) -> None:  # noqa: ANN001
    client, vehicle = flying
    limits = params.setpoint_limits(vehicle.params)
    # 60 m/s north, up, down: the reference moves at 12, 3 and 1.5 m/s at most and gets there;
    # the vehicle follows it (the fixture's controller overshoots a reversal by up to ~40 %).
    phases = [
        ((60.0, 0.0), limits.xy_vel, 0),
        ((0.0, -60.0), limits.z_vel_up, 1),
        ((0.0, 60.0), limits.z_vel_down, 2),
    ]  # (north, down), limit, index in _speeds
    for (north, down), limit, which in phases:
        sp, refs = client.setpoint(VELOCITY_MASK, vx=north, vz=down), []
        msgs = client.stream(3.5, lambda sp=sp, refs=refs: refs.append(vehicle.reference) or sp)
        ned = np.array([[r.velocity[1], r.velocity[0], -r.velocity[2]] for r in refs])
        axis, sign = (0, 1.0) if north else (2, math.copysign(1.0, down))
        assert np.max(ned[:, axis] * sign) <= limit + 1e-9  # never faster than the limit
        assert ned[-1, axis] * sign == pytest.approx(limit)  # and at it
        assert _speeds(msgs)[which] < 1.5 * limit
        assert _speeds(msgs, last=5)[which] > 0.8 * limit  # the vehicle flies it
    pos = client.latest["LOCAL_POSITION_NED"]
    client.stream(1.0, client.setpoint(x=pos.x, y=pos.y, z=-1.5))  # brake
    assert not vehicle.crashes and vehicle._thread.is_alive()


def test_hitting_the_floor_at_speed_is_a_reported_crash_and_a_reboot_clears_it(flying) -> None:  # noqa: ANN001
    client, vehicle = flying
    assert client.command(px4.MAV_CMD_COMPONENT_ARM_DISARM, 0.0, FORCE) == 0  # cut in the air
    crash = client.wait(lambda m: m.get_type() == "STATUSTEXT" and "Crash" in m.text, 5.0)
    assert crash is not None and crash.severity == 2 and "hit the floor at" in crash.text
    beat = client.wait(lambda m: m.get_type() == "HEARTBEAT", 2.0)
    assert beat.system_status == MAV_STATE_EMERGENCY and not beat.base_mode & 128
    ext = client.wait(lambda m: m.get_type() == "EXTENDED_SYS_STATE", 2.0)
    assert ext.landed_state == 1  # on the ground
    assert all(finite(m) for m in client.collect(0.3))
    denied = mavlink.MAV_RESULT_DENIED
    assert client.command(px4.MAV_CMD_COMPONENT_ARM_DISARM, 1.0, FORCE) == denied
    assert client.command(REBOOT, 1.0) == 0
    beat = client.wait(lambda m: m.get_type() == "HEARTBEAT", 2.0)
    assert beat.system_status == MAV_STATE_STANDBY
    np.testing.assert_allclose(vehicle.snapshot.position, 0.0, atol=1e-6)  # back at the start
    client.take_off(1.5)  # and it flies again


def _nan_on_command(params_: dict, carry: object, state: object, ref: object) -> tuple:
    """The geometric controller, except that a yaw reference above 3 rad gives NaN commands."""
    carry, action = geometric_step(params_, carry, state, ref)
    return carry, jnp.where(ref.yaw > 3.0, jnp.nan, action)


def test_leaving_the_world_and_a_non_finite_state_are_crashes_not_exits() -> None:
    client = SitlClient()
    airframe = get_preset("x500")
    base = geometric_controller(airframe)
    controller = base._replace(name="nan-on-command", step=_nan_on_command)
    vehicle = _vehicle(controller, client, initial_position=(999.5, 0.0, 0.0))  # at the edge
    try:
        client.take_off(1.0, east=999.5)
        client.stream(1.5, client.setpoint(VELOCITY_MASK, vy=5.0))  # east, out of the world
        assert vehicle.crashes and vehicle.crashes[0].startswith("left the world")
        assert any("Crash: left the world" in m.text for m in client.statustext)
        assert client.command(REBOOT, 1.0) == 0
        client.take_off(1.0, east=999.5)
        # NED yaw -1.5 rad is ENU yaw 3.07 rad: the controller's commands become NaN.
        client.stream(1.0, client.setpoint(px4.TYPE_MASK_POS_VEL_YAW, y=999.5, z=-1.0, yaw=-1.5))
        assert vehicle.crashes[1:] == ["non-finite state"]
        assert all(finite(m) for m in client.collect(0.5))
        assert vehicle._thread.is_alive() and vehicle.streams.pack_failures == 0
    finally:
        vehicle.stop()
        client.close()


# --- the fuzz campaign ------------------------------------------------------------------------


def test_seeded_datagram_fuzz_leaves_the_vehicle_running_with_finite_telemetry(flying) -> None:  # noqa: ANN001
    client, vehicle = flying
    steps = vehicle.steps
    sent, seen = campaign(client, 3000, seed=2024)
    assert sent > 2500
    assert vehicle._thread.is_alive(), "the vehicle's loop ended"
    counters = vehicle.endpoint.counters
    assert counters.bad_data > 100 and counters.truncated > 50 and counters.messages > 1000
    assert vehicle.rejected > 0 and vehicle.streams.pack_failures == 0
    # It kept stepping (how close to real time under a flood: `jaxfly bench faults` reports it).
    assert vehicle.steps - steps >= 50
    assert telemetry_problems(seen, client.mav) == []
    # Every stream back at its default: all of them come, finite and packable again.
    for mid in DEFAULT_RATES:
        client.command(px4.MAV_CMD_SET_MESSAGE_INTERVAL, float(mid), 0.0)
    tail = client.collect(2.2)  # HOME_POSITION comes at 0.5 Hz
    kinds = {m.get_type() for m in tail}
    assert {name for name, _ in DEFAULT_RATES.values()} <= kinds, kinds
    assert telemetry_problems(tail, client.mav) == []  # finite, and packable as received
    state = vehicle.snapshot
    assert all(np.all(np.isfinite(np.asarray(x))) for x in (state.position, state.velocity))


def test_the_cli_vehicle_survives_the_reported_setpoints() -> None:
    # The report: `jaxfly sitl` exited 1.4 s after a velocity-only setpoint of 3.4e38 m/s, and
    # when a 400 m/s one had it flying too fast for GLOBAL_POSITION_INT.
    client = SitlClient()
    port = client.address[1]
    cmd = [sys.executable, "-m", "jaxfly", "sitl", "--udp", f"127.0.0.1:{port}", "--bind",
           "127.0.0.1:0", "--controller", "cascade", "--duration", "60"]  # fmt: skip
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        client.take_off(1.5, wait_s=90.0)
        for vx in (3.4e38, 400.0):
            msgs = client.stream(2.0, client.setpoint(VELOCITY_MASK, vx=vx))
            assert proc.poll() is None, proc.communicate()[0][-2000:]
            globals_ = [m for m in msgs if m.get_type() == "GLOBAL_POSITION_INT"]
            assert globals_ and all(abs(m.vx) < 100 for m in globals_)  # cm/s: it is not flying
        assert any("rejected setpoint: vx" in m.text for m in client.statustext)
    finally:
        proc.terminate()
        out = proc.communicate(timeout=20)[0]
        client.close()
    assert "Traceback" not in out, out[-2000:]
