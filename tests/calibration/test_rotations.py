import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from xray6d.calibration.rotations import (
    EULER_ORDERS, axis_angle_to_matrix, euler_to_matrix, matrix_to_axis_angle, matrix_to_euler,
    matrix_to_quaternion, matrix_to_rodrigues, quaternion_to_matrix, rodrigues_to_matrix, rotation_about,
    rotation_angle_between,
)

angle = st.floats(-np.pi, np.pi, allow_nan=False)
rvecs = st.tuples(angle, angle, angle).map(np.array)


@settings(max_examples=200, deadline=None)
@given(st.tuples(st.floats(-3.1, 3.1), st.floats(-1.5, 1.5), st.floats(-3.1, 3.1)), st.sampled_from(EULER_ORDERS))
def test_euler_round_trip(angles, order):
    R = euler_to_matrix(angles, order)
    assert np.allclose(R.T @ R, np.eye(3), atol=1e-12)
    assert np.allclose(euler_to_matrix(matrix_to_euler(R, order), order), R, atol=1e-9)


def test_euler_order_is_extrinsic():
    a, b, c = 0.3, -0.2, 0.9
    R = euler_to_matrix([a, b, c], "xyz")
    assert np.allclose(R, rotation_about("z", c) @ rotation_about("y", b) @ rotation_about("x", a))


def test_rotation_about_z_turns_x_into_y():
    assert np.allclose(rotation_about("z", np.pi / 2) @ [1, 0, 0], [0, 1, 0])


@settings(max_examples=200, deadline=None)
@given(rvecs)
def test_rodrigues_quaternion_axis_angle_agree(r):
    R = rodrigues_to_matrix(r)
    assert np.allclose(rodrigues_to_matrix(matrix_to_rodrigues(R)), R, atol=1e-9)
    q = matrix_to_quaternion(R)
    assert q[0] >= 0 and np.isclose(np.linalg.norm(q), 1)
    assert np.allclose(quaternion_to_matrix(q), R, atol=1e-9)
    axis, ang = matrix_to_axis_angle(R)
    assert np.allclose(axis_angle_to_matrix(axis, ang), R, atol=1e-9)


def test_angle_between_is_geodesic():
    R = rotation_about("y", 0.25)
    assert np.isclose(rotation_angle_between(np.eye(3), R), 0.25)
    assert rotation_angle_between(R, R) < 1e-12


def test_bad_inputs_raise():
    with pytest.raises(ValueError, match="allowed"):
        euler_to_matrix([0, 0, 0], "xxz")
    with pytest.raises(ValueError):
        quaternion_to_matrix([0, 0, 0, 0])
    with pytest.raises(ValueError):
        axis_angle_to_matrix([0, 0, 0], 1.0)
