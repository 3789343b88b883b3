"""Reference trajectories: frozen dataclasses mapping time [s] to a :class:`Setpoint`.

Each is hashable (a static jit argument) and traceable in ``t``; velocities and accelerations are
the analytic derivatives of the positions, so trackers get exact feedforward.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from jaxfly.dynamics.setpoint import Setpoint

Vector = tuple[float, float, float]


def _vec(v: Vector, like: jax.Array) -> jax.Array:
    return jnp.asarray(v, dtype=jnp.result_type(like, jnp.float32))


@dataclasses.dataclass(frozen=True)
class Hold:
    """Hold a fixed position with a fixed yaw."""

    position: Vector = (0.0, 0.0, 0.0)
    yaw: float = 0.0

    def __call__(self, t: jax.Array) -> Setpoint:
        """The setpoint at time ``t``."""
        p = _vec(self.position, t)
        zeros = jnp.zeros_like(p)
        return Setpoint(
            position=p, velocity=zeros, acceleration=zeros, yaw=jnp.asarray(self.yaw, p.dtype)
        )


@dataclasses.dataclass(frozen=True)
class Step:
    """Hold ``start`` until ``t_step``, then jump to ``end`` (a setpoint step, no feedforward)."""

    start: Vector = (0.0, 0.0, 1.0)
    end: Vector = (1.0, 1.0, 1.5)
    t_step: float = 1.0
    yaw: float = 0.0

    def __call__(self, t: jax.Array) -> Setpoint:
        """The setpoint at time ``t``."""
        p = jnp.where(t < self.t_step, _vec(self.start, t), _vec(self.end, t))
        zeros = jnp.zeros_like(p)
        return Setpoint(
            position=p, velocity=zeros, acceleration=zeros, yaw=jnp.asarray(self.yaw, p.dtype)
        )


@dataclasses.dataclass(frozen=True)
class Lissajous:
    """``p_i = center_i + amplitude_i sin(harmonic_i * phase)``, phase ramped up from rest.

    The phase advances at ``2 pi / period`` rad/s after a ramp of ``ramp_s`` seconds during which
    the phase rate grows linearly from zero, so the reference starts at rest and its velocity is
    continuous. Harmonics (1, 2, 0) draw a figure eight in the horizontal plane.
    """

    center: Vector = (0.0, 0.0, 1.0)
    amplitude: Vector = (1.0, 0.5, 0.0)
    harmonics: Vector = (1.0, 2.0, 0.0)
    period_s: float = 6.0
    ramp_s: float = 2.0
    yaw: float = 0.0

    def _phase(self, t: jax.Array) -> tuple[jax.Array, jax.Array, jax.Array]:
        omega = 2.0 * jnp.pi / self.period_s
        ramp = max(self.ramp_s, 1e-9)
        in_ramp = t < ramp
        phase = omega * jnp.where(in_ramp, t * t / (2.0 * ramp), t - 0.5 * ramp)
        rate = omega * jnp.where(in_ramp, t / ramp, 1.0)
        accel = jnp.where(in_ramp, omega / ramp, 0.0)
        return phase, rate, accel

    def __call__(self, t: jax.Array) -> Setpoint:
        """The setpoint at time ``t`` with exact velocity and acceleration feedforward."""
        phase, rate, phase_accel = self._phase(t)
        amp, harm = _vec(self.amplitude, t), _vec(self.harmonics, t)
        arg = harm * phase
        position = _vec(self.center, t) + amp * jnp.sin(arg)
        velocity = amp * harm * jnp.cos(arg) * rate
        acceleration = (
            amp * harm * jnp.cos(arg) * phase_accel - amp * harm * harm * jnp.sin(arg) * rate * rate
        )
        return Setpoint(
            position=position,
            velocity=velocity,
            acceleration=acceleration,
            yaw=jnp.asarray(self.yaw, position.dtype),
        )
