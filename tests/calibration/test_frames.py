import numpy as np
import pytest

from xray6d.errors import FrameMismatchError
from xray6d.calibration.frames import Pose, check_transform, invert_transform, make_transform
from xray6d.calibration.rotations import euler_to_matrix


def random_pose(rng, to, frm):
    return Pose(make_transform(euler_to_matrix(rng.uniform(-3, 3, 3)), rng.uniform(-500, 500, 3)), to, frm)


def test_chain_composes_and_names():
    rng = np.random.default_rng(0)
    a, b, c = random_pose(rng, "src", "det"), random_pose(rng, "det", "cam"), random_pose(rng, "cam", "board")
    T = a @ b @ c
    assert T.name == "T_src_from_board"
    p = rng.uniform(-100, 100, (5, 3))
    assert np.allclose(T @ p, a @ (b @ (c @ p)))


def test_mismatched_frames_raise():
    rng = np.random.default_rng(1)
    with pytest.raises(FrameMismatchError, match="T_src_from_det @ T_cam_from_board"):
        random_pose(rng, "src", "det") @ random_pose(rng, "cam", "board")


def test_inverse_is_exact():
    rng = np.random.default_rng(2)
    for _ in range(20):
        T = random_pose(rng, "a", "b")
        assert np.allclose((T @ T.inverse()).matrix, np.eye(4), atol=1e-12)
        assert np.allclose(invert_transform(T.matrix), np.linalg.inv(T.matrix), atol=1e-9)
        assert T.inverse().name == "T_b_from_a"


def test_dict_round_trip_and_rvec():
    T = random_pose(np.random.default_rng(3), "cam", "board")
    U = Pose.from_dict(T.to_dict())
    assert U.name == T.name and np.array_equal(U.matrix, T.matrix)
    assert np.allclose(Pose.from_rvec_tvec(T.rvec, T.t, "cam", "board").matrix, T.matrix)


def test_not_rigid_is_refused():
    with pytest.raises(ValueError, match="reflection"):
        check_transform(np.diag([1.0, 1.0, -1.0, 1.0]))
    with pytest.raises(ValueError, match="orthonormal"):
        check_transform(np.diag([2.0, 1.0, 1.0, 1.0]))
