"""The MAVLink command protocol, client side: COMMAND_LONG out, COMMAND_ACK in, retries.

One command is in flight at a time (MAVLink's command protocol allows one outstanding command per
target). Each attempt waits ``timeout_s`` for the ack. A timed-out attempt is resent with
``confirmation`` incremented, as the protocol prescribes. ``MAV_RESULT_IN_PROGRESS`` extends the
wait instead of ending it.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from typing import Any

from jaxfly.hw import px4
from jaxfly.hw.endpoint import MavEndpoint

MAV_RESULT_ACCEPTED = 0
MAV_RESULT_IN_PROGRESS = 5


class CommandError(RuntimeError):
    """A command was refused by the vehicle or never acknowledged."""


def px4_command_name(command: int) -> str:
    """A readable name of a MAV_CMD id."""
    names = {v: k for k, v in vars(px4).items() if k.startswith("MAV_CMD_")}
    return names.get(command, f"MAV_CMD {command}")


def mode_params(name: str) -> tuple[float, float, float]:
    """DO_SET_MODE's param1..3 for a PX4 mode: custom-mode flag, main mode, sub mode."""
    mode = px4.mode_from_name(name)
    return float(px4.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED), float(mode.main), float(mode.sub)


class CommandChannel:
    """Sends commands and matches their acks (fed by the receive thread through :meth:`on_ack`)."""

    def __init__(
        self,
        endpoint: MavEndpoint,
        target: Callable[[], tuple[int, int]],
        timeout_s: float,
        retries: int,
    ) -> None:
        """Sets up the channel.

        Args:
            endpoint: Where commands go.
            target: Returns the (system, component) to address now.
            timeout_s: Wait for one ack.
            retries: Extra attempts after a timeout.
        """
        self._endpoint, self._target = endpoint, target
        self.timeout_s, self.retries = timeout_s, retries
        self._ack = threading.Condition()
        self._acks: dict[int, tuple[int, float]] = {}
        self._one_at_a_time = threading.Lock()

    def on_ack(self, msg: Any, now: float) -> None:
        """Records a COMMAND_ACK (called by the receive thread)."""
        with self._ack:
            self._acks[msg.command] = (msg.result, now)
            self._ack.notify_all()

    def send(self, command: int, params: tuple[float, ...], confirmation: int = 0) -> None:
        """Sends one COMMAND_LONG without waiting (for fire-and-forget repeats)."""
        p = (*params, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)[:7]
        system, component = self._target()
        msg = self._endpoint.encode("command_long", system, component, command, confirmation, *p)
        self._endpoint.send(msg)

    def command(self, command: int, *params: float) -> int:
        """Sends ``COMMAND_LONG`` and waits for its ``COMMAND_ACK``, retrying on timeouts.

        Returns:
            The ``MAV_RESULT`` (0 = accepted).

        Raises:
            CommandError: If no ack came after all attempts.
        """
        with self._one_at_a_time:
            for attempt in range(self.retries + 1):
                sent_at = time.monotonic()
                self.send(command, tuple(params), attempt)
                result = self._wait_ack(command, sent_at)
                if result is not None:
                    return result
        name = px4_command_name(command)
        raise CommandError(f"{name}: no COMMAND_ACK after {self.retries + 1} attempts")

    def require_accepted(self, command: int, *params: float) -> None:
        """:meth:`command`, raising CommandError unless the result is ACCEPTED."""
        result = self.command(command, *params)
        if result != MAV_RESULT_ACCEPTED:
            name = px4.MAV_RESULT_NAMES.get(result, str(result))
            raise CommandError(f"{px4_command_name(command)} refused by the vehicle: {name}")

    def _wait_ack(self, command: int, sent_at: float) -> int | None:
        deadline = sent_at + self.timeout_s
        with self._ack:
            while True:
                ack = self._acks.get(command)
                if ack is not None and ack[1] >= sent_at:
                    if ack[0] != MAV_RESULT_IN_PROGRESS:
                        return ack[0]
                    deadline = max(deadline, ack[1] + self.timeout_s)  # still working: wait on
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    return None
                self._ack.wait(remaining)
