"""Onboard test fixtures: a geometric controller, a cuttable UDP relay, a bridge-vehicle pair.

The geometric controller (Lee et al. 2010, SE(3) tracking with an exact rotor allocation) is an
independent, analytic controller for the simulated vehicle, so that the MAVLink tests do not depend
on a learned policy's accuracy; RAPTOR itself is tested through the same vehicle separately.
"""

from __future__ import annotations

import select
import socket
import threading
import time
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp

from jaxfly.dynamics import Airframe, QuadState, rotation_matrix
from jaxfly.hw.bridge_config import BridgeEvent, MavlinkConfig
from jaxfly.hw.mavlink import MavlinkBridge
from jaxfly.hw.sitl.physics import Controller, Reference
from jaxfly.hw.sitl.vehicle import SitlConfig, SitlVehicle


def geometric_params(airframe: Airframe) -> dict[str, jax.Array]:
    """Allocation inverse and physical constants for :func:`geometric_step`."""
    r = airframe.rotor_positions
    k = airframe.torque_constant * airframe.rotor_torque_directions[:, 2]
    allocation = jnp.stack([jnp.ones(4), r[:, 1], -r[:, 0], k])  # [T, tau_x, tau_y, tau_z] = A f
    return {
        "allocation_inv": jnp.linalg.inv(allocation),
        "mass": airframe.mass,
        "inertia": airframe.inertia,
        "gravity": jnp.linalg.norm(airframe.gravity),
        "coefficients": airframe.thrust_coefficients,
        "action_min": airframe.action_min,
        "action_max": airframe.action_max,
    }


def _vee(m: jax.Array) -> jax.Array:
    return jnp.array([m[2, 1], m[0, 2], m[1, 0]])


def geometric_step(
    params: dict[str, jax.Array], carry: jax.Array, state: QuadState, ref: Reference
) -> tuple[jax.Array, jax.Array]:
    """One step of the SE(3) controller: ``(carry, action in [-1, 1])``."""
    kp, kd, k_att, k_rate = 4.0, 3.5, 60.0, 14.0
    pos_err = jnp.clip(ref.position - state.position, -1.0, 1.0)
    accel = kp * pos_err + kd * (ref.velocity - state.velocity)
    accel = accel + jnp.array([0.0, 0.0, params["gravity"]])
    rot = rotation_matrix(state.quaternion)
    thrust = params["mass"] * jnp.dot(accel, rot[:, 2])
    b3 = accel / jnp.linalg.norm(accel)
    b1c = jnp.array([jnp.cos(ref.yaw), jnp.sin(ref.yaw), 0.0])
    b2 = jnp.cross(b3, b1c)
    b2 = b2 / jnp.linalg.norm(b2)
    rot_des = jnp.stack([jnp.cross(b2, b3), b2, b3], axis=1)
    e_rot = 0.5 * _vee(rot_des.T @ rot - rot.T @ rot_des)
    torque = params["inertia"] * (-k_att * e_rot - k_rate * state.angular_velocity)
    forces = params["allocation_inv"] @ jnp.concatenate([thrust[None], torque])
    c = params["coefficients"]
    c0, c1, c2 = c[:, 0] - jnp.maximum(forces, 0.0), c[:, 1], c[:, 2]
    u = (-c1 + jnp.sqrt(jnp.maximum(c1 * c1 - 4 * c2 * c0, 0.0))) / (2 * c2)
    span = params["action_max"] - params["action_min"]
    action = 2.0 * (u - params["action_min"]) / span - 1.0
    return carry, jnp.clip(action, -1.0, 1.0)


def geometric_controller(airframe: Airframe) -> Controller:
    """The geometric controller for ``airframe`` behind the vehicle's controller interface."""
    return Controller(
        name="geometric",
        params=geometric_params(airframe),
        init_carry=_zero_carry,
        step=geometric_step,
    )


def _zero_carry(params: Any, airframe: Airframe, state: QuadState) -> jax.Array:
    del params, airframe
    return jnp.zeros((), state.position.dtype)


class UdpRelay:
    """A UDP relay between a client and a vehicle that a test can cut and restore.

    The vehicle sends to :attr:`vehicle_side` port; the relay forwards to ``client`` from its
    client-side socket, and forwards the client's replies to the vehicle's last address.
    """

    def __init__(
        self, client: tuple[str, int], drop: Callable[[bytes], bool] | None = None
    ) -> None:
        """Starts relaying.

        Args:
            client: The client's address (where the vehicle's traffic goes).
            drop: Called with each client-to-vehicle datagram; True drops it (lossy link).
        """
        self.client = client
        self.drop = drop
        self.dropped = 0
        self.vehicle_sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.vehicle_sock.bind(("127.0.0.1", 0))
        self.client_sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.client_sock.bind(("127.0.0.1", 0))
        self.vehicle_addr: tuple[str, int] | None = None
        self.cut = threading.Event()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    @property
    def vehicle_side(self) -> tuple[str, int]:
        """Where the vehicle must send."""
        return self.vehicle_sock.getsockname()

    def _run(self) -> None:
        socks = [self.vehicle_sock, self.client_sock]
        deadline = time.monotonic() + 120.0  # bounded: no test runs this long
        for _ in range(10_000_000):  # bounded in count and time
            if self._stop.is_set() or time.monotonic() > deadline:
                break
            ready, _, _ = select.select(socks, [], [], 0.05)
            for sock in ready:
                data, addr = sock.recvfrom(65535)
                if self.cut.is_set():
                    continue
                if sock is self.vehicle_sock:
                    self.vehicle_addr = addr
                    self.client_sock.sendto(data, self.client)
                elif self.drop is not None and self.drop(data):
                    self.dropped += 1
                elif self.vehicle_addr is not None:
                    self.vehicle_sock.sendto(data, self.vehicle_addr)

    def close(self) -> None:
        """Stops the relay."""
        self._stop.set()
        self._thread.join(timeout=2.0)
        self.vehicle_sock.close()
        self.client_sock.close()


def wait_until(predicate: Any, timeout: float, period: float = 0.02) -> bool:
    """Polls ``predicate`` until true or ``timeout`` s passed (bounded in time and count)."""
    deadline = time.monotonic() + timeout
    for _ in range(int(timeout / period) + 2):
        if predicate():
            return True
        if time.monotonic() >= deadline:
            break
        time.sleep(period)
    return bool(predicate())


def make_pair(
    controller: Controller,
    config: MavlinkConfig | None = None,
    relay: bool = False,
    drop: Callable[[bytes], bool] | None = None,
    on_event: Callable[[BridgeEvent], None] | None = None,
) -> tuple[MavlinkBridge, SitlVehicle, UdpRelay | None]:
    """A started bridge and ``jaxfly sitl`` vehicle on ephemeral loopback ports.

    With ``relay`` the vehicle talks through a :class:`UdpRelay` that ``drop`` can make lossy.
    """
    bridge = MavlinkBridge("udpin:127.0.0.1:0", config or MavlinkConfig(), on_event=on_event)
    bridge_addr = bridge.endpoint.transport.local_address
    link = UdpRelay(bridge_addr, drop) if relay else None
    target = link.vehicle_side if link else bridge_addr
    vehicle = SitlVehicle(SitlConfig(target=target, bind=("127.0.0.1", 0)), controller)
    vehicle.start()
    bridge.start()
    return bridge, vehicle, link
