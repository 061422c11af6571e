"""The predicted error of a label: every measured input's uncertainty carried, to first order, into the pose of the
instrument in the X-ray source frame (docs/formats.md, "Error bars").

A label is the chain ``T_src_from_obj = T_src_from_det · T_det_from_cam · T_cam_from_board · T_board_from_obj``
(:mod:`xray6d.labeling.project`). Its inputs and their uncertainty, taken as independent of each other:

- ``view``: the ChArUco corners of this frame, as noisy per coordinate as the final PnP's residuals say, through the
  Gauss-Newton covariance of the board pose;
- ``camera``: ``camera.yaml``'s intrinsics covariance (4 + n, 4 + n), through the board pose that the same corners give
  with other intrinsics (the implicit-function derivative of the PnP's minimum) and through the dome's result,
  which was solved through the same camera (``dome.yaml``'s ``d_intrinsics``);
- ``board``: the print scale's 1-sigma per axis (``board.yaml``), through the board's corner model in the PnP and
  through the instrument's place on the board, which scales with the print;
- ``shape``: the board's estimated shape (:mod:`xray6d.labeling.shape`): each corner's height, through the PnP, and
  the surface's height and slope under the instrument, where its own corners are hidden (measured by hiding the same
  pattern elsewhere on the board), through the instrument's rest;
- ``dome``: ``dome.yaml``'s covariance of ``T_det_from_cam`` (6, 6);
- ``xray``: where ``xray.yaml`` gives the focal spot's offset at the frame's pose, its covariance (3, 3) mm²: the
  source moves, so the label's translation moves against it, and the keypoints by ``(1 - SID / z)`` of it (the
  principal point moves with the source, the magnification undoes part of it).

The header's SID and spacing are taken as exact, and so is its principal point where no ``xray.yaml`` is used; so
is the instrument's seat on the board (the plan's placement).

Pose errors are expressed as ``delta = (r, t)``: the rotation vector of ``R_label · R_trueᵀ`` (rad, src frame) and
``t_label - t_true`` (mm, src frame, at the ``obj`` origin), so ``cov`` is (6, 6) in that order.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from xray6d.calibration.camera import CameraModel, project_points, project_with_jacobian
from xray6d.calibration.frames import make_transform, transform_from_rvec
from xray6d.calibration.placement import rest_on_surface
from xray6d.calibration.rotations import matrix_to_rodrigues, rodrigues_to_matrix

#: the 1-sigma of an unmeasured print's scale per axis: printers are off by 0.1-0.5 %
PRINT_PRIOR_SIGMA = 0.003
SOURCES = ("view", "camera", "board", "shape", "dome", "xray")
COMPONENTS = ("rx", "ry", "rz", "tx", "ty", "tz")


@dataclass(frozen=True)
class InputCovariance:
    """What the lab measured, with its uncertainty: ``camera`` (4 + n, 4 + n) over fx, fy, cx, cy and the
    model's n coefficients (n >= 5, :func:`xray6d.calibration.intrinsics.intrinsic_names`);
    ``dome`` (6, 6) over ``T_det_from_cam``'s rotation vector (rad) and translation (mm); ``board`` the print scale's
    (s_x, s_y) covariance (2, 2), or their 1-sigma (2,) taken as independent. None or zeros: taken as exact.
    ``board_prior``: the board's 1-sigma is the printer prior (:data:`PRINT_PRIOR_SIGMA`), not a measurement. A
    camera error moves the board pose and, through ``dome_d_intrinsics``, the dome's result too: the two partly
    cancel, and are carried together."""

    camera: np.ndarray | None = None
    dome: np.ndarray | None = None
    board: tuple = (0.0, 0.0)
    board_prior: bool = False
    #: (6, 4 + n): how the dome's (r, t) moves with the camera's intrinsics (calibrate dome solves through that camera)
    dome_d_intrinsics: np.ndarray | None = None
    #: (3, 3) mm²: the covariance of the focal spot's offset at this frame's pose (xray.yaml), None: no xray.yaml
    xray: np.ndarray | None = None


def _std(cov: np.ndarray) -> np.ndarray:
    sd = np.sqrt(np.clip(np.diag(cov), 0, None))
    return np.r_[np.degrees(sd[:3]), sd[3:]]


@dataclass(frozen=True)
class Rest:
    """How the instrument rests on the estimated board surface: ``T_flat`` (4, 4) its placement on a flat board, the
    surface's height ``z_mm`` and slopes there, and their 1-sigma ``sd`` (3,) (``BoardShape.rest_uncertainty``)."""

    T_flat: np.ndarray
    z_mm: float
    dz_dx: float
    dz_dy: float
    sd: np.ndarray


@dataclass
class LabelSigma:
    """A label's predicted error. ``cov`` (6, 6) over :data:`COMPONENTS` (rad, mm); ``add_mm``: the RMS displacement
    of the mesh's points, 1-sigma (a label's ADD is its mean displacement, ~0.9x this for a Gaussian error);
    ``kp_px``: the RMS over the keypoints of their projected 1-sigma (px); ``by_source``: ``add_mm`` of each
    source alone."""

    cov: np.ndarray
    add_mm: float
    kp_px: float
    by_source: dict[str, float] = field(default_factory=dict)
    source_covs: dict[str, np.ndarray] = field(default_factory=dict, repr=False)

    @property
    def std(self) -> np.ndarray:
        """1-sigma per component (6,): rotation in deg, translation in mm."""
        return _std(self.cov)

    def gated_add_mm(self, board_prior: bool) -> float:
        """``add_mm`` without what is the same for every frame, so that it cannot tell a frame from another: an
        unmeasured board's prior, which ``label project`` says once instead, and the X-ray's source offset
        (xray.yaml), whose error bar is mostly the axial prior of the whole C-arm."""
        skip = {"xray", "board"} if board_prior else {"xray"}
        if not skip & set(self.by_source):
            return self.add_mm
        return float(np.sqrt(sum(v ** 2 for k, v in self.by_source.items() if k not in skip)))

    def record(self) -> dict:
        sd = self.std
        return {"add_mm": round(self.add_mm, 6), "kp_px": round(self.kp_px, 5),
                "r_deg": [round(float(v), 6) for v in sd[:3]], "t_mm": [round(float(v), 6) for v in sd[3:]],
                "by_source": {k: round(v, 6) for k, v in self.by_source.items()},
                # each source's 1-sigma per component (deg, deg, deg, mm, mm, mm): what limits which part of the pose
                "std_by_source": {k: [round(float(v), 6) for v in _std(c)] for k, c in self.source_covs.items()},
                "cov": [[float(f"{v:.6g}") for v in row] for row in self.cov]}


def pose_delta(T_a: np.ndarray, T_b: np.ndarray) -> np.ndarray:
    """(6,) ``delta`` of pose ``T_a`` from ``T_b`` (module docstring): rotation vector of ``R_a R_bᵀ`` (rad), then
    ``t_a - t_b`` (mm); for rotations between the two well under 180 deg."""
    # The logarithm from the antisymmetric part and atan2, accurate down to the 1e-6 rad steps of the numerical
    # derivatives (cv2.Rodrigues returns 0 there) and ~40x cheaper than a general one; a label calls it 70 times.
    R = T_a[:3, :3] @ T_b[:3, :3].T
    w = 0.5 * np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    s = float(np.linalg.norm(w))
    angle = np.arctan2(s, 0.5 * (np.trace(R) - 1.0))
    return np.r_[w * (angle / s if s > 1e-15 else 1.0), T_a[:3, 3] - T_b[:3, 3]]


def _pnp_sensitivities(obj: np.ndarray, img: np.ndarray, camera: CameraModel, T_cam_from_board: np.ndarray,
                       scale: tuple[float, float], rms_px: float):
    """(pose covariance (6, 6) from the corners' noise, d pose / d intrinsics (6, 4 + n), d pose / d print scale (6, 2),
    d pose / d each corner's height (6, N)), the pose as OpenCV's (rvec, tvec) of ``T_cam_from_board``: the
    implicit-function derivatives of the PnP's minimum, -(Jpᵀ Jp)⁻¹ Jpᵀ d(residuals)/d(input)."""
    rvec = matrix_to_rodrigues(T_cam_from_board[:3, :3])
    tvec = T_cam_from_board[:3, 3]
    # Columns: rvec, tvec, fx, fy, cx, cy, then every coefficient, as camera.yaml's covariance runs (a
    # 4-coefficient model gets k3 = 0).
    _, Jp, Jc = project_with_jacobian(obj, rvec, tvec, camera.K, camera.dist_full, camera.lens)
    N = np.linalg.pinv(Jp.T @ Jp)
    # rms_px is over the corners' distances, so its square sums both coordinates: a coordinate's variance is the
    # residuals' sum of squares, N rms², over the 2N - 6 degrees of freedom.
    dof = max(Jp.shape[0] - 6, 1)
    cov_view = N * max(rms_px, 1e-3) ** 2 * (Jp.shape[0] / 2) / dof

    def moved(o: np.ndarray) -> np.ndarray:
        return project_points(o, rvec, tvec, camera.K, camera.dist, camera.lens).reshape(-1)

    # The print scale moves each corner's model point along its axis: x' = x (1 + e / s).
    eps = 1e-6
    base = moved(obj)
    Js = np.zeros((Jp.shape[0], 2))
    for k in range(2):
        o = obj.copy()
        o[:, k] *= 1 + eps / scale[k]
        Js[:, k] = (moved(o) - base) / eps
    # A corner's height moves its own two residuals only.
    jz = ((moved(obj + [0.0, 0.0, 1e-4]) - base) / 1e-4).reshape(-1, 2)
    Mz = np.einsum("nij,ni->jn", Jp.reshape(-1, 2, 6), jz)  # (6, N): Jpᵀ d r / d z_n
    return cov_view, -N @ Jp.T @ Jc, -N @ Jp.T @ Js, -N @ Mz


def label_sigma(T_src_from_det: np.ndarray, T_det_from_cam: np.ndarray, T_cam_from_board: np.ndarray,
                T_board_from_obj: np.ndarray, corners_obj: np.ndarray, corners_px: np.ndarray, camera: CameraModel,
                rms_px: float, inputs: InputCovariance, scale: tuple[float, float], K_xray: np.ndarray,
                points_obj: np.ndarray, keypoints_obj: np.ndarray, *, rest: Rest | None = None,
                corner_sd: np.ndarray | None = None) -> LabelSigma:
    """The predicted error of one label (module docstring).

    ``corners_obj`` (N, 3) mm in ``board`` and ``corners_px`` (N, 2) distorted px: the corners the final PnP used;
    ``rms_px``: its residual RMS over the corners' reprojection distances (px), as
    :func:`xray6d.labeling.board.board_pose` reports it; ``scale``: the print scale (x, y) the board model was built
    with; ``K_xray`` (3, 3); ``points_obj`` (M, 3) mm: the mesh's points, for ADD; ``keypoints_obj`` (K, 3) mm;
    ``rest``: how the instrument rests on the estimated board surface (None: a flat board, taken as exact);
    ``corner_sd`` (N,) mm: the 1-sigma of the used corners' estimated heights.
    """
    corners_obj = np.asarray(corners_obj, np.float64).reshape(-1, 3)
    corners_px = np.asarray(corners_px, np.float64).reshape(-1, 2)
    cov_view, dp_dc, dp_ds, dp_dz = _pnp_sensitivities(corners_obj, corners_px, camera, T_cam_from_board, scale, rms_px)
    r_cb, t_cb = matrix_to_rodrigues(T_cam_from_board[:3, :3]), T_cam_from_board[:3, 3]
    r_dc, t_dc = matrix_to_rodrigues(T_det_from_cam[:3, :3]), T_det_from_cam[:3, 3]

    T_sc = T_src_from_det @ T_det_from_cam
    T_sb = T_sc @ T_cam_from_board

    def board_from_obj(s: np.ndarray, q: np.ndarray) -> np.ndarray:
        if rest is None:
            T_bo = T_board_from_obj.copy()
        else:
            T_bo = rest_on_surface(rest.T_flat, rest.z_mm + q[0], rest.dz_dx + q[1], rest.dz_dy + q[2])
        T_bo[:2, 3] *= 1 + s / np.asarray(scale)  # the instrument's place on the board scales with the print
        return T_bo

    # One factor of the chain moves per group of inputs; the others are computed once.
    T_bo0 = board_from_obj(np.zeros(2), np.zeros(3))
    T_cbo, T0 = T_cam_from_board @ T_bo0, T_sb @ T_bo0
    groups = [lambda v: T_sc @ transform_from_rvec(r_cb + v[:3], t_cb + v[3:]) @ T_bo0,
              lambda v: T_src_from_det @ make_transform(rodrigues_to_matrix(r_dc + v[:3]), t_dc + v[3:]) @ T_cbo,
              lambda v: T_sb @ board_from_obj(v, np.zeros(3)),
              lambda v: T_sb @ board_from_obj(np.zeros(2), v)]
    h = 1e-6

    def jac(which: int, n: int) -> np.ndarray:
        out = np.zeros((6, n))
        for k in range(n):
            v = np.zeros(n)
            v[k] = h
            plus = groups[which](v)
            v[k] = -h
            out[:, k] = (pose_delta(plus, T0) - pose_delta(groups[which](v), T0)) / (2 * h)
        return out

    Gp, Gd, Gs, Gq = jac(0, 6), jac(1, 6), jac(2, 2), jac(3, 3)
    covs = {"view": Gp @ cov_view @ Gp.T}
    if inputs.camera is not None:
        G = Gp @ dp_dc
        if inputs.dome_d_intrinsics is not None:
            G = G + Gd @ np.asarray(inputs.dome_d_intrinsics)
        covs["camera"] = G @ np.asarray(inputs.camera) @ G.T
    board = np.asarray(inputs.board, np.float64)
    if np.any(board):
        G = Gp @ dp_ds + Gs
        covs["board"] = G @ (board if board.ndim == 2 else np.diag(np.square(board))) @ G.T
    shape = np.zeros((6, 6))
    if corner_sd is not None and np.any(corner_sd):
        G = Gp @ dp_dz  # a corner height's error: the PnP's pose answers as to a model error
        shape += G @ np.diag(np.square(corner_sd)) @ G.T
    if rest is not None and np.any(rest.sd):
        shape += Gq @ np.diag(np.square(rest.sd)) @ Gq.T
    if np.any(shape):
        covs["shape"] = shape
    if inputs.dome is not None:
        covs["dome"] = Gd @ np.asarray(inputs.dome) @ Gd.T
    if inputs.xray is not None and np.any(inputs.xray):
        G = np.zeros((6, 3))
        G[3:] = -np.eye(3)  # src keeps the detector's axes: only the translation moves
        covs["xray"] = G @ np.asarray(inputs.xray) @ G.T
    cov = sum(covs.values())

    # The mesh's points and the keypoints, displaced by delta: d = t + r x (R x_i).
    R = T0[:3, :3]

    def point_jac(pts: np.ndarray) -> np.ndarray:
        q = np.asarray(pts, np.float64) @ R.T
        J = np.zeros((len(q), 3, 6))
        J[:, 0, 1], J[:, 0, 2] = q[:, 2], -q[:, 1]
        J[:, 1, 0], J[:, 1, 2] = -q[:, 2], q[:, 0]
        J[:, 2, 0], J[:, 2, 1] = q[:, 1], -q[:, 0]
        J[:, :, 3:] = np.eye(3)
        return J

    pts = np.asarray(points_obj, np.float64)
    if len(pts) > 2000:  # ADD's mean over the vertices; a fixed subset is as good to 1e-3
        pts = pts[np.linspace(0, len(pts) - 1, 2000).astype(int)]
    Jm = point_jac(pts)
    # mean_n tr(J_n C J_nᵀ) = sum(C * mean_n J_nᵀ J_n): one (6, 6) for every source's covariance
    Mm = np.einsum("nij,nik->jk", Jm, Jm) / len(Jm)

    def add_of(c: np.ndarray) -> float:
        return float(np.sqrt(max(float(np.sum(c * Mm)), 0.0)))

    P = np.asarray(keypoints_obj, np.float64) @ R.T + T0[:3, 3]
    fx, fy = K_xray[0, 0], K_xray[1, 1]
    z = P[:, 2]
    Jpi = np.zeros((len(P), 2, 3))
    Jpi[:, 0, 0], Jpi[:, 0, 2] = fx / z, -fx * P[:, 0] / z ** 2
    Jpi[:, 1, 1], Jpi[:, 1, 2] = fy / z, -fy * P[:, 1] / z ** 2
    Jk = np.einsum("nij,njk->nik", Jpi, point_jac(keypoints_obj))
    # The source's offset moves K with it: its lateral part the principal point (a keypoint moves by 1/ps - f/z per
    # mm), its axial part the focal length (by f (x/z) (1/z - 1/SID) per mm).
    cov_pose = sum(c for k, c in covs.items() if k != "xray")
    kp2 = float(np.sum(cov_pose * np.einsum("nij,nik->jk", Jk, Jk))) / len(Jk)
    if "xray" in covs:
        sid = float(T_src_from_det[2, 3])
        Jx = np.zeros((len(P), 2, 3))
        Jx[:, 0, 0], Jx[:, 1, 1] = fx / sid - fx / z, fy / sid - fy / z
        Jx[:, 0, 2] = fx * P[:, 0] / z * (1.0 / z - 1.0 / sid)
        Jx[:, 1, 2] = fy * P[:, 1] / z * (1.0 / z - 1.0 / sid)
        kp2 += float(np.sum(np.asarray(inputs.xray) * np.einsum("nij,nik->jk", Jx, Jx))) / len(Jx)
    kp = float(np.sqrt(max(kp2, 0.0)))
    return LabelSigma(cov, add_of(cov), kp, {k: add_of(c) for k, c in covs.items()}, covs)
