"""Image-space geometry the model needs: affine maps of images with their intrinsics, PnP under any such K, and
the one pose a view determines of an object with a continuous symmetry, or among the discrete symmetries of a body
whose fiducials are too small for the network to read.

An affine image map ``A`` (3, 3, last row 0 0 1) sends pixel ``x`` to ``A x``; the projection of a 3-D point then
becomes ``A K X``, so the image's intrinsics become ``K' = A K`` exactly. After a rotation or shear ``K'`` is no
longer upper triangular; :func:`solve_pnp` takes any such K and returns the pose in the ``src`` frame, so
evaluation needs no special case.
"""

from __future__ import annotations

import cv2
import numpy as np

from xray6d.calibration.xray import pixel_rays
from xray6d.calibration.frames import transform_from_rvec
from xray6d.calibration.rotations import rodrigues_to_matrix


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
    img = np.ascontiguousarray(f * pixel_rays(K, img)[:, :2])
    U = np.diag([f, f, 1.0])
    ok, rvec, tvec = cv2.solvePnP(obj, img, U, None, flags=cv2.SOLVEPNP_EPNP)
    if not ok:
        return None
    rvec, tvec = cv2.solvePnPRefineLM(obj, img, U, None, rvec, tvec)
    T = transform_from_rvec(rvec, tvec)
    if not np.all(np.isfinite(T)) or T[2, 3] <= 0:
        return None
    return T


def canonical_pose(T_src_from_obj: np.ndarray, axis) -> np.ndarray:
    """The pose (4, 4, mm) that an image determines among ``T R(axis, θ)``, the equivalent poses of an object with a
    continuous symmetry about ``axis`` (3,) through the ``obj`` origin.

    No image tells those poses apart, so keypoints labeled at the true θ are not a function of the image: an L1
    loss then pulls every corner of the box's cross-section to the axis (measured on the screw: 2 to 6 px of spread
    against 14 to 23), and PnP explains the collapsed square by an object 45 to 110 % further away (six validation
    frames). The canonical θ is chosen from the view itself: the reference direction ``e1`` (the ``obj`` axis most
    nearly perpendicular to ``axis``, made perpendicular) turned to point as far as it can along the ray from the
    source to the ``obj`` origin. It is unique except when the symmetry axis lies along that ray, and the same for
    every member of a family, so ADD-S, which all of them share, is unchanged.
    """
    T = np.asarray(T_src_from_obj, dtype=np.float64)
    a = np.asarray(axis, dtype=np.float64)
    a = a / np.linalg.norm(a)
    e = np.eye(3)[int(np.argmin(np.abs(a)))]
    e1 = e - (e @ a) * a
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(a, e1)
    R, t = T[:3, :3], T[:3, 3]
    d = t / np.linalg.norm(t)
    theta = np.arctan2(d @ (R @ e2), d @ (R @ e1))
    out = T.copy()
    out[:3, :3] = R @ rodrigues_to_matrix(a * theta)
    return out


def image_rotation(M: np.ndarray) -> np.ndarray:
    """The rotation Q (3, 3) about the optical axis in ``M = U Q`` (RQ decomposition, ``U`` upper triangular with a
    positive diagonal) of an image's intrinsics ``M = A K``: what an in-plane rotation of the image did to the
    camera. The image under ``M`` is the image under ``U`` of the scene turned by Q."""
    import scipy.linalg

    U, Q = scipy.linalg.rq(np.asarray(M, dtype=np.float64))
    D = np.diag(np.sign(np.diag(U)))
    return D @ Q


def canonical_pose_discrete(T_src_from_obj: np.ndarray, syms: np.ndarray, Q: np.ndarray | None = None
                            ) -> np.ndarray:
    """The pose (4, 4, mm) that an image of the body determines among ``T S`` for ``S`` in ``syms`` (S, 3, 3), the
    rotations of an object's body that only its fiducials tell apart.

    The network cannot read a cube's 2 mm balls at the input sizes a CPU trains in an hour; labels at the true pose
    then ask for 24 different corner orders from one silhouette, and an L1 loss sends each corner to the median of
    its 24 places (measured: 87 px off even modulo the symmetries). The canonical member is the one whose axes lie
    nearest (largest ``trace``) to the view's frame: z along the ray from the source to the ``obj`` origin, x the
    image's u axis made perpendicular to it. ``Q``: :func:`image_rotation` of an augmented image, whose u axis is
    turned; without it, the frame's own. Every member of a family gives the same choice, so the fiducials, read
    at inference (``model.fiducials``), recover the true pose from it.
    """
    T = np.asarray(T_src_from_obj, dtype=np.float64)
    Q = np.eye(3) if Q is None else np.asarray(Q, dtype=np.float64)
    t = Q @ T[:3, 3]
    z = t / np.linalg.norm(t)
    x = np.array([1.0, 0.0, 0.0]) - z[0] * z
    x /= np.linalg.norm(x)
    V = np.stack([x, np.cross(z, x), z], axis=1)
    R = Q @ T[:3, :3]
    score = np.trace(V.T @ R @ np.asarray(syms), axis1=1, axis2=2)
    out = T.copy()
    out[:3, :3] = T[:3, :3] @ syms[int(np.argmax(score))]
    return out


def canonical_frames(frames: list, objects) -> list:
    """``frames`` (:class:`xray6d.dataset.labels.FrameLabel`) with each object of a class that has a continuous symmetry
    axis relabeled at its :func:`canonical_pose`, and each of a class with ``body_symmetries`` at its
    :func:`canonical_pose_discrete`: ``T_src_from_obj`` and the 9 keypoints projected with the frame's K.
    ``objects``: the dataset's classes (``symmetric``, ``symmetry_axis``, ``body_symmetries``, ``keypoints_mm``).
    Other objects, and frames without such objects, are returned as they are."""
    from dataclasses import replace

    from xray6d.calibration.xray import project

    axes = [o.symmetry_axis if o.symmetric else None for o in objects]
    bodies = [o.body_symmetries for o in objects]
    if all(a is None for a in axes) and all(b is None for b in bodies):
        return list(frames)
    out = []
    for fr in frames:
        objs = []
        for o in fr.objects:
            axis, body = axes[o.class_id], bodies[o.class_id]
            if axis is not None:
                T = canonical_pose(o.T_src_from_obj, axis)
            elif body is not None:
                T = canonical_pose_discrete(o.T_src_from_obj, body)
            else:
                objs.append(o)
                continue
            objs.append(replace(o, T_src_from_obj=T,
                                keypoints_px=project(fr.K, T, objects[o.class_id].keypoints_mm)))
        out.append(replace(fr, objects=tuple(objs)))
    return out
