"""Rigid transforms with frame names, so that a composition whose frames do not chain is caught.

A transform is a (4, 4) float64 matrix ``T_<to>_from_<from>`` with ``T_src_from_obj @ p_obj = p_src``; translations
are in millimetres. :class:`Pose` carries the two frame names along:

>>> T_src_from_det = Pose.from_rt(np.eye(3), [0, 0, 1000.0], to="src", frm="det")
>>> T_det_from_cam = Pose.identity("det", "cam")
>>> (T_src_from_det @ T_det_from_cam).name
'T_src_from_cam'

Frames used by the toolkit: ``obj``, ``board``, ``table``, ``iso``, ``src``, ``det``, ``cam`` (DESIGN §2).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from xray6d.errors import FrameMismatchError
from xray6d.calibration.rotations import matrix_to_rodrigues, rodrigues_to_matrix

FRAMES = ("obj", "board", "table", "iso", "src", "det", "cam")


def check_transform(T) -> np.ndarray:
    """Return ``T`` as a (4, 4) float64 rigid transform; raise ``ValueError`` if it is not one."""
    T = np.asarray(T, dtype=np.float64)
    if T.shape != (4, 4) or not np.isfinite(T).all():
        raise ValueError(f"expected a finite (4, 4) transform, got shape {T.shape}")
    R = T[:3, :3]
    # np.allclose's tests (its defaults for the last row, atol=1e-6 for orthonormality) without its overhead:
    # every Pose is checked, some twenty a labeled frame.
    if (np.abs(T[3] - _LAST_ROW) > _ROW_TOL).any() or (np.abs(R.T @ R - _EYE3) > _ORTHO_TOL).any():
        raise ValueError("not a rigid transform: rotation block is not orthonormal or last row is not [0 0 0 1]")
    if np.dot(R[0], np.cross(R[1], R[2])) < 0:
        raise ValueError("not a rigid transform: rotation block is a reflection (det < 0)")
    return T


_LAST_ROW = np.array([0.0, 0.0, 0.0, 1.0])
_EYE3 = np.eye(3)
_ROW_TOL = 1e-8 + 1e-5 * _LAST_ROW  # np.allclose: |a - b| <= atol + rtol |b|
_ORTHO_TOL = 1e-6 + 1e-5 * _EYE3


def make_transform(R, t) -> np.ndarray:
    """(4, 4) transform from a (3, 3) rotation and a (3,) translation in mm."""
    T = np.eye(4)
    T[:3, :3] = np.asarray(R, dtype=np.float64).reshape(3, 3)
    T[:3, 3] = np.asarray(t, dtype=np.float64).reshape(3)
    return T


def invert_transform(T) -> np.ndarray:
    """Exact inverse of a rigid (4, 4) transform (transpose of the rotation, no general matrix inverse)."""
    T = np.asarray(T, dtype=np.float64)
    R, t = T[:3, :3], T[:3, 3]
    return make_transform(R.T, -R.T @ t)


def transform_from_rvec(rvec, tvec) -> np.ndarray:
    """(4, 4) transform from OpenCV's Rodrigues ``rvec`` (radians) and ``tvec`` (mm), either (3,) or (3, 1), as
    ``cv2.solvePnP`` returns them."""
    return make_transform(rodrigues_to_matrix(rvec), np.asarray(tvec, dtype=np.float64).reshape(3))


def transform_points(T, points) -> np.ndarray:
    """Apply a (4, 4) transform to points (N, 3) or (3,); returns the same shape, float64."""
    p = np.asarray(points, dtype=np.float64)
    T = np.asarray(T, dtype=np.float64)
    return p @ T[:3, :3].T + T[:3, 3]


@dataclass(frozen=True)
class Pose:
    """A rigid transform ``T_<to>_from_<frm>`` (4, 4), mm, with its frame names.

    ``a @ b`` composes when ``a.frm == b.to`` and raises :class:`FrameMismatchError` otherwise; ``a @ points``
    with an (N, 3) array transforms points from ``frm`` into ``to``.
    """

    matrix: np.ndarray
    to: str
    frm: str

    def __post_init__(self):
        object.__setattr__(self, "matrix", check_transform(self.matrix).copy())
        self.matrix.setflags(write=False)

    @classmethod
    def identity(cls, to: str, frm: str) -> "Pose":
        return cls(np.eye(4), to, frm)

    @classmethod
    def from_rt(cls, R, t, to: str, frm: str) -> "Pose":
        """From a (3, 3) rotation and a (3,) translation in mm."""
        return cls(make_transform(R, t), to, frm)

    @classmethod
    def from_rvec_tvec(cls, rvec, tvec, to: str, frm: str) -> "Pose":
        """From OpenCV's Rodrigues ``rvec`` (radians) and ``tvec`` (mm), as returned by ``cv2.solvePnP``."""
        return cls(transform_from_rvec(rvec, tvec), to, frm)

    @property
    def name(self) -> str:
        return f"T_{self.to}_from_{self.frm}"

    @property
    def R(self) -> np.ndarray:
        return self.matrix[:3, :3]

    @property
    def t(self) -> np.ndarray:
        """Translation in mm, (3,)."""
        return self.matrix[:3, 3]

    @property
    def rvec(self) -> np.ndarray:
        """Rodrigues vector in radians, (3,)."""
        return matrix_to_rodrigues(self.R)

    def inverse(self) -> "Pose":
        return Pose(invert_transform(self.matrix), self.frm, self.to)

    def __matmul__(self, other):
        if isinstance(other, Pose):
            if self.frm != other.to:
                raise FrameMismatchError(
                    f"cannot compose {self.name} @ {other.name}: '{self.frm}' does not chain with '{other.to}'"
                )
            return Pose(self.matrix @ other.matrix, self.to, other.frm)
        return transform_points(self.matrix, other)

    def to_dict(self) -> dict:
        return {"to": self.to, "from": self.frm, "matrix": self.matrix.tolist()}

    @classmethod
    def from_dict(cls, d: dict) -> "Pose":
        return cls(np.asarray(d["matrix"], dtype=np.float64), d["to"], d["from"])

    def __repr__(self) -> str:
        return f"Pose({self.name}, t_mm={np.round(self.t, 3).tolist()}, rvec_rad={np.round(self.rvec, 5).tolist()})"
