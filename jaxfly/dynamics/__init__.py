"""Quadrotor dynamics: airframes, the l2f-exact analytic model and the MJX model.

Everything here is written for one drone; batch with ``jax.vmap`` at the edge.
"""

from jaxfly.dynamics.airframe import (
    N_ROTORS,
    Airframe,
    index_airframe,
    make_airframe,
    stack_airframes,
    validate_airframe,
)
from jaxfly.dynamics.analytic import DEFAULT_DT, action_to_command, step
from jaxfly.dynamics.presets import PRESETS, crazyflie, get_preset, micro, x500
from jaxfly.dynamics.randomize import (
    RAPTOR_RANGES,
    RandomizationRanges,
    sample_airframes,
    sample_disturbance,
)
from jaxfly.dynamics.setpoint import Setpoint, hold
from jaxfly.dynamics.state import (
    QuadState,
    attitude_error,
    hover_state,
    quaternion_multiply,
    rotation_matrix,
    yaw_quaternion,
)

__all__ = [
    "Setpoint",
    "hold",
    "DEFAULT_DT",
    "N_ROTORS",
    "PRESETS",
    "RAPTOR_RANGES",
    "Airframe",
    "QuadState",
    "RandomizationRanges",
    "action_to_command",
    "attitude_error",
    "crazyflie",
    "get_preset",
    "hover_state",
    "index_airframe",
    "make_airframe",
    "micro",
    "quaternion_multiply",
    "rotation_matrix",
    "sample_airframes",
    "sample_disturbance",
    "stack_airframes",
    "step",
    "validate_airframe",
    "x500",
    "yaw_quaternion",
]
