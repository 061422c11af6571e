"""The optical camera model: pinhole intrinsics K plus OpenCV lens distortion, or OpenCV's fisheye model.

Pixel coordinates follow OpenCV: x along columns, y along rows, pixel centres at integer coordinates. The camera
frame ``cam`` is OpenCV's: z along the optical axis, x right, y down, in mm.

Two lenses: ``pinhole`` (OpenCV's standard, rational, thin-prism and tilted models: 4-14 coefficients) and
``fisheye`` (``cv2.fisheye``: the angle θ of a ray to the axis imaged at θ (1 + k1 θ² + k2 θ⁴ + k3 θ⁶ + k4 θ⁸)
focal lengths from the centre; 4 coefficients). OpenCV's solvers (PnP, the ChArUco detector's interpolation) know
the pinhole family only; for a fisheye they are given :meth:`CameraModel.pnp_points` (each pixel moved to where a
distortion-free pinhole with the same K would image its ray) and :attr:`CameraModel.pnp_K_dist`.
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


LENSES = ("pinhole", "fisheye")


def _inputs(P, rvec, tvec, dist):
    """OpenCV's projection inputs: (N, 3) points, (3, 1) pose vectors and the flat coefficients. The vectors are
    copies: cv2.fisheye asserts contiguous ones, and a pose's translation is often a column slice."""
    return (np.asarray(P, np.float64).reshape(-1, 3), np.array(rvec, np.float64).reshape(3, 1),
            np.array(tvec, np.float64).reshape(3, 1), np.asarray(dist, np.float64).reshape(-1))


def project_with_jacobian(P: np.ndarray, rvec, tvec, K: np.ndarray, dist: np.ndarray, lens: str = "pinhole"):
    """(pixels (N, 2), d uv / d (rvec, tvec) (2N, 6), d uv / d (fx, fy, cx, cy, coefficients) (2N, 4 + n)) of
    points ``P`` (N, 3) mm through the pose (``rvec``, ``tvec``) and the camera (``K``, ``dist`` (n,), ``lens``)."""
    P, rvec, tvec, dist = _inputs(P, rvec, tvec, dist)
    if lens == "fisheye":
        # cv2.fisheye's Jacobian columns: fx, fy, cx, cy, k1-k4, rvec, tvec, skew.
        uv, J = cv2.fisheye.projectPoints(P.reshape(-1, 1, 3), rvec, tvec, K, dist[:4])
        return uv.reshape(-1, 2), J[:, 8:14], J[:, :8]
    uv, J = cv2.projectPoints(P, rvec, tvec, K, dist)
    return uv.reshape(-1, 2), J[:, :6], J[:, 6:10 + dist.size]


def project_points(P: np.ndarray, rvec, tvec, K: np.ndarray, dist: np.ndarray, lens: str = "pinhole") -> np.ndarray:
    """Pixels (N, 2) of points ``P`` (N, 3) mm through a pose and a camera (as :func:`project_with_jacobian`)."""
    P, rvec, tvec, dist = _inputs(P, rvec, tvec, dist)
    if lens == "fisheye":
        return cv2.fisheye.projectPoints(P.reshape(-1, 1, 3), rvec, tvec, K, dist[:4])[0].reshape(-1, 2)
    return cv2.projectPoints(P, rvec, tvec, K, dist)[0].reshape(-1, 2)


@dataclass(frozen=True)
class CameraModel:
    """Pinhole camera with distortion.

    ``K`` (3, 3) in pixels; ``dist`` the OpenCV coefficients ``(k1, k2, p1, p2[, k3[, k4, k5, k6[, s1, s2, s3,
    s4[, tau_x, tau_y]]]])``: 4, 5, 8 (rational), 12 (thin prism) or 14 (tilted sensor), or with ``lens``
    ``fisheye`` the four ``(k1, k2, k3, k4)`` of ``cv2.fisheye``; ``image_size`` ``(width, height)`` in pixels.
    """

    K: np.ndarray
    dist: np.ndarray
    image_size: tuple[int, int]
    lens: str = "pinhole"
    _cache: dict = field(default_factory=dict, repr=False, compare=False)

    def __post_init__(self):
        object.__setattr__(self, "K", _as_K(self.K))
        d = np.asarray(self.dist, dtype=np.float64).reshape(-1)
        if self.lens not in LENSES:
            raise ValueError(f"lens {self.lens!r} unknown; allowed: {', '.join(LENSES)}")
        if self.lens == "fisheye":
            if d.size not in (0, 4) or not np.all(np.isfinite(d)):
                raise ValueError(f"a fisheye's dist must hold its 4 finite coefficients k1-k4, got {d.size}")
            object.__setattr__(self, "dist", d if d.size else np.zeros(4))
        else:
            if d.size not in (0, 4, 5, 8, 12, 14) or not np.all(np.isfinite(d)):
                raise ValueError(f"dist must hold 0, 4, 5, 8, 12 or 14 finite OpenCV coefficients, got {d.size}")
            object.__setattr__(self, "dist", d if d.size else np.zeros(5))
        w, h = (int(v) for v in self.image_size)
        if w <= 0 or h <= 0:
            raise ValueError(f"image_size must be positive (width, height), got {self.image_size}")
        object.__setattr__(self, "image_size", (w, h))

    @property
    def dist_full(self) -> np.ndarray:
        """``dist`` with at least the five standard coefficients (a 4-coefficient pinhole model gets k3 = 0; a
        fisheye's four as they are): the order a covariance over fx, fy, cx, cy and the coefficients runs in
        (:func:`..intrinsics.intrinsic_names`)."""
        if self.lens == "fisheye":
            return self.dist
        return np.r_[self.dist, np.zeros(max(0, 5 - self.dist.size))]

    @property
    def pnp_K_dist(self) -> tuple[np.ndarray, np.ndarray | None]:
        """(K, dist) for OpenCV's pinhole-only solvers, which are given :meth:`pnp_points`: the model itself, or
        for a fisheye K with no distortion."""
        return (self.K, self.dist) if self.lens == "pinhole" else (self.K, np.zeros(5))

    @property
    def detector_dist(self) -> np.ndarray | None:
        """The coefficients the ChArUco detector may interpolate corners with: a pinhole's; None for a fisheye,
        whose model OpenCV's detector does not know (it then interpolates by homography)."""
        return self.dist if self.lens == "pinhole" else None

    def pnp_points(self, uv) -> np.ndarray:
        """(N, 2) px as OpenCV's pinhole solvers take them with :attr:`pnp_K_dist`: a pinhole's pixels as they
        are; a fisheye's moved to where a distortion-free pinhole of the same K images their rays."""
        uv = np.asarray(uv, np.float64).reshape(-1, 2)
        if self.lens == "pinhole":
            return uv
        xy = self.undistort_points(uv)
        return xy @ self.K[:2, :2].T + self.K[:2, 2]

    @property
    def n_intrinsics(self) -> int:
        """fx, fy, cx, cy and the coefficients of :attr:`dist_full`: the size of the intrinsics' covariance."""
        return 4 + self.dist_full.size

    def project(self, points_cam) -> np.ndarray:
        """Project points (N, 3) in the ``cam`` frame (mm) to distorted pixels (N, 2)."""
        return project_points(points_cam, np.zeros(3), np.zeros(3), self.K, self.dist, self.lens)

    def project_from(self, T_cam_from_x, points_x) -> np.ndarray:
        """Project points (N, 3) given in another frame through ``T_cam_from_x`` (4, 4); pixels (N, 2)."""
        T = np.asarray(T_cam_from_x, dtype=np.float64)
        return project_points(points_x, matrix_to_rodrigues(T[:3, :3]), T[:3, 3], self.K, self.dist, self.lens)

    def undistort_points(self, uv) -> np.ndarray:
        """Distorted pixels (N, 2) to normalised undistorted coordinates (N, 2), i.e. ``(x/z, y/z)`` in ``cam``."""
        uv = np.asarray(uv, dtype=np.float64).reshape(-1, 1, 2)
        # The default 5 iterations leave ~1e-3 px at the corners of a wide lens; iterate to convergence instead.
        crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-12)
        if self.lens == "fisheye":
            return cv2.fisheye.undistortPoints(uv, self.K, self.dist, criteria=crit).reshape(-1, 2)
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
        return {"K": self.K.tolist(), "dist": self.dist.tolist(), "image_size": list(self.image_size),
                **({"lens": self.lens} if self.lens != "pinhole" else {})}
