"""Import and export of l2f's parameter JSON, so any l2f airframe loads and ours load into l2f.

l2f (``l2f.parameters_to_json`` / ``parameters_from_json``) writes one document with the sections
``dynamics``, ``integration``, ``mdp``, ``disturbances``, ``domain_randomization`` and
``trajectory``; its reader needs every key. The airframe lives in ``dynamics`` (per-rotor arrays,
``mass``, ``gravity``, full ``J`` and ``J_inv``, ``action_limit``) plus the random-force std in
``disturbances``. Export fills the other sections from the l2f 2.0.18 defaults shipped in
``data/l2f_parameters_template.json`` (as written by l2f itself), or from a template you pass.

Precision: jaxfly writes full precision. l2f 2.0.18's own writer prints six fixed decimals, so a
file written *by l2f* carries small values (a micro quadrotor's inertia) with few significant
digits; such files load, with the digits they have.
"""

from __future__ import annotations

import copy
import json
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from jaxfly.dynamics.airframe import Airframe, make_airframe

_TEMPLATE_RESOURCE = "l2f_parameters_template.json"


def l2f_template() -> dict[str, Any]:
    """The full l2f 2.0.18 default parameter document (Crazyflie, 100 Hz)."""
    text = resources.files("jaxfly.dynamics.data").joinpath(_TEMPLATE_RESOURCE).read_text()
    return json.loads(text)


def _load_document(source: dict[str, Any] | str | Path) -> dict[str, Any]:
    if isinstance(source, dict):
        return source
    text = str(source)
    if isinstance(source, Path) or not text.lstrip().startswith("{"):
        path = Path(source)
        if not path.is_file():
            raise FileNotFoundError(f"l2f parameter file not found: {path}")
        text = path.read_text()
    try:
        return json.loads(text)
    except json.JSONDecodeError as err:
        raise ValueError(f"not valid l2f parameter JSON: {err}") from err


def _require(section: dict[str, Any], key: str, where: str) -> Any:
    if key not in section:
        raise ValueError(f"l2f parameters: missing key {where}.{key}")
    return section[key]


def airframe_from_l2f(source: dict[str, Any] | str | Path) -> Airframe:
    """Reads an :class:`Airframe` from l2f parameter JSON (document, text or file path).

    Accepts the full document or only its ``dynamics`` section.

    Raises:
        ValueError: If a key is missing, the inertia is not diagonal, or a value is invalid.
        FileNotFoundError: If a path does not exist.
    """
    doc = _load_document(source)
    dyn = doc.get("dynamics", doc)
    inertia = np.asarray(_require(dyn, "J", "dynamics"), dtype=float)
    if inertia.shape != (3, 3):
        raise ValueError(f"l2f parameters: dynamics.J must be 3x3, got shape {inertia.shape}")
    off_diagonal = inertia - np.diag(np.diag(inertia))
    if np.any(np.abs(off_diagonal) > 1e-12 * np.max(np.abs(inertia))):
        raise ValueError(
            "l2f parameters: dynamics.J has off-diagonal terms; jaxfly needs a diagonal inertia"
        )
    limits = _require(dyn, "action_limit", "dynamics")
    force_std = doc.get("disturbances", {}).get("random_force", {}).get("std", 0.0)
    return make_airframe(
        mass=_require(dyn, "mass", "dynamics"),
        inertia=np.diag(inertia),
        rotor_positions=_require(dyn, "rotor_positions", "dynamics"),
        rotor_thrust_directions=_require(dyn, "rotor_thrust_directions", "dynamics"),
        rotor_torque_directions=_require(dyn, "rotor_torque_directions", "dynamics"),
        thrust_coefficients=_require(dyn, "rotor_thrust_coefficients", "dynamics"),
        torque_constant=_require(dyn, "rotor_torque_constants", "dynamics"),
        motor_tau_rise=_require(dyn, "rotor_time_constants_rising", "dynamics"),
        motor_tau_fall=_require(dyn, "rotor_time_constants_falling", "dynamics"),
        action_min=_require(limits, "min", "dynamics.action_limit"),
        action_max=_require(limits, "max", "dynamics.action_limit"),
        gravity=_require(dyn, "gravity", "dynamics"),
        disturbance_force_std=force_std,
    )


def airframe_to_l2f(
    airframe: Airframe, template: dict[str, Any] | None = None, dt: float | None = None
) -> dict[str, Any]:
    """Writes an airframe into a full l2f parameter document.

    Args:
        airframe: A single airframe.
        template: Document whose non-airframe sections are kept (default: l2f's defaults).
        dt: Integration step to write [s]; default: keep the template's.

    Returns:
        The document (a dict; ``json.dumps`` it for ``l2f.parameters_from_json``).
    """
    if airframe.batch_shape:
        raise ValueError("airframe_to_l2f writes one airframe; index the batch first")
    doc = copy.deepcopy(template if template is not None else l2f_template())
    dyn = doc["dynamics"]
    inertia = np.asarray(airframe.inertia, dtype=float)
    dyn.update(
        rotor_positions=np.asarray(airframe.rotor_positions).tolist(),
        rotor_thrust_directions=np.asarray(airframe.rotor_thrust_directions).tolist(),
        rotor_torque_directions=np.asarray(airframe.rotor_torque_directions).tolist(),
        rotor_thrust_coefficients=np.asarray(airframe.thrust_coefficients).tolist(),
        rotor_torque_constants=np.asarray(airframe.torque_constant).tolist(),
        rotor_time_constants_rising=np.asarray(airframe.motor_tau_rise).tolist(),
        rotor_time_constants_falling=np.asarray(airframe.motor_tau_fall).tolist(),
        mass=float(np.asarray(airframe.mass)),
        gravity=np.asarray(airframe.gravity).tolist(),
        J=np.diag(inertia).tolist(),
        J_inv=np.diag(1.0 / inertia).tolist(),
        hovering_throttle_relative=float(np.asarray(airframe.hover_command())),
        action_limit={
            "min": float(np.asarray(airframe.action_min)),
            "max": float(np.asarray(airframe.action_max)),
        },
    )
    doc.setdefault("disturbances", {}).setdefault("random_force", {"mean": 0.0, "std": 0.0})
    doc["disturbances"]["random_force"]["std"] = float(np.asarray(airframe.disturbance_force_std))
    if dt is not None:
        doc["integration"]["dt"] = float(dt)
    return doc
