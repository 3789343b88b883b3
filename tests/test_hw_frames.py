"""ENU/FLU <-> NED/FRD conversions: known values, scipy as the reference, round trips."""

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from jaxfly.hw import frames

# Matrices written out by hand from the frame definitions (x east/north, ...), not from the module.
R_NED_ENU = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
R_FLU_FRD = np.diag([1.0, -1.0, -1.0])
TOL = 1e-12  # float64 arithmetic on O(1) values: a few ulps

finite = st.floats(-1e3, 1e3, allow_nan=False)
vec3 = st.lists(finite, min_size=3, max_size=3)
quat = st.lists(st.floats(-1.0, 1.0), min_size=4, max_size=4).filter(
    lambda q: np.linalg.norm(q) > 1e-3
)


def as_matrix(q_wxyz: np.ndarray) -> np.ndarray:
    """Rotation matrix of a (w, x, y, z) quaternion through scipy (x, y, z, w order)."""
    q = np.asarray(q_wxyz)
    return Rotation.from_quat([q[1], q[2], q[3], q[0]]).as_matrix()


def test_world_vectors_known_values() -> None:
    np.testing.assert_array_equal(frames.enu_to_ned([1.0, 0.0, 0.0]), [0.0, 1.0, 0.0])  # east
    np.testing.assert_array_equal(frames.enu_to_ned([0.0, 1.0, 0.0]), [1.0, 0.0, 0.0])  # north
    np.testing.assert_array_equal(frames.enu_to_ned([0.0, 0.0, 2.0]), [0.0, 0.0, -2.0])  # up
    np.testing.assert_array_equal(frames.ned_to_enu([3.0, 4.0, -5.0]), [4.0, 3.0, 5.0])


def test_body_vectors_known_values() -> None:
    # A left turn (positive yaw rate about FLU z up) is a negative yaw rate about FRD z down.
    np.testing.assert_array_equal(frames.flu_to_frd([0.1, 0.2, 0.3]), [0.1, -0.2, -0.3])
    np.testing.assert_array_equal(frames.frd_to_flu([0.1, -0.2, -0.3]), [0.1, 0.2, 0.3])


def test_batched_vectors_keep_shape() -> None:
    v = np.arange(24.0).reshape(2, 4, 3)
    out = frames.enu_to_ned(v)
    assert out.shape == (2, 4, 3)
    np.testing.assert_array_equal(out, v @ R_NED_ENU.T)


def test_wrong_shape_is_rejected() -> None:
    with pytest.raises(ValueError, match="3-vector"):
        frames.enu_to_ned([1.0, 2.0])
    with pytest.raises(ValueError, match="quaternion"):
        frames.quaternion_enu_flu_to_ned_frd([1.0, 0.0, 0.0])
    with pytest.raises(ValueError, match="non-zero"):
        frames.canonical_quaternion([0.0, 0.0, 0.0, 0.0])


def test_identity_attitude_faces_east_in_ned() -> None:
    # Level, nose east: NED yaw +90 deg, q = (cos 45, 0, 0, sin 45).
    q = frames.quaternion_enu_flu_to_ned_frd([1.0, 0.0, 0.0, 0.0])
    s = math.sqrt(0.5)
    np.testing.assert_allclose(q, [s, 0.0, 0.0, s], atol=TOL)
    # Level, nose north in ENU (yaw +90) is the NED identity.
    q_north = frames.quaternion_enu_flu_to_ned_frd(frames.yaw_quaternion(math.pi / 2))
    np.testing.assert_allclose(q_north, [1.0, 0.0, 0.0, 0.0], atol=TOL)


def test_yaw_known_values() -> None:
    np.testing.assert_allclose(frames.yaw_enu_to_ned(0.0), math.pi / 2, atol=TOL)  # east
    np.testing.assert_allclose(frames.yaw_enu_to_ned(math.pi / 2), 0.0, atol=TOL)  # north
    np.testing.assert_allclose(frames.yaw_enu_to_ned(math.pi), -math.pi / 2, atol=TOL)  # west
    np.testing.assert_allclose(frames.yaw_ned_to_enu(math.pi), -math.pi / 2, atol=TOL)  # south


@settings(max_examples=100, deadline=None)
@given(quat)
def test_quaternion_conversion_matches_matrix_reference(q: list[float]) -> None:
    q = np.asarray(q)
    q_ned = frames.quaternion_enu_flu_to_ned_frd(q)
    expected = R_NED_ENU @ as_matrix(q) @ R_FLU_FRD
    np.testing.assert_allclose(as_matrix(q_ned), expected, atol=1e-9)
    assert q_ned[0] >= 0.0


@settings(max_examples=100, deadline=None)
@given(quat)
def test_quaternion_round_trip(q: list[float]) -> None:
    q = frames.canonical_quaternion(q)
    back = frames.quaternion_ned_frd_to_enu_flu(frames.quaternion_enu_flu_to_ned_frd(q))
    # Equal up to the sign, which is ambiguous only where w == 0 within rounding.
    assert min(np.abs(back - q).max(), np.abs(back + q).max()) < 1e-12
    assert back[0] >= 0.0


@settings(max_examples=100, deadline=None)
@given(vec3)
def test_vector_round_trips(v: list[float]) -> None:
    np.testing.assert_array_equal(frames.ned_to_enu(frames.enu_to_ned(v)), v)
    np.testing.assert_array_equal(frames.frd_to_flu(frames.flu_to_frd(v)), v)


@settings(max_examples=100, deadline=None)
@given(quat, vec3)
def test_body_vector_rotates_consistently(q: list[float], w_flu: list[float]) -> None:
    # A body vector expressed in the world must be the same physical vector either way.
    q = np.asarray(q)
    world_enu = as_matrix(q) @ np.asarray(w_flu)
    world_ned = as_matrix(frames.quaternion_enu_flu_to_ned_frd(q)) @ frames.flu_to_frd(w_flu)
    np.testing.assert_allclose(
        frames.ned_to_enu(world_ned), world_enu, atol=1e-9 * (1 + max(map(abs, w_flu)))
    )


@settings(max_examples=100, deadline=None)
@given(st.floats(-10.0, 10.0))
def test_yaw_round_trip_and_wrap(yaw: float) -> None:
    back = frames.yaw_ned_to_enu(frames.yaw_enu_to_ned(yaw))
    assert -math.pi <= back < math.pi
    np.testing.assert_allclose(np.cos(back), np.cos(yaw), atol=1e-12)
    np.testing.assert_allclose(np.sin(back), np.sin(yaw), atol=1e-12)


@settings(max_examples=100, deadline=None)
@given(quat)
def test_yaw_of_converted_quaternion_is_converted_yaw(q: list[float]) -> None:
    q = frames.canonical_quaternion(q)
    rpy = frames.quaternion_to_euler(q)
    if abs(abs(rpy[1]) - math.pi / 2) < 1e-3:  # gimbal lock: yaw undefined
        return
    yaw_ned = frames.yaw_of_quaternion(frames.quaternion_enu_flu_to_ned_frd(q))
    expected = frames.yaw_enu_to_ned(rpy[2])
    assert abs(frames.wrap_angle(yaw_ned - expected)) < 1e-9


@settings(max_examples=100, deadline=None)
@given(st.floats(-3.1, 3.1), st.floats(-1.5, 1.5), st.floats(-3.1, 3.1))
def test_euler_matches_scipy_and_round_trips(roll: float, pitch: float, yaw: float) -> None:
    q = frames.euler_to_quaternion([roll, pitch, yaw])
    ref = Rotation.from_euler("ZYX", [yaw, pitch, roll]).as_matrix()
    np.testing.assert_allclose(as_matrix(q), ref, atol=1e-12)
    np.testing.assert_allclose(frames.quaternion_to_euler(q), [roll, pitch, yaw], atol=1e-9)
