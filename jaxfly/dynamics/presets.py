"""Named airframes: ``crazyflie`` (l2f's nominal model), ``micro`` (~250 g) and ``x500`` (~2 kg).

All presets use the RAPTOR motor order [front-right, back-right, back-left, front-left] and FLU
body axes; the yaw-torque directions alternate (-, +, -, +) in that order.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np

from jaxfly.dynamics.airframe import Airframe, make_airframe

_TORQUE_DIRECTIONS = [[0, 0, -1], [0, 0, 1], [0, 0, -1], [0, 0, 1]]
_THRUST_DIRECTIONS = [[0, 0, 1]] * 4
_GRAVITY = [0.0, 0.0, -9.81]


def _x_layout(half_diagonal_xy: float) -> list[list[float]]:
    """Rotor positions of an X frame, order FR, BR, BL, FL (x forward, y left)."""
    d = half_diagonal_xy
    return [[d, -d, 0.0], [-d, -d, 0.0], [-d, d, 0.0], [d, d, 0.0]]


def crazyflie() -> Airframe:
    """Bitcraze Crazyflie 2.x, exactly l2f's nominal model.

    Source: l2f ``parameters/dynamics/crazyflie.h`` (rl-tools): take-off mass 27 g + SD deck 1.7 g
    + SD card 0.3 g + flow deck 1.6 g, identified thrust curve, J from CAD, motor time constants
    read off the manufacturer's step response (rising ~0.055 s, falling ~0.249 s).
    """
    return make_airframe(
        mass=0.027 + 0.0017 + 0.0003 + 0.0016,
        inertia=[9.416556729130406e-06, 9.644051701582312e-06, 1.745951732253285e-05],
        rotor_positions=_x_layout(0.028),
        rotor_thrust_directions=_THRUST_DIRECTIONS,
        rotor_torque_directions=_TORQUE_DIRECTIONS,
        thrust_coefficients=[[0.00352526, 0.01437313, 0.09223048]] * 4,
        torque_constant=[4.665e-3] * 4,
        motor_tau_rise=[0.05545454545454546] * 4,
        motor_tau_fall=[0.24939393939393945] * 4,
        action_min=0.0,
        action_max=1.0,
        gravity=_GRAVITY,
        disturbance_force_std=0.0,
    )


def micro() -> Airframe:
    """A ~250 g, 3-inch class micro quadrotor.

    Source: the Crazyflie scaled to 0.25 kg by l2f's own domain-randomisation rules
    (``10_sample_initial_parameters.h``): rotor distance scales with the cube root of the mass
    ratio (2.02x, 57 mm arm projections, 160 mm motor-to-motor diagonal, typical of 3-inch frames),
    thrust-to-weight 3.5 (quadratic curve, c2 only), torque-to-inertia 500 rad/s^2 (mid-range of
    RAPTOR's 40-1200), J_zz/J_xx = 1.85 as on the Crazyflie, k_tau 0.01 m, and the faster motor
    lag of brushless micros (rise 0.03 s, fall 0.06 s; in RAPTOR's ranges).
    """
    mass = 0.25
    scale = (mass / 0.0306) ** (1.0 / 3.0)
    arm = 0.028 * scale
    max_thrust_rotor = 3.5 * mass * 9.81 / 4
    jxx = arm * math.sqrt(2.0) * max_thrust_rotor / 500.0
    return make_airframe(
        mass=mass,
        inertia=[jxx, jxx, 1.85 * jxx],
        rotor_positions=_x_layout(arm),
        rotor_thrust_directions=_THRUST_DIRECTIONS,
        rotor_torque_directions=_TORQUE_DIRECTIONS,
        thrust_coefficients=[[0.0, 0.0, max_thrust_rotor]] * 4,
        torque_constant=[0.01] * 4,
        motor_tau_rise=[0.03] * 4,
        motor_tau_fall=[0.06] * 4,
        action_min=0.0,
        action_max=1.0,
        gravity=_GRAVITY,
        disturbance_force_std=0.0,
    )


def x500() -> Airframe:
    """Holybro X500-class frame, 2 kg: l2f's identified ``x500::real`` model.

    Source: l2f ``parameters/dynamics/x500_real.h`` (rl-tools, from the RAPTOR authors' system
    identification), reordered from PX4's motor order to FR, BR, BL, FL: 500 mm diagonal
    (0.1768 m arm projections), quadratic thrust 15.93 N per rotor at full command (T/W 3.25),
    k_tau 0.108 m as identified, motor time constant 0.054 s both ways,
    J = diag(2.1705e-2, 2.1304e-2, 3.9396e-2) kg m^2 (the header's J_xx literal ``2.1705-2`` is a
    typo; its J_inv entry 46.07 confirms 2.1705e-2).
    """
    return make_airframe(
        mass=2.0,
        inertia=[2.1705e-2, 2.1304e-2, 0.039396244],
        rotor_positions=_x_layout(0.176776695296636),
        rotor_thrust_directions=_THRUST_DIRECTIONS,
        rotor_torque_directions=_TORQUE_DIRECTIONS,
        thrust_coefficients=[[0.0, 0.0, 15.926119900619797]] * 4,
        torque_constant=[1.0847e-1] * 4,
        motor_tau_rise=[0.054] * 4,
        motor_tau_fall=[0.054] * 4,
        action_min=0.0,
        action_max=1.0,
        gravity=_GRAVITY,
        disturbance_force_std=0.0,
    )


# One plain registry of named airframes.
PRESETS: dict[str, Callable[[], Airframe]] = {
    "crazyflie": crazyflie,
    "micro": micro,
    "x500": x500,
}


def get_preset(name: str) -> Airframe:
    """Returns the named preset airframe.

    Raises:
        ValueError: For an unknown name, listing the known ones.
    """
    if name not in PRESETS:
        raise ValueError(f"unknown airframe {name!r}; known: {', '.join(sorted(PRESETS))}")
    return PRESETS[name]()


def preset_summary(airframe: Airframe) -> dict[str, float]:
    """A few derived figures (for docs and CLI output)."""
    return {
        "mass_kg": float(np.asarray(airframe.mass)),
        "thrust_to_weight": float(np.asarray(airframe.thrust_to_weight())),
        "torque_to_inertia": float(np.asarray(airframe.torque_to_inertia())),
        "hover_command": float(np.asarray(airframe.hover_command())),
    }
