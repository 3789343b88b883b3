"""ENU/FLU (jaxfly) <-> NED/FRD (PX4, MAVLink) conversions: the only place frames change.

Everything inside jaxfly is world ENU (x east, y north, z up) with FLU bodies (x forward, y left,
z up); PX4 and MAVLink use world NED (x north, y east, z down) with FRD bodies. The two world frames
differ by the proper rotation ``R_ned_enu = [[0, 1, 0], [1, 0, 0], [0, 0, -1]]`` (a half turn about
the north-east diagonal) and the two body frames by ``R_frd_flu = diag(1, -1, -1)`` (a half turn
about x). Both rotations are their own inverse, so each pair of functions below is one formula.

Quaternions are (w, x, y, z), body to world, and returned with ``w >= 0`` (q and -q are the same
attitude; a canonical sign makes round trips compare bitwise-stable). All functions take arrays with
any leading batch axes and return numpy arrays (float64); this module is the MAVLink boundary, which
runs in plain Python, never under jit.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike

# Half turn about (1, 1, 0)/sqrt(2): maps ENU coordinates to NED coordinates (and back).
_Q_NED_ENU = np.array([0.0, math.sqrt(0.5), math.sqrt(0.5), 0.0])
# Half turn about x: maps FRD coordinates to FLU coordinates (and back).
_Q_FLU_FRD = np.array([0.0, 1.0, 0.0, 0.0])


def _vec3(v: ArrayLike) -> np.ndarray:
    arr = np.asarray(v, dtype=np.float64)
    if arr.shape[-1:] != (3,):
        raise ValueError(f"expected a 3-vector (shape (..., 3)), got shape {arr.shape}")
    return arr


def _quat(q: ArrayLike) -> np.ndarray:
    arr = np.asarray(q, dtype=np.float64)
    if arr.shape[-1:] != (4,):
        raise ValueError(f"expected a quaternion (w, x, y, z) (shape (..., 4)), got {arr.shape}")
    return arr


def enu_to_ned(v: ArrayLike) -> np.ndarray:
    """World vector (position, velocity, acceleration) from ENU to NED: (y, x, -z)."""
    arr = _vec3(v)
    return np.stack([arr[..., 1], arr[..., 0], -arr[..., 2]], axis=-1)


def ned_to_enu(v: ArrayLike) -> np.ndarray:
    """World vector from NED to ENU: (y, x, -z) (the same swap; it is an involution)."""
    return enu_to_ned(v)


def flu_to_frd(v: ArrayLike) -> np.ndarray:
    """Body vector (body rates, body-frame force) from FLU to FRD: (x, -y, -z)."""
    arr = _vec3(v)
    return np.stack([arr[..., 0], -arr[..., 1], -arr[..., 2]], axis=-1)


def frd_to_flu(v: ArrayLike) -> np.ndarray:
    """Body vector from FRD to FLU: (x, -y, -z) (an involution)."""
    return flu_to_frd(v)


def quaternion_multiply(a: ArrayLike, b: ArrayLike) -> np.ndarray:
    """Hamilton product ``a * b`` of (w, x, y, z) quaternions (numpy)."""
    a, b = _quat(a), _quat(b)
    aw, ax, ay, az = a[..., 0], a[..., 1], a[..., 2], a[..., 3]
    bw, bx, by, bz = b[..., 0], b[..., 1], b[..., 2], b[..., 3]
    return np.stack(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ],
        axis=-1,
    )


def canonical_quaternion(q: ArrayLike) -> np.ndarray:
    """Normalises ``q`` and flips its sign so that ``w >= 0``.

    Raises:
        ValueError: For a zero or non-finite quaternion (it is no attitude).
    """
    arr = _quat(q)
    norm = np.linalg.norm(arr, axis=-1, keepdims=True)
    if not np.all(np.isfinite(arr)) or np.any(norm < 1e-9):
        raise ValueError(f"quaternion must be finite and non-zero, got {arr}")
    arr = arr / norm
    return np.where(arr[..., :1] < 0.0, -arr, arr)


def quaternion_enu_flu_to_ned_frd(q_enu_flu: ArrayLike) -> np.ndarray:
    """Attitude (FLU body -> ENU world) to PX4's (FRD body -> NED world).

    ``q_ned_frd = q_ned_enu * q_enu_flu * q_flu_frd``.
    """
    q = quaternion_multiply(quaternion_multiply(_Q_NED_ENU, _quat(q_enu_flu)), _Q_FLU_FRD)
    return canonical_quaternion(q)


def quaternion_ned_frd_to_enu_flu(q_ned_frd: ArrayLike) -> np.ndarray:
    """Attitude (FRD body -> NED world) to jaxfly's (FLU body -> ENU world).

    ``q_enu_flu = q_enu_ned * q_ned_frd * q_frd_flu``; both constant rotations are half turns, so
    they are their own inverses (up to sign).
    """
    q = quaternion_multiply(quaternion_multiply(_Q_NED_ENU, _quat(q_ned_frd)), _Q_FLU_FRD)
    return canonical_quaternion(q)


def wrap_angle(angle: ArrayLike) -> np.ndarray:
    """Wraps angles [rad] to [-pi, pi)."""
    a = np.asarray(angle, dtype=np.float64)
    return (a + math.pi) % (2.0 * math.pi) - math.pi


def yaw_enu_to_ned(yaw_enu: ArrayLike) -> np.ndarray:
    """Heading [rad] from ENU (0 = east, counter-clockwise) to NED (0 = north, clockwise).

    ``psi_ned = pi/2 - psi_enu``, wrapped to [-pi, pi).
    """
    return wrap_angle(0.5 * math.pi - np.asarray(yaw_enu, dtype=np.float64))


def yaw_ned_to_enu(yaw_ned: ArrayLike) -> np.ndarray:
    """Heading [rad] from NED to ENU: ``psi_enu = pi/2 - psi_ned`` (an involution), wrapped."""
    return yaw_enu_to_ned(yaw_ned)


def quaternion_to_euler(q: ArrayLike) -> np.ndarray:
    """Roll, pitch, yaw [rad] (intrinsic z-y'-x'', aerospace convention) of a quaternion.

    Frame agnostic: applied to a NED/FRD quaternion it gives MAVLink's ``ATTITUDE`` angles. Pitch is
    clipped at +-pi/2 (gimbal lock), where roll and yaw are not separately defined.

    Returns:
        Array of shape (..., 3): roll, pitch, yaw.
    """
    w, x, y, z = np.moveaxis(canonical_quaternion(q), -1, 0)
    roll = np.arctan2(2.0 * (w * x + y * z), 1.0 - 2.0 * (x * x + y * y))
    pitch = np.arcsin(np.clip(2.0 * (w * y - z * x), -1.0, 1.0))
    yaw = np.arctan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
    return np.stack([roll, pitch, yaw], axis=-1)


def euler_to_quaternion(rpy: ArrayLike) -> np.ndarray:
    """Quaternion of roll, pitch, yaw [rad] (z-y'-x''); inverse of :func:`quaternion_to_euler`."""
    arr = _vec3(rpy)
    hr, hp, hy = 0.5 * arr[..., 0], 0.5 * arr[..., 1], 0.5 * arr[..., 2]
    cr, sr, cp, sp, cy, sy = np.cos(hr), np.sin(hr), np.cos(hp), np.sin(hp), np.cos(hy), np.sin(hy)
    q = np.stack(
        [
            cr * cp * cy + sr * sp * sy,
            sr * cp * cy - cr * sp * sy,
            cr * sp * cy + sr * cp * sy,
            cr * cp * sy - sr * sp * cy,
        ],
        axis=-1,
    )
    return canonical_quaternion(q)


def yaw_of_quaternion(q: ArrayLike) -> np.ndarray:
    """Heading [rad] of a body-to-world quaternion in its own world frame (ENU or NED)."""
    return quaternion_to_euler(q)[..., 2]


def yaw_quaternion(yaw: ArrayLike) -> np.ndarray:
    """Quaternion of a pure rotation about the world z axis by ``yaw`` [rad]."""
    half = 0.5 * np.asarray(yaw, dtype=np.float64)
    zero = np.zeros_like(half)
    return canonical_quaternion(np.stack([np.cos(half), zero, zero, np.sin(half)], axis=-1))
