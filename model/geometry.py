"""Image-space geometry the model needs: affine maps of images with their intrinsics, and PnP under any such K.

An affine image map ``A`` (3, 3, last row 0 0 1) sends pixel ``x`` to ``A x``; the projection of a 3-D point then
becomes ``A K X``, so the image's intrinsics become ``K' = A K`` exactly. After a rotation or shear ``K'`` is no
longer upper triangular; :func:`solve_pnp` takes any such K and returns the pose in the ``src`` frame, so
evaluation needs no special case.
"""

from __future__ import annotations

import cv2
import numpy as np


def rect_size(size: tuple[int, int], img: int) -> tuple[int, int]:
    """Inference input (w, h): the long side scaled to ``img`` as in training, the other padded to a multiple of 32."""
    w, h = size
    r = img / max(w, h)
    return (int(np.ceil(w * r / 32) * 32), int(np.ceil(h * r / 32) * 32))


def letterbox_matrix(size: tuple[int, int], target: tuple[int, int]) -> tuple[np.ndarray, tuple[int, int]]:
    """Scale ``size`` (w, h) to fit ``target`` (w, h) keeping the aspect ratio, padded at the right and bottom.

    The image is anchored at the top-left, so a square training input and the rectangular inference input
    (:func:`rect_size`) put every pixel at the same place relative to the grid cells. Returns the affine
    map A (3, 3) in pixels (OpenCV pixel centres at integers) and the scaled size (w, h).
    """
    w, h = size
    tw, th = target
    r = min(tw / w, th / h)
    nw, nh = int(round(w * r)), int(round(h * r))
    # Pixel centres: the image's edge -0.5 maps to the new edge -0.5, so x' = r (x + 0.5) - 0.5.
    A = np.array([[r, 0, r * 0.5 - 0.5], [0, r, r * 0.5 - 0.5], [0, 0, 1.0]])
    return A, (nw, nh)


def warp(image: np.ndarray, A: np.ndarray, size: tuple[int, int], border: float | tuple = 0,
         interpolation: int = cv2.INTER_LINEAR) -> np.ndarray:
    """Resample ``image`` under the affine map ``A`` (3, 3) into ``size`` (w, h)."""
    return cv2.warpAffine(image, A[:2], size, flags=interpolation, borderMode=cv2.BORDER_CONSTANT,
                          borderValue=border)


def apply_affine_2d(A: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """(N, 2) pixels through the affine map A (3, 3)."""
    return pts @ A[:2, :2].T + A[:2, 2]


def solve_pnp(points_3d: np.ndarray, points_2d: np.ndarray, K: np.ndarray) -> np.ndarray | None:
    """Pose ``T_src_from_obj`` (4, 4) from (N, 3) object points (mm) and their (N, 2) pixels under ``K``.

    EPnP for the start (the 9 box keypoints are not coplanar), then Levenberg-Marquardt refinement. Returns None
    when no finite pose with the object in front of the source comes out.
    """
    K = np.asarray(K, dtype=np.float64)
    obj = np.ascontiguousarray(points_3d, dtype=np.float64).reshape(-1, 3)
    img = np.ascontiguousarray(points_2d, dtype=np.float64).reshape(-1, 2)
    if not np.all(np.isfinite(img)):
        return None
    # OpenCV's camera model has no skew and no in-plane rotation, so PnP runs on the rays K^-1 x drawn by a
    # virtual pinhole of the same scale: exact for any affine K (rotated, sheared, even mirrored images).
    f = float(np.sqrt(abs(np.linalg.det(K[:2, :2]))))
    rays = np.c_[img, np.ones(len(img))] @ np.linalg.inv(K).T
    img = np.ascontiguousarray(f * rays[:, :2] / rays[:, 2:3])
    U = np.diag([f, f, 1.0])
    ok, rvec, tvec = cv2.solvePnP(obj, img, U, None, flags=cv2.SOLVEPNP_EPNP)
    if not ok:
        return None
    rvec, tvec = cv2.solvePnPRefineLM(obj, img, U, None, rvec, tvec)
    T = np.eye(4)
    T[:3, :3] = cv2.Rodrigues(rvec)[0]
    T[:3, 3] = tvec.ravel()
    if not np.all(np.isfinite(T)) or T[2, 3] <= 0:
        return None
    return T
