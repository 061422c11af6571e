"""Rotation conversions: Rodrigues vectors, Euler angles in a stated order, quaternions, axis-angle.

All functions work in radians and on float64 arrays; rotation matrices are (3, 3) and act on column vectors.
Euler angles are *extrinsic*: ``order="xyz"`` rotates first about the fixed x axis, then the fixed y axis, then the
fixed z axis, so ``R = Rz(c) @ Ry(b) @ Rx(a)`` for angles ``(a, b, c)``. That is the order the C-arm models use.
Quaternions are scalar-first ``(w, x, y, z)``.
"""

from __future__ import annotations

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

EULER_ORDERS = ("xyz", "xzy", "yxz", "yzx", "zxy", "zyx")


def _check_matrix(R: np.ndarray) -> np.ndarray:
    R = np.asarray(R, dtype=np.float64)
    if R.shape != (3, 3) or not np.all(np.isfinite(R)):
        raise ValueError(f"expected a finite (3, 3) rotation matrix, got shape {R.shape}")
    return R


def _check_order(order: str) -> str:
    if order not in EULER_ORDERS:
        raise ValueError(f"unknown Euler order {order!r}; allowed: {', '.join(EULER_ORDERS)}")
    return order


def rotation_about(axis: str, angle_rad: float) -> np.ndarray:
    """The (3, 3) rotation by ``angle_rad`` about the coordinate axis ``'x'``, ``'y'`` or ``'z'``."""
    c, s = np.cos(angle_rad), np.sin(angle_rad)
    if axis == "x":
        return np.array([[1, 0, 0], [0, c, -s], [0, s, c]], dtype=np.float64)
    if axis == "y":
        return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]], dtype=np.float64)
    if axis == "z":
        return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]], dtype=np.float64)
    raise ValueError(f"unknown axis {axis!r}; allowed: x, y, z")


def euler_to_matrix(angles_rad, order: str = "xyz") -> np.ndarray:
    """Extrinsic Euler angles (3,) in radians, applied in ``order``, to a (3, 3) rotation matrix."""
    order = _check_order(order)
    a = np.asarray(angles_rad, dtype=np.float64).reshape(3)
    R = np.eye(3)
    for axis, angle in zip(order, a):
        R = rotation_about(axis, angle) @ R
    return R


def matrix_to_euler(R: np.ndarray, order: str = "xyz") -> np.ndarray:
    """Inverse of :func:`euler_to_matrix`: (3,) extrinsic angles in radians, in ``order``."""
    # scipy's lower-case sequences are extrinsic, matching ours.
    return Rotation.from_matrix(_check_matrix(R)).as_euler(_check_order(order))


def rodrigues_to_matrix(rvec) -> np.ndarray:
    """Rodrigues vector (3,) or (3, 1) (axis times angle in radians) to a (3, 3) rotation matrix.

    The toolkit's one rvec -> matrix (and :func:`matrix_to_rodrigues` the one way back). OpenCV's, so that a pose
    from ``cv2.solvePnP`` and one composed here agree to the bit."""
    r = np.asarray(rvec, dtype=np.float64).reshape(3, 1)
    return cv2.Rodrigues(r)[0]


#: Within this angle (rad) of 0 or pi OpenCV's matrix -> rvec is not used: its small-angle branch returns zero for
#: every rotation under about 1e-5 rad, and within ~1e-5 of pi its vector is ~1e-5 off (the round-trip property test
#: found both).
_SMALL_ANGLE = 1e-3


def matrix_to_rodrigues(R: np.ndarray) -> np.ndarray:
    """(3, 3) rotation matrix to its Rodrigues vector (3,), angle in [0, pi].

    OpenCV's, as PnP and projectPoints take it back, except for rotations within :data:`_SMALL_ANGLE` of 0 or of
    pi, where the quaternion path is exact and OpenCV's is not (near pi it loses ~1e-5 of the matrix)."""
    R = np.ascontiguousarray(_check_matrix(R))
    if abs(np.trace(R) - 1.0) / 2.0 > np.cos(_SMALL_ANGLE):
        return Rotation.from_matrix(R).as_rotvec()
    return cv2.Rodrigues(R)[0].reshape(3)


def quaternion_to_matrix(q) -> np.ndarray:
    """Unit quaternion ``(w, x, y, z)`` to a (3, 3) rotation matrix; ``q`` is normalised first."""
    q = np.asarray(q, dtype=np.float64).reshape(4)
    n = np.linalg.norm(q)
    if not np.isfinite(n) or n == 0:
        raise ValueError("quaternion must be finite and non-zero")
    return Rotation.from_quat(q / n, scalar_first=True).as_matrix()


def matrix_to_quaternion(R: np.ndarray) -> np.ndarray:
    """(3, 3) rotation matrix to a unit quaternion ``(w, x, y, z)`` with ``w >= 0``."""
    q = Rotation.from_matrix(_check_matrix(R)).as_quat(scalar_first=True)
    return q if q[0] >= 0 else -q


def axis_angle_to_matrix(axis, angle_rad: float) -> np.ndarray:
    """Rotation by ``angle_rad`` about ``axis`` (3,), which need not be unit length."""
    axis = np.asarray(axis, dtype=np.float64).reshape(3)
    n = np.linalg.norm(axis)
    if n == 0:
        raise ValueError("rotation axis must be non-zero")
    return rodrigues_to_matrix(axis / n * angle_rad)


def matrix_to_axis_angle(R: np.ndarray) -> tuple[np.ndarray, float]:
    """(unit axis (3,), angle in [0, pi]); the axis is +z for the identity."""
    r = matrix_to_rodrigues(R)
    angle = float(np.linalg.norm(r))
    if angle < 1e-15:
        return np.array([0.0, 0.0, 1.0]), 0.0
    return r / angle, angle


def rotation_angle_between(R_a: np.ndarray, R_b: np.ndarray) -> float:
    """Geodesic angle in radians between two rotations, in [0, pi]."""
    R = _check_matrix(R_a).T @ _check_matrix(R_b)
    # arccos of the trace loses precision near 0; the rotvec norm does not.
    return float(np.linalg.norm(Rotation.from_matrix(R).as_rotvec()))
