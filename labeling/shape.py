"""The board's shape, estimated from all views of one session: a paper board on a table top is not flat.

A bulge of half a millimetre under the instrument lifts it by as much from where the plan puts it, and no single
view can tell (a curved board still gives a good PnP fit). Across a session the board lies still while the C-arm
views it from many angles, so each ChArUco corner's height over the board plane is triangulated from all the views
that see it, alternating with the views' poses, and a local polynomial interpolates between the heights (and under
the instrument, where the corners are hidden). Labeling then uses the corners at their heights for PnP and rests the
instrument on the surface (``calibration.placement.rest_on_surface``).

Heights are relative to the board's best-fit plane (a plane is a change of board frame that every pose absorbs),
in the board frame: z into the board, so a bulge towards the camera is negative.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from xray6d.calibration.camera import CameraModel
from xray6d.calibration.charuco import BoardSpec
from xray6d.calibration.frames import transform_from_rvec
from xray6d.calibration.placement import rest_on_surface
from xray6d.calibration.rotations import matrix_to_rodrigues

#: Gaussian width (mm) of the local polynomial fit that interpolates corner heights: a little over a square, so that
#: a point under the instrument (whose own corners are hidden) takes its height from the ring of corners around it.
SMOOTH_MM = 30.0
#: Degree of that local fit. A quadratic's slope at the instrument, fitted to the ring of corners around it, is biased
#: by the surface's odd higher-order terms, and the labels overstated the tilt under the instrument: on 0.8 mm bulges
#: of 300 mm wavelength, 0.12-0.19 deg of label rotation (median over a session). A quintic brings that to
#: 0.018-0.053 deg, and the heights measured better (:func:`estimate_shape`) to 0.004-0.017 over nine bulges
#: (issue 31 §2, bench/RESULTS.md). Even terms do not move the slope at the centre of a symmetric ring.
DEGREE = 5
_TERMS = [(i, n - i) for n in range(DEGREE + 1) for i in range(n, -1, -1)]


@dataclass(frozen=True)
class BoardShape:
    """``z(x, y)`` (mm, board frame) of the physical board: heights ``corner_z`` (N,) triangulated at the corners
    ``corner_xy`` (N, 2) with information weights ``corner_w`` (N,; 0 where never seen), interpolated by a local
    polynomial fit (:data:`DEGREE`) with Gaussian weights of width ``SMOOTH_MM``. ``views`` and ``corner_rms_mm``
    say what it rests on (the latter: corner heights against the interpolated surface)."""

    corner_xy: tuple[tuple[float, float], ...]
    corner_z: tuple[float, ...]
    corner_w: tuple[float, ...]
    views: int = 0
    corner_rms_mm: float = 0.0
    corner_sd: tuple[float, ...] = ()  # 1-sigma of each triangulated height, mm (0: never seen; empty: not known)

    def z(self, x, y, weights: np.ndarray | None = None) -> np.ndarray:
        xy, zc = np.asarray(self.corner_xy), np.asarray(self.corner_z)
        w = np.asarray(self.corner_w) if weights is None else weights
        x, y = np.broadcast_arrays(np.asarray(x, np.float64), np.asarray(y, np.float64))
        out = np.empty(x.shape)
        for idx in np.ndindex(x.shape):
            d = xy - [x[idx], y[idx]]
            g = w * np.exp(-0.5 * (d ** 2).sum(1) / SMOOTH_MM ** 2)
            A = np.stack([d[:, 0] ** i * d[:, 1] ** j for i, j in _TERMS], 1)
            sw = np.sqrt(g)
            out[idx] = np.linalg.lstsq(A * sw[:, None], zc * sw, rcond=None)[0][0]
        return out

    def slope(self, x: float, y: float, eps: float = 0.5, weights: np.ndarray | None = None) -> tuple[float, float]:
        return (float(self.z(x + eps, y, weights) - self.z(x - eps, y, weights)) / (2 * eps),
                float(self.z(x, y + eps, weights) - self.z(x, y - eps, weights)) / (2 * eps))

    def _weights(self, x: float, y: float, weights: np.ndarray | None = None, eps: float = 0.5) -> np.ndarray:
        """(3, N): the surface's height and its two slopes at (x, y) as linear combinations of the corner heights
        (the local fit is linear in them), computed as :meth:`z` and :meth:`slope` compute them."""
        xy = np.asarray(self.corner_xy)
        w = np.asarray(self.corner_w) if weights is None else weights

        def row(px: float, py: float) -> np.ndarray:
            d = xy - [px, py]
            sw = np.sqrt(w * np.exp(-0.5 * (d ** 2).sum(1) / SMOOTH_MM ** 2))
            A = np.stack([d[:, 0] ** i * d[:, 1] ** j for i, j in _TERMS], 1)
            return np.linalg.pinv(A * sw[:, None])[0] * sw

        return np.stack([row(x, y), (row(x + eps, y) - row(x - eps, y)) / (2 * eps),
                         (row(x, y + eps) - row(x, y - eps)) / (2 * eps)])

    def rest_uncertainty(self, x: float, y: float, reach_mm: float = 60.0) -> np.ndarray:
        """(3,) 1-sigma of the surface's height (mm) and its two slopes at (x, y), where the instrument hides the
        corners (those within ``reach_mm`` never seen): the corner heights' noise (``corner_sd``) carried through
        the interpolation, plus the interpolation's own error, measured by hiding the same pattern of corners around
        other points of the board that the session did see. There the surface interpolated over the hole is compared
        with the one fitted through it, and what the heights' noise explains of the difference is taken off. Zeros
        when no corner near (x, y) is hidden or the heights' noise is not known."""
        xy, w = np.asarray(self.corner_xy), np.asarray(self.corner_w)
        sd = np.asarray(self.corner_sd, np.float64)
        near = np.hypot(xy[:, 0] - x, xy[:, 1] - y) < reach_mm
        hole = xy[near & (w == 0)] - [x, y]
        if not len(hole) or len(sd) != len(xy):
            return np.zeros(3)
        zc = np.asarray(self.corner_z, np.float64)
        L = self._weights(x, y)
        var = (L ** 2) @ sd ** 2
        # The other places sit where (x, y) sits in its square, so that the hole falls on corners there as it does
        # here, and as far inside the seen corners as the fit's reach: near the board's edge the fit extrapolates,
        # which it does not under an instrument that lies inside the board.
        offset = np.array([x, y]) - xy[np.argmin(np.hypot(xy[:, 0] - x, xy[:, 1] - y))]
        lo, hi = xy[w > 0].min(0) + SMOOTH_MM, xy[w > 0].max(0) - SMOOTH_MM
        cands = [c for c in xy[w > 0] + offset
                 if np.all(c >= lo - 1e-6) and np.all(c <= hi + 1e-6) and np.hypot(c[0] - x, c[1] - y) >= 1.0]
        # A spread of 24 places measures the error as well as every one (~40 on an 11x9 board), at half the cost.
        cands = [cands[i] for i in np.unique(np.linspace(0, len(cands) - 1, min(len(cands), 24)).astype(int))]
        excess = []
        for c in cands:
            dist = np.linalg.norm(xy[None] - (c + hole)[:, None], axis=2)  # (hole corners, board corners)
            idx = dist.argmin(1)
            if np.any(dist[np.arange(len(hole)), idx] > 1.0) or np.any(w[idx] == 0):
                continue
            cut = w.copy()
            cut[idx] = 0.0
            # Over the hole, and through it: both are linear in the same heights, so the noise their difference
            # carries is known exactly; what is left over is the interpolation's own error.
            dL = self._weights(*c, weights=cut) - self._weights(*c)
            excess.append((dL @ zc) ** 2 - (dL ** 2) @ sd ** 2)
        if len(excess) >= 3:
            var = var + np.clip(np.mean(excess, axis=0), 0.0, None)
        return np.sqrt(var)

    def corners(self, board: BoardSpec) -> np.ndarray:
        """The board's ChArUco corners (N, 3) mm at their heights (a corner never seen: interpolated)."""
        P = board.corners_board.copy()
        w = np.asarray(self.corner_w)
        P[:, 2] = np.where(w > 0, self.corner_z, 0.0)
        if np.any(w == 0):
            P[w == 0, 2] = self.z(P[w == 0, 0], P[w == 0, 1])
        return P

    def rest(self, T_board_from_obj: np.ndarray) -> np.ndarray:
        x, y = T_board_from_obj[0, 3], T_board_from_obj[1, 3]
        return rest_on_surface(T_board_from_obj, float(self.z(x, y)), *self.slope(x, y))

    def to_dict(self) -> dict:
        return {"corner_xy": [list(map(float, p)) for p in self.corner_xy], "corner_z": list(map(float, self.corner_z)),
                "corner_w": list(map(float, self.corner_w)), "views": self.views, "corner_rms_mm": self.corner_rms_mm,
                "corner_sd": list(map(float, self.corner_sd))}

    @classmethod
    def from_dict(cls, d: dict) -> "BoardShape":
        return cls(tuple(map(tuple, d["corner_xy"])), tuple(d["corner_z"]), tuple(d["corner_w"]), d.get("views", 0),
                   d.get("corner_rms_mm", 0.0), tuple(d.get("corner_sd", ())))


def _project(T: np.ndarray, P: np.ndarray, camera: CameraModel) -> np.ndarray:
    """Pixels as :meth:`CameraModel.pnp_points` has them (a fisheye's as a pinhole of its K would see them)."""
    K, dist = camera.pnp_K_dist
    return cv2.projectPoints(P, matrix_to_rodrigues(T[:3, :3]), T[:3, 3], K, dist)[0].reshape(-1, 2)


#: Under the surface found so far, an observation more than OUTLIER_SIGMAS of its view's own robust sigma (at least
#: OUTLIER_FLOOR_PX) from where the surface puts it is left out of the next round. In the steep views that see the
#: heights best, a few foreshortened corners are refined 0.3-1.3 px off (1 % of the observations); least squares
#: over every observation alike spread them over their neighbours' heights: on 0.8 mm bulges the heights came out
#: 6-11 um RMS off instead of 3, and the slope under the instrument 0.014-0.029 deg from what exact heights give
#: instead of 0.007-0.011 (bench/RESULTS.md, issue 31 §2).
OUTLIER_SIGMAS = 5.0
OUTLIER_FLOOR_PX = 0.15


def _view_sigma(r: np.ndarray) -> float:
    """Robust 1-sigma per coordinate (px) of residuals ``r`` (n, 2): the median of their lengths, which for a
    round Gaussian is sigma sqrt(2 ln 2)."""
    return float(np.median(np.linalg.norm(r, axis=1)) / np.sqrt(2 * np.log(2)))


def estimate_shape(views: list[tuple[np.ndarray, np.ndarray, np.ndarray]], board: BoardSpec, camera: CameraModel,
                   iterations: int = 8) -> BoardShape:
    """The board's shape from views (corner ids (n,), distorted px (n, 2), first ``T_cam_from_board`` (4, 4)) of
    one session, each already cleared of corners near the instrument.

    Heights and poses alternate: each corner's height is solved from its views with the poses held, then each pose
    refitted to the corners at their heights. Each view is weighted by its own noise (a steep view's foreshortened
    corners are found less exactly, and sees the heights best), and from the second round on the observations that
    the surface leaves :data:`OUTLIER_SIGMAS` robust sigmas off are left out."""
    P = board.corners_board.copy()
    N = len(P)
    Ts = [np.asarray(T, np.float64).copy() for _, _, T in views]
    views = [(ids, camera.pnp_points(uv), T) for ids, uv, T in views]
    K, dist = camera.pnp_K_dist
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 30, 1e-10)
    keep = [np.ones(len(ids), bool) for ids, _, _ in views]
    sigma = np.ones(len(views))  # each view's robust 1-sigma per coordinate, px (1 until the first round measures it)
    info = np.zeros(N)
    for it in range(iterations):
        num, info = np.zeros(N), np.zeros(N)
        for k, ((ids, uv, _), T) in enumerate(zip(views, Ts)):
            m = keep[k]
            X = P[ids[m]]
            u0 = _project(T, X, camera)
            J = (_project(T, X + [0.0, 0.0, 0.01], camera) - u0) / 0.01  # d(uv)/dz per corner
            r = uv[m] - u0
            np.add.at(num, ids[m], (J * r).sum(1) / sigma[k] ** 2)
            np.add.at(info, ids[m], (J * J).sum(1) / sigma[k] ** 2)
        seen = info > 0
        P[seen, 2] += num[seen] / info[seen]
        # Gauge: the best-fit plane of the heights is a change of board frame; take it out, refit the poses.
        A = np.c_[np.ones(seen.sum()), P[seen, 0], P[seen, 1]]
        w = np.sqrt(info[seen])
        plane = np.linalg.lstsq(A * w[:, None], P[seen, 2] * w, rcond=None)[0]
        P[:, 2] -= np.c_[np.ones(N), P[:, 0], P[:, 1]] @ plane
        for k, ((ids, uv, _), T) in enumerate(zip(views, Ts)):
            m = keep[k]
            rvec = matrix_to_rodrigues(T[:3, :3]).reshape(3, 1)
            rvec, tvec = cv2.solvePnPRefineLM(P[ids[m]], uv[m], K, dist, rvec, T[:3, 3].reshape(3, 1).copy(), crit)
            Ts[k] = transform_from_rvec(rvec, tvec)
        if it < iterations - 1:
            # Each view's noise under the surface found so far, and from the second round on (once the poses
            # have followed the heights away from the flat start) its outliers.
            for k, ((ids, uv, _), T) in enumerate(zip(views, Ts)):
                r = uv - _project(T, P[ids], camera)
                s = max(_view_sigma(r[keep[k]]), 0.01)
                if it >= 1:
                    keep[k] = np.linalg.norm(r, axis=1) < max(OUTLIER_SIGMAS * s, OUTLIER_FLOOR_PX)
                    if keep[k].sum() < 6:  # a view the surface does not explain: it keeps its weight, not its say
                        keep[k][:] = True
                sigma[k] = s
    w = info / info.max()
    shape = BoardShape(tuple(map(tuple, P[:, :2])), tuple(map(float, P[:, 2])), tuple(map(float, w)), len(views))
    seen = info > 0
    resid = P[seen, 2] - shape.z(P[seen, 0], P[seen, 1])
    # Each height's 1-sigma from its information, the views weighted by their measured noise (px per coordinate),
    # which the fit's own parameters (heights and poses) have taken a little out of the residuals.
    n_obs = 2 * sum(int(m.sum()) for m in keep)
    dof = np.sqrt(n_obs / max(n_obs - int(seen.sum()) - 6 * len(views), 1))
    sd = np.where(seen, dof / np.sqrt(np.where(seen, info, 1.0)), 0.0)
    return BoardShape(shape.corner_xy, shape.corner_z, shape.corner_w, len(views), float(np.sqrt(np.mean(resid ** 2))),
                      tuple(map(float, sd)))
