"""The bridge's settings and its event records (immutable, hashable)."""

from __future__ import annotations

import dataclasses

from jaxfly.hw import failsafe


@dataclasses.dataclass(frozen=True)
class MavlinkConfig:
    """The MAVLink bridge's settings (hashable, immutable).

    Attributes:
        source_system: Our MAVLink system id (a companion shares the vehicle's, as MAVROS does).
        source_component: Our component id (191 = MAV_COMP_ID_ONBOARD_COMPUTER).
        vehicle_system: The flight controller's system id (PX4 ``MAV_SYS_ID``); None: the first
            autopilot heard.
        vehicle_component: The flight controller's component id (1 = autopilot).
        heartbeat_hz: Our heartbeat rate (MAVLink's standard 1 Hz).
        setpoint_hz: Setpoint stream rate; PX4 needs > 2 Hz, 20-50 Hz is usual.
        warmup_s: Streaming time before the OFFBOARD switch (PX4 wants > 1 s).
        command_timeout_s: Wait for one COMMAND_ACK.
        command_retries: Extra attempts after a timeout (MAVLink's command protocol retransmits
            with an increasing ``confirmation``).
        mode_timeout_s: Wait for the heartbeat to show a commanded mode or arming state.
        setpoint_stale_s: An upstream setpoint older than this has its velocity zeroed (holding
            its position): a stale moving reference must not keep pushing the vehicle.
        geofence_min: Lower corner (ENU) of the box setpoints must stay in, or None.
        geofence_max: Upper corner (ENU), or None.
        failsafe: Failsafe thresholds.
    """

    source_system: int = 1
    source_component: int = 191
    vehicle_system: int | None = 1
    vehicle_component: int = 1
    heartbeat_hz: float = 1.0
    setpoint_hz: float = 50.0
    warmup_s: float = 1.2
    command_timeout_s: float = 0.5
    command_retries: int = 3
    mode_timeout_s: float = 3.0
    setpoint_stale_s: float = 0.5
    geofence_min: tuple[float, float, float] | None = None
    geofence_max: tuple[float, float, float] | None = None
    failsafe: failsafe.FailsafeConfig = failsafe.FailsafeConfig()

    def __post_init__(self) -> None:
        if self.setpoint_hz < 20.0:
            raise ValueError(f"setpoint_hz must be >= 20 (PX4 offboard), got {self.setpoint_hz}")
        if not 0.2 <= self.heartbeat_hz <= 10.0:
            raise ValueError(f"heartbeat_hz must be in [0.2, 10], got {self.heartbeat_hz}")
        if (self.geofence_min is None) != (self.geofence_max is None):
            raise ValueError("give both geofence_min and geofence_max, or neither")


@dataclasses.dataclass(frozen=True)
class BridgeEvent:
    """A structured record of something the bridge noticed (for logs and callers)."""

    time: float
    kind: str
    detail: str = ""
