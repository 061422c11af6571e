"""Image-space geometry the model needs: affine maps of images with their intrinsics, PnP under any such K, and
the poses an X-ray of an object cannot tell apart (its symmetries, those of a body whose fiducials are too small to
read, and the mirror in depth), which the keypoint targets range over.

An affine image map ``A`` (3, 3, last row 0 0 1) sends pixel ``x`` to ``A x``; the projection of a 3-D point then
becomes ``A K X``, so the image's intrinsics become ``K' = A K`` exactly. After a rotation or shear ``K'`` is no
longer upper triangular; :func:`solve_pnp` takes any such K and returns the pose in the ``src`` frame, so
evaluation needs no special case.
"""

from __future__ import annotations

import itertools

import cv2
import numpy as np

from xray6d.calibration.xray import pixel_rays
from xray6d.calibration.frames import transform_from_rvec
from xray6d.calibration.rotations import matrix_to_rodrigues, rodrigues_to_matrix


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
    pinhole = _virtual_pinhole(points_3d, points_2d, K)
    if pinhole is None:
        return None
    obj, img, U = pinhole
    ok, rvec, tvec = cv2.solvePnP(obj, img, U, None, flags=cv2.SOLVEPNP_EPNP)
    if not ok:
        return None
    return _in_front(*cv2.solvePnPRefineLM(obj, img, U, None, rvec, tvec))


def _virtual_pinhole(points_3d, points_2d, K):
    """(object points (N, 3), image points (N, 2), camera matrix (3, 3)) for OpenCV's PnP, or None where a pixel is
    not finite. OpenCV's camera model has no skew and no in-plane rotation, so PnP runs on the rays K^-1 x drawn by
    a virtual pinhole of the same scale: exact for any affine K (rotated, sheared, even mirrored images)."""
    K = np.asarray(K, dtype=np.float64)
    obj = np.ascontiguousarray(points_3d, dtype=np.float64).reshape(-1, 3)
    img = np.ascontiguousarray(points_2d, dtype=np.float64).reshape(-1, 2)
    if not np.all(np.isfinite(img)):
        return None
    f = float(np.sqrt(abs(np.linalg.det(K[:2, :2]))))
    return obj, np.ascontiguousarray(f * pixel_rays(K, img)[:, :2]), np.diag([f, f, 1.0])


def _in_front(rvec, tvec) -> np.ndarray | None:
    """The pose (4, 4) of an OpenCV solution, or None where it is not finite or not in front of the source."""
    T = transform_from_rvec(rvec, tvec)
    if not np.all(np.isfinite(T)) or T[2, 3] <= 0:
        return None
    return T


def refine_pnp(points_3d: np.ndarray, points_2d: np.ndarray, K: np.ndarray, T0: np.ndarray) -> np.ndarray | None:
    """:func:`solve_pnp`'s Levenberg-Marquardt step alone, started from ``T0`` (4, 4): for correspondences whose
    pose is already near, where EPnP's start could fall into the other side of a shallow minimum. Same arguments
    and result."""
    pinhole = _virtual_pinhole(points_3d, points_2d, K)
    if pinhole is None or len(pinhole[0]) < 4:
        return None
    T0 = np.asarray(T0, dtype=np.float64)
    rvec0 = np.ascontiguousarray(matrix_to_rodrigues(T0[:3, :3]), np.float64).reshape(3, 1)
    tvec0 = np.ascontiguousarray(T0[:3, 3]).reshape(3, 1)
    return _in_front(*cv2.solvePnPRefineLM(*pinhole, None, rvec0, tvec0))


def pair_points(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, float]:
    """The pairing of the points ``a`` (N, 2) with ``b`` (N, 2) of least total distance (px): ``col`` (N,), b's
    index for each of a's, and the mean distance of those pairs."""
    from scipy.optimize import linear_sum_assignment

    d = np.linalg.norm(a[:, None] - b[None], axis=2)
    row, col = linear_sum_assignment(d)
    return col[np.argsort(row)], float(d[row, col].mean())


def fiducial_pose(T_src_from_obj: np.ndarray, K: np.ndarray, obj, keypoints_px: np.ndarray,
                  fiducials_px: np.ndarray) -> tuple[np.ndarray, float]:
    """The pose the network's own fiducial points choose, and its mean fiducial distance (px).

    ``T_src_from_obj`` (4, 4) is the pose of the box keypoints ``keypoints_px`` (9, 2), which only determine it up
    to the poses the body and the depth mirror allow (:func:`view_poses` without fiducials: 48 for the cube).
    ``fiducials_px`` (E, 2), in no order, are where the network sees ``obj``'s fiducials; the candidate whose
    fiducials project nearest them as a set wins. Its pose is then re-solved (:func:`refine_pnp`) on each fiducial
    point paired with its ball and, where the winner is a rotation of the body from the keypoints' own pose (not
    its mirror in depth, whose keypoints differ from the winner's by the perspective, the cue to depth), on each
    box keypoint paired with the winner's nearest projected keypoint. All pixels under ``K`` (3, 3), the input's.
    A class without fiducials returns the pose as it is (distance NaN)."""
    from xray6d.calibration.xray import project

    T = np.asarray(T_src_from_obj, dtype=np.float64)
    fid = obj.fiducials
    pts = np.asarray(fiducials_px, dtype=np.float64).reshape(-1, 2)
    if fid is None or len(pts) == 0 or not np.all(np.isfinite(pts)):
        return T, float("nan")
    n = min(len(pts), len(fid.centres_mm))
    balls, pts = fid.centres_mm[:n], pts[:n]
    cands = view_poses(T, obj, mirror=True, fiducials=False)
    rotations = len(view_poses(T, obj, mirror=False, fiducials=False))  # the first ones; their mirrors follow
    # All candidates at once: this runs on every frame of predict-pose (48 loops of pairing cost 3.5 ms).
    src = np.einsum("gij,nj->gni", cands[:, :3, :3], balls) + cands[:, None, :3, 3]
    proj = project(K, None, src.reshape(-1, 3)).reshape(len(cands), n, 2)
    d = np.linalg.norm(pts[None, :, None] - proj[:, None], axis=3)  # (G, predicted, ball)
    if n <= 6:
        perms = np.array(list(itertools.permutations(range(n))))
        costs = d[:, np.arange(n)[None], perms].mean(2).min(1)
    else:
        costs = np.array([pair_points(pts, p)[1] for p in proj])
    g = int(np.argmin(costs))
    best = cands[g]
    col, cost = pair_points(pts, proj[g])
    obj_pts, img_pts = balls[col], pts
    if g < rotations:
        kp = np.asarray(keypoints_px, dtype=np.float64).reshape(-1, 2)
        kcol, _ = pair_points(kp, project(K, best, obj.keypoints_mm))
        obj_pts, img_pts = np.vstack([obj.keypoints_mm[kcol], obj_pts]), np.vstack([kp, img_pts])
    refined = refine_pnp(obj_pts, img_pts, K, best)
    return (best if refined is None else refined), cost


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


def depth_mirror(T_src_from_obj: np.ndarray) -> np.ndarray:
    """The reflection ``M = I - 2 d dᵀ`` (3, 3) through the plane facing the ray ``d`` from the source to the ``obj``
    origin of ``T_src_from_obj`` (4, 4): an X-ray sums along rays, so a scene and its mirror ``M X`` through that
    plane project alike except for the perspective's change of scale with depth (about 2 px on a 30 mm cube at 384
    px, 0.7 m from the source)."""
    t = np.asarray(T_src_from_obj, dtype=np.float64)[:3, 3]
    d = t / np.linalg.norm(t)
    return np.eye(3) - 2.0 * np.outer(d, d)


def _mirrored(T: np.ndarray, P: np.ndarray) -> np.ndarray:
    """The proper pose ``M R P`` (4, 4): the depth mirror of ``T``, made proper again by ``P`` (3, 3), an improper
    symmetry of the object (``det P = -1``), so that it maps the object onto the same shadow."""
    out = T.copy()
    out[:3, :3] = depth_mirror(T) @ T[:3, :3] @ P
    return out


def view_poses(T_src_from_obj: np.ndarray, obj, mirror: bool = True, fiducials: bool = False) -> np.ndarray:
    """(G, 4, 4): the poses of ``obj`` (:class:`xray6d.calibration.instrument.ObjectModel`) that its X-ray cannot
    tell from ``T_src_from_obj``, the pose itself (or its canonical member) first. They are what a keypoint target
    may be: the loss takes its minimum over them (:class:`xray6d.model.loss.PoseLoss`), so the network learns what
    the image determines and a small turn of the object never swaps the target for a distant one.

    - A continuous symmetry about ``axis``: :func:`canonical_pose`, the one member the view picks.
    - A discrete symmetry: ``T S`` for each of its rotations.
    - Fiducials too small to read (``fiducials`` False: the whole-frame stage, where a cube's 2 mm balls are
      4 px): ``T S`` for each of the body's symmetries; with ``fiducials`` True (the native-resolution zoom-in,
      where they are 8-25 px) the pose itself, which they determine.
    - ``mirror``: each of those also mirrored in depth (:func:`depth_mirror`) where the object has an improper
      symmetry that makes the mirror a proper pose again: a body of revolution (a reflection through a plane
      holding its axis) or a point-symmetric body (``x -> -x``, the cube's). Under the near-orthographic views of
      a C-arm the mirror's keypoints differ from the pose's by about 2 px at 384 px, while their canonical
      members among the 24 rotations of a cube differ by 29 px (median over 60 frames): only the perspective tells
      them apart, which the zoom-in stage sees at native scale, so it is trained with ``mirror`` False.
    """
    T = np.asarray(T_src_from_obj, dtype=np.float64)
    sym = obj.symmetry
    axis = sym.continuous_axis
    if axis is not None:
        a = np.asarray(axis, dtype=np.float64)
        a = a / np.linalg.norm(a)
        out = [canonical_pose(T, a)]
        if mirror:
            e = np.eye(3)[int(np.argmin(np.abs(a)))]
            e = e - (e @ a) * a
            e /= np.linalg.norm(e)
            out.append(canonical_pose(_mirrored(T, np.eye(3) - 2.0 * np.outer(e, e)), a))
        return np.stack(out)
    rots, point_symmetric = None, False
    if sym.kind == "discrete":
        rots = sym.rotations()
    elif obj.fiducials is not None and not fiducials:
        rots, point_symmetric = obj.fiducials.body_symmetries, obj.fiducials.point_symmetric
    if rots is None:
        return T[None].copy()
    out = np.repeat(T[None], len(rots), axis=0)
    out[:, :3, :3] = T[:3, :3] @ rots
    if mirror and point_symmetric:
        m = out.copy()
        m[:, :3, :3] = -(depth_mirror(T) @ T[:3, :3]) @ rots
        out = np.concatenate([out, m])
    return out


def view_keypoints(K: np.ndarray, T_src_from_obj: np.ndarray, obj, mirror: bool = True,
                   fiducials: bool = False) -> np.ndarray:
    """(G, 9, 2) pixels: ``obj``'s keypoints under ``K`` at each of :func:`view_poses`."""
    from xray6d.calibration.xray import project

    return np.stack([project(K, P, obj.keypoints_mm) for P in view_poses(T_src_from_obj, obj, mirror, fiducials)])


def view_rotation_error_deg(R_pred: np.ndarray, poses: np.ndarray, axis=None) -> float:
    """The rotation error (degrees) of ``R_pred`` (3, 3) modulo what the view cannot resolve: the smallest over
    ``poses`` (G, 4, 4) from :func:`view_poses`, about ``axis`` (3,) alone for a continuous symmetry."""
    from xray6d.calibration.pose_error import rotation_error_deg

    if axis is not None:
        return float(min(rotation_error_deg(P[:3, :3], R_pred, axis) for P in poses))
    # All G at once (validation scores 48 a frame): the angle of R_gᵀ R_pred from its trace, and from the
    # antisymmetric part where the trace is near 3 and arccos loses precision.
    M = np.einsum("gji,jk->gik", np.asarray(poses)[:, :3, :3], np.asarray(R_pred, dtype=np.float64))
    c = (np.trace(M, axis1=1, axis2=2) - 1.0) / 2.0
    s = 0.5 * np.linalg.norm(np.stack([M[:, 2, 1] - M[:, 1, 2], M[:, 0, 2] - M[:, 2, 0], M[:, 1, 0] - M[:, 0, 1]],
                                      axis=1), axis=1)
    return float(np.degrees(np.arctan2(s, c)).min())


def canonical_frames(frames: list, objects) -> list:
    """``frames`` (:class:`xray6d.dataset.labels.FrameLabel`) with each object of a class that has a continuous
    symmetry relabeled at its :func:`canonical_pose` (the first of its :func:`view_poses`; for any other class that
    is the labeled pose, left as it is): ``T_src_from_obj`` and the 9 keypoints projected with the frame's K.
    ``objects``: the dataset's classes."""
    from dataclasses import replace

    from xray6d.calibration.xray import project

    axes = [o.symmetry_axis for o in objects]
    if all(a is None for a in axes):
        return list(frames)
    out = []
    for fr in frames:
        objs = []
        for o in fr.objects:
            if axes[o.class_id] is None:
                objs.append(o)
                continue
            T = canonical_pose(o.T_src_from_obj, axes[o.class_id])
            objs.append(replace(o, T_src_from_obj=T, keypoints_px=project(fr.K, T, objects[o.class_id].keypoints_mm)))
        out.append(replace(fr, objects=tuple(objs)))
    return out


def zoom_matrix(keypoints_px: np.ndarray, size: int, context: float, rng: np.random.Generator | None = None,
                shift: float = 0.0, scale: float = 0.0, degrees: float = 0.0, shear: float = 0.0,
                turn_deg: float = 0.0) -> np.ndarray:
    """The affine map A (3, 3) from a source image to the ``size`` x ``size`` window of the zoom-in stage: centred on
    the centroid keypoint of ``keypoints_px`` (9, 2) and ``context`` times their larger extent across, as CDPN's and
    GDR-Net's dynamic zoom-in crop. K under the window is ``A K`` exactly.

    With ``rng`` (training) the window is jittered as a first stage errs: its centre by up to ``shift`` of its side,
    its side by a factor up to ``exp(±scale)``, and turned by up to ``degrees`` and sheared by up to ``shear``
    degrees about its centre. ``turn_deg`` turns it about its centre by that much more, jittered or not (the
    point stage's views, :meth:`xray6d.model.points.PointStage.view_windows`)."""
    kp = np.asarray(keypoints_px, dtype=np.float64).reshape(-1, 2)
    c = kp[0].copy()
    side = context * max(float(np.ptp(kp, axis=0).max()), 1.0)
    a, sh = np.deg2rad(turn_deg), np.zeros(2)
    if rng is not None:
        c += rng.uniform(-shift, shift, 2) * side
        side *= float(np.exp(rng.uniform(-scale, scale)))
        a += np.deg2rad(rng.uniform(-degrees, degrees))
        sh = np.tan(np.deg2rad(rng.uniform(-shear, shear, 2)))
    r = size / side
    half = (size - 1) / 2.0
    R = np.array([[r * np.cos(a), -r * np.sin(a), 0], [r * np.sin(a), r * np.cos(a), 0], [0, 0, 1.0]])
    S = np.array([[1, sh[0], 0], [sh[1], 1, 0], [0, 0, 1.0]])
    return np.array([[1, 0, half], [0, 1, half], [0, 0, 1.0]]) @ S @ R @ np.array([[1, 0, -c[0]], [0, 1, -c[1]],
                                                                                     [0, 0, 1.0]])
