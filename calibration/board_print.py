"""The board's print scale, per axis, from table moves the camera watches (``calibrate board``).

A print is never its file's size: printers are off by 0.1-0.5 %, one axis more than the other, and a board seen
through PnP at a wrong scale is placed at a depth wrong by as much (0.2 % of 450 mm is 0.9 mm of label). A steel
rule reads a print to ~0.1 %, still 0.35 mm of label error.

What the lab knows exactly instead is how far its table moved: the read-back of a motorised table is good to
~0.05 mm. With the C-arm (and so the camera on its detector) still, the table carries the board through known
translations; the camera sees the board's corners move. A board of the wrong scale, fitted to the views, moves by
the wrong amount, so the scales are what make the seen motion match the read-back one. One least-squares fit over
every view: the print scales ``(s_x, s_y)`` (the corners at ``(s_x x, s_y y, 0)`` of the file's ``(x, y)``), the
board's pose in the camera at the first view, and the table's axes in the camera frame (a rotation); view ``i``
is that pose moved by ``R_cam_from_table (p_i - p_0)`` for the read-back table positions ``p_i`` (mm). The focal
length does not enter: an in-plane motion seen at any focal length measures the same millimetres.

Residuals are the corners' reprojection errors in pixels (through the calibrated camera, distortion included,
evaluated on undistorted normalised coordinates scaled by the focal length); the scales' covariance (2x2: the two
errors are correlated, both being read through the same table moves) comes from the fit's, with the pixels
weighed by their own noise and the read-backs by the table's repeatability.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from scipy.optimize import least_squares

from xray6d.calibration.camera import CameraModel
from xray6d.calibration.charuco import BoardSpec
from xray6d.calibration.rotations import matrix_to_rodrigues, rodrigues_to_matrix

#: fewest views, and the least table travel along each of the board's axes, that measure a scale to 0.02 %
MIN_VIEWS = 6
MIN_TRAVEL_MM = 40.0
#: the table's read-back repeatability, mm (1-sigma per axis and reading): each view's true position may differ
#: from its read-back by this much, which the fit allows for (and which sets the scales' 1-sigma: with 0.05 mm
#: and 56 views over +-105 x +-90 mm, about 0.01 %)
TABLE_SIGMA_MM = 0.05
#: the corners' detection noise, px (1-sigma), which weighs the pixels against the read-back
CORNER_SIGMA_PX = 0.1


@dataclass(frozen=True)
class BoardView:
    """One optical view: its name, the corners found (``uv`` (N, 2) px, ``ids`` (N,)), and the table's read-back
    position ``table_mm`` (3,) (tx, ty, tz)."""

    name: str
    uv: np.ndarray
    ids: np.ndarray
    table_mm: np.ndarray


@dataclass(frozen=True)
class PrintScale:
    """The fit: ``scale`` (s_x, s_y), their 1-sigma ``std``, the reprojection ``rms_px``, the views and corners
    used, and the table's travel (mm) along the board's x and y that measured them."""

    scale: tuple[float, float]
    std: tuple[float, float]
    rms_px: float
    views: list[str]
    corners: int
    travel_mm: tuple[float, float]
    cov: tuple[tuple[float, float], tuple[float, float]] = ((0.0, 0.0), (0.0, 0.0))  # of (s_x, s_y)


#: degrees of the polynomial terms of the board's height: a paper board bulges (up to ~1 mm over hundreds of mm),
#: and a flat model of it biases the scales by ~0.015 %; constant and linear terms are the pose's
SHAPE_TERMS = [(i, j) for n in range(2, 5) for i in range(n + 1) for j in range(n + 1) if i + j == n]
N_POSE = 11


def _height(params: np.ndarray, P: np.ndarray, centre: np.ndarray, half: np.ndarray) -> np.ndarray:
    u = (P[:, 0] - centre[0]) / half[0]
    v = (P[:, 1] - centre[1]) / half[1]
    return sum(c * u ** i * v ** j for c, (i, j) in zip(params[N_POSE:], SHAPE_TERMS))


def _model(params: np.ndarray, views: list[BoardView], xy_file: list[np.ndarray], d: list[np.ndarray],
           centre: np.ndarray, half: np.ndarray):
    sx, sy = params[:2]
    R0 = rodrigues_to_matrix(params[2:5])
    t0 = params[5:8]
    R_ct = rodrigues_to_matrix(params[8:11])
    k = N_POSE + len(SHAPE_TERMS)
    offsets = params[k:].reshape(-1, 3)  # each view's true table position minus its read-back, mm
    out = []
    for P, di, ei in zip(xy_file, d, offsets):
        X = np.c_[P[:, 0] * sx, P[:, 1] * sy, _height(params, P, centre, half)]
        c = X @ R0.T + (t0 + R_ct @ (di + ei))
        out.append(c[:, :2] / c[:, 2:3])
    return out


def fit_print_scale(views: list[BoardView], board: BoardSpec, camera: CameraModel,
                    table_sigma_mm: float = TABLE_SIGMA_MM) -> PrintScale:
    """Fit the print scales to ``views`` of ``board`` (the file's geometry: its own scales are ignored) seen by
    ``camera``; ``table_sigma_mm``: the table read-back's repeatability. Raises ValueError naming what is missing
    (too few views, too little travel along an axis)."""
    # A new spec, not model_copy: that would carry the cached, scaled corners along.
    nominal = BoardSpec(**{**board.model_dump(), "scale_x": 1.0, "scale_y": 1.0, "measured": None})
    P_all = nominal.corners_board
    views = [v for v in views if len(v.ids) >= 12]
    if len(views) < MIN_VIEWS:
        raise ValueError(f"{len(views)} views show the board (12 corners or more); at least {MIN_VIEWS} are needed")
    f = float(np.mean(np.diag(camera.K)[:2]))
    obs = [camera.undistort_points(v.uv) for v in views]
    xy_file = [P_all[v.ids][:, :2] for v in views]
    p0 = views[0].table_mm
    d = [v.table_mm - p0 for v in views]
    # Start: PnP of each view with the file's board, the table's axes from how the board's origin moved.
    poses = []
    for v, P in zip(views, xy_file):
        ok, rvec, tvec = cv2.solvePnP(np.c_[P, np.zeros(len(P))], camera.pnp_points(v.uv).reshape(-1, 1, 2),
                                      *camera.pnp_K_dist, flags=cv2.SOLVEPNP_IPPE)
        if not ok:
            raise ValueError(f"view {v.name}: the board's pose could not be solved")
        poses.append((rodrigues_to_matrix(rvec.ravel()), tvec.ravel()))
    A = np.array(d)
    B = np.array([t - poses[0][1] for _, t in poses])
    H = A.T @ B
    U, _, Vt = np.linalg.svd(H)
    R_ct = Vt.T @ np.diag([1, 1, np.sign(np.linalg.det(Vt.T @ U.T))]) @ U.T
    # Travel along the board's own axes: the table's moves expressed in the board frame.
    R0 = poses[0][0]
    in_board = A @ R_ct.T @ R0  # (n, 3): rows d_i in board axes
    travel = tuple(float(np.ptp(in_board[:, k])) for k in range(2))
    for axis, tr in zip("xy", travel):
        if tr < MIN_TRAVEL_MM:
            raise ValueError(f"the table moved the board {tr:.1f} mm along its {axis} axis; at least "
                             f"{MIN_TRAVEL_MM:g} mm along each is needed (a plan like the bundled calib_board)")
    x0 = np.r_[1.0, 1.0, matrix_to_rodrigues(R0), poses[0][1], matrix_to_rodrigues(R_ct), np.zeros(len(SHAPE_TERMS)),
               np.zeros(3 * len(views))]
    w, h = nominal.size_mm
    centre, half = np.array([w, h]) / 2, np.array([w, h]) / 2
    k = N_POSE + len(SHAPE_TERMS)

    def residuals(p):
        # pixels in units of the corners' noise, each view's read-back offset in units of the table's: the
        # read-back is a measurement too, weighed as one
        px = f * np.concatenate([(m - o).ravel() for m, o in zip(_model(p, views, xy_file, d, centre, half), obs)])
        return np.r_[px / CORNER_SIGMA_PX, p[k:] / table_sigma_mm]

    def sparsity(views):
        # a view's pixels depend on the shared parameters and its own read-back offset only: the finite
        # differences then cost a few evaluations per iteration, not one per view
        from scipy.sparse import lil_matrix

        n_px = sum(len(v.ids) for v in views)
        S = lil_matrix((2 * n_px + 3 * len(views), k + 3 * len(views)), dtype=int)
        row = 0
        for i, v in enumerate(views):
            S[row:row + 2 * len(v.ids), :k] = 1
            S[row:row + 2 * len(v.ids), k + 3 * i:k + 3 * i + 3] = 1
            row += 2 * len(v.ids)
        for i in range(len(views)):
            S[2 * n_px + 3 * i:2 * n_px + 3 * i + 3, k + 3 * i:k + 3 * i + 3] = np.eye(3, dtype=int)
        return S

    res = least_squares(residuals, x0, loss="soft_l1", f_scale=5.0, x_scale="jac", jac_sparsity=sparsity(views))
    # Corners more than 4 robust sigmas off (an edge a shadow crosses) go; then the fit again, plainly.
    n_px = sum(len(v.ids) for v in views)
    r = residuals(res.x)[:2 * n_px].reshape(-1, 2) * CORNER_SIGMA_PX
    err = np.linalg.norm(r, axis=1)
    keep = err < max(4 * 1.4826 * np.median(err), 0.05)
    sizes = [len(v.ids) for v in views]
    idx = np.split(keep, np.cumsum(sizes)[:-1])
    views = [BoardView(v.name, v.uv[k], v.ids[k], v.table_mm) for v, k in zip(views, idx)]
    obs = [o[k] for o, k in zip(obs, idx)]
    xy_file = [P[k] for P, k in zip(xy_file, idx)]
    res = least_squares(residuals, res.x, x_scale="jac", jac_sparsity=sparsity(views))
    r = res.fun
    n_px = sum(len(v.ids) for v in views)
    # The pixels weighed by their noise as the fit shows it (it may differ from CORNER_SIGMA_PX), the read-backs by
    # the table's stated repeatability: scaling both by the pixels' variance would shrink the read-backs' part,
    # which is most of the scales' uncertainty.
    J = res.jac.toarray() if hasattr(res.jac, "toarray") else res.jac
    dof = max(2 * n_px - len(res.x) + 3 * len(views), 1)
    s_px = np.sqrt(max(float(r[:2 * n_px] @ r[:2 * n_px]) / dof, 1e-12))
    J = J.copy()
    J[:2 * n_px] /= s_px
    cov = np.linalg.pinv(J.T @ J)
    px = r[:2 * n_px].reshape(-1, 2) * CORNER_SIGMA_PX
    return PrintScale((float(res.x[0]), float(res.x[1])), (float(np.sqrt(cov[0, 0])), float(np.sqrt(cov[1, 1]))),
                      float(np.sqrt(np.mean(np.sum(px ** 2, axis=1)))), [v.name for v in views], n_px, travel,
                      ((float(cov[0, 0]), float(cov[0, 1])), (float(cov[1, 0]), float(cov[1, 1]))))


def measured_board(board: BoardSpec, fit: PrintScale, session: str, unreadable: list[dict] | None = None) -> dict:
    """The board file ``calibrate board`` writes: ``board``'s own fields with the measured scales, and where they
    come from (with the views that could not be read, where there were any)."""
    data = board.model_dump()
    data.update(scale_x=round(fit.scale[0], 7), scale_y=round(fit.scale[1], 7),
                measured={"by": "calibrate board", "session": session, "views": len(fit.views),
                          "corners": fit.corners, "std": [round(s, 7) for s in fit.std],
                          "cov": [[float(f"{v:.6g}") for v in row] for row in fit.cov],
                          "rms_px": round(fit.rms_px, 4), "travel_mm": [round(t, 1) for t in fit.travel_mm],
                          **({"unreadable": unreadable} if unreadable else {})})
    return data
