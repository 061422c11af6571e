"""The optical camera model: pinhole intrinsics K plus OpenCV lens distortion.

Pixel coordinates follow OpenCV: x along columns, y along rows, pixel centres at integer coordinates. The camera
frame ``cam`` is OpenCV's: z along the optical axis, x right, y down, in mm.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np
from xray6d.calibration.rotations import matrix_to_rodrigues


def _as_K(K) -> np.ndarray:
    K = np.asarray(K, dtype=np.float64)
    if K.shape != (3, 3) or not np.all(np.isfinite(K)):
        raise ValueError(f"K must be a finite (3, 3) matrix, got shape {K.shape}")
    if K[0, 0] <= 0 or K[1, 1] <= 0 or not np.allclose(K[2], [0, 0, 1]) or K[1, 0] != 0:
        raise ValueError("K must be upper triangular with positive fx, fy and last row [0 0 1]")
    return K


@dataclass(frozen=True)
class CameraModel:
    """Pinhole camera with distortion.

    ``K`` (3, 3) in pixels; ``dist`` the OpenCV coefficients ``(k1, k2, p1, p2[, k3[, k4, k5, k6[, s1, s2, s3,
    s4[, tau_x, tau_y]]]])``: 4, 5, 8 (rational), 12 (thin prism) or 14 (tilted sensor); ``image_size``
    ``(width, height)`` in pixels.
    """

    K: np.ndarray
    dist: np.ndarray
    image_size: tuple[int, int]
    _cache: dict = field(default_factory=dict, repr=False, compare=False)

    def __post_init__(self):
        object.__setattr__(self, "K", _as_K(self.K))
        d = np.asarray(self.dist, dtype=np.float64).reshape(-1)
        if d.size not in (0, 4, 5, 8, 12, 14) or not np.all(np.isfinite(d)):
            raise ValueError(f"dist must hold 0, 4, 5, 8, 12 or 14 finite OpenCV coefficients, got {d.size}")
        object.__setattr__(self, "dist", d if d.size else np.zeros(5))
        w, h = (int(v) for v in self.image_size)
        if w <= 0 or h <= 0:
            raise ValueError(f"image_size must be positive (width, height), got {self.image_size}")
        object.__setattr__(self, "image_size", (w, h))

    @property
    def dist_full(self) -> np.ndarray:
        """``dist`` with at least the five standard coefficients (a 4-coefficient model gets k3 = 0): the order a
        covariance over fx, fy, cx, cy and the coefficients runs in (:func:`..intrinsics.intrinsic_names`)."""
        return np.r_[self.dist, np.zeros(max(0, 5 - self.dist.size))]

    @property
    def n_intrinsics(self) -> int:
        """fx, fy, cx, cy and the coefficients of :attr:`dist_full`: the size of the intrinsics' covariance."""
        return 4 + self.dist_full.size

    def project(self, points_cam) -> np.ndarray:
        """Project points (N, 3) in the ``cam`` frame (mm) to distorted pixels (N, 2)."""
        p = np.asarray(points_cam, dtype=np.float64).reshape(-1, 3)
        uv, _ = cv2.projectPoints(p, np.zeros(3), np.zeros(3), self.K, self.dist)
        return uv.reshape(-1, 2)

    def project_from(self, T_cam_from_x, points_x) -> np.ndarray:
        """Project points (N, 3) given in another frame through ``T_cam_from_x`` (4, 4); pixels (N, 2)."""
        T = np.asarray(T_cam_from_x, dtype=np.float64)
        rvec = matrix_to_rodrigues(T[:3, :3])
        p = np.asarray(points_x, dtype=np.float64).reshape(-1, 3)
        uv, _ = cv2.projectPoints(p, rvec, T[:3, 3], self.K, self.dist)
        return uv.reshape(-1, 2)

    def undistort_points(self, uv) -> np.ndarray:
        """Distorted pixels (N, 2) to normalised undistorted coordinates (N, 2), i.e. ``(x/z, y/z)`` in ``cam``."""
        uv = np.asarray(uv, dtype=np.float64).reshape(-1, 1, 2)
        # The default 5 iterations leave ~1e-3 px at the corners of a wide lens; iterate to convergence instead.
        crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-12)
        xy = cv2.undistortPoints(uv, self.K, self.dist, None, None, None, crit)
        return xy.reshape(-1, 2)

    def ray_map(self) -> np.ndarray:
        """Normalised undistorted coordinates of every pixel centre, (height, width, 2) float32; cached.

        The renderer uses it to trace each output pixel back to the scene, so distortion is exact by construction.
        """
        if "ray_map" not in self._cache:
            w, h = self.image_size
            u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
            xy = self.undistort_points(np.stack([u.ravel(), v.ravel()], axis=1))
            self._cache["ray_map"] = xy.reshape(h, w, 2).astype(np.float32)
        return self._cache["ray_map"]

    def to_dict(self) -> dict:
        return {"K": self.K.tolist(), "dist": self.dist.tolist(), "image_size": list(self.image_size)}
