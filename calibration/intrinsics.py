"""Camera intrinsics from views of a planar target (``calibrate camera``, DESIGN §7).

Views where the target is not found, comes back flipped, or whose reprojection error is an outlier are rejected and
listed. Circle centres carry a perspective bias (the centre of a circle's image is not the image of its centre:
~0.05 px for a 7 mm circle at 350 mm, enough to pull the focal length ~0.03 % low), so for a circle grid the
calibration is repeated with each observation corrected by the bias that the current estimate predicts.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from xray6d.calibration.camera import project_points, project_with_jacobian
from xray6d.errors import Xray6dError

DIST_NAMES = ("k1", "k2", "p1", "p2", "k3")
#: Every OpenCV coefficient in its order: the standard five, the rational model's k4-k6, the thin prism's s1-s4 and
#: the tilted sensor's two angles (rad).
ALL_DIST_NAMES = DIST_NAMES + ("k4", "k5", "k6", "s1", "s2", "s3", "s4", "tau_x", "tau_y")

#: ``calibrate camera --model``: (number of coefficients, OpenCV calibration flags). The rational model suits wide
#: lenses whose distortion a polynomial in r² cannot follow to the corners; thin prism and tilted add a decentred
#: lens and a sensor not square to the axis. More coefficients need points out to the corners (``coverage``).
MODELS = {
    "standard": (5, 0),
    "rational": (8, cv2.CALIB_RATIONAL_MODEL),
    "thin-prism": (12, cv2.CALIB_RATIONAL_MODEL | cv2.CALIB_THIN_PRISM_MODEL),
    "tilted": (14, cv2.CALIB_RATIONAL_MODEL | cv2.CALIB_THIN_PRISM_MODEL | cv2.CALIB_TILTED_MODEL),
    # cv2.fisheye: k1-k4 of the angle polynomial; for lenses wider than a polynomial in r can follow.
    "fisheye": (4, cv2.fisheye.CALIB_RECOMPUTE_EXTRINSIC | cv2.fisheye.CALIB_FIX_SKEW),
}
FISHEYE_NAMES = ("k1", "k2", "k3", "k4")


def lens_of(model: str) -> str:
    """The :class:`CameraModel` lens a calibration model is: ``fisheye`` for it, ``pinhole`` for the rest."""
    return "fisheye" if model == "fisheye" else "pinhole"


def intrinsic_names(n_dist: int, lens: str = "pinhole") -> tuple[str, ...]:
    """Names of the intrinsics a covariance runs over for a model of ``n_dist`` coefficients (at least the five
    standard ones: a 4-coefficient pinhole model is carried with k3 = 0; a fisheye's are its four)."""
    if lens == "fisheye":
        return ("fx", "fy", "cx", "cy") + FISHEYE_NAMES
    return ("fx", "fy", "cx", "cy") + ALL_DIST_NAMES[:max(5, n_dist)]


class CalibrationError(Xray6dError, ValueError):
    """A calibration cannot be computed from the input, or its result fails a quality gate."""


@dataclass
class ViewRecord:
    """One view's fate: ``status`` is ``used``, ``not_found``, ``flipped``, ``outlier`` or ``unreadable``."""

    name: str
    status: str
    rms_px: float | None = None
    points: int = 0


@dataclass
class CameraCalibration:
    """``K`` (3, 3) px, ``dist`` (n,) OpenCV order (n = 5, 8, 12 or 14 by ``model``), ``image_size`` (w, h),
    ``rms_px`` over the used views, ``std`` one-sigma uncertainties of fx, fy, cx, cy and the coefficients
    (calibrateCameraExtended), ``cov`` (4 + n, 4 + n) their covariance in that order (:func:`intrinsics_covariance`),
    which labeling propagates into each label; ``coverage`` where the points are (:mod:`.coverage`)."""

    K: np.ndarray
    dist: np.ndarray
    image_size: tuple[int, int]
    rms_px: float
    std: dict[str, float]
    views: list[ViewRecord]
    target: str
    cov: np.ndarray | None = None
    model: str = "standard"
    coverage: dict = field(default_factory=dict)
    residuals: list[np.ndarray] = field(default_factory=list, repr=False)  # (N, 2) per used view, px
    image_points: list[np.ndarray] = field(default_factory=list, repr=False)

    @property
    def views_used(self) -> list[str]:
        return [v.name for v in self.views if v.status == "used"]

    def to_dict(self, session: str | None = None) -> dict:
        return {
            "K": np.round(self.K, 6).tolist(),
            "dist": [round(float(v), 9) for v in self.dist],
            "image_size": list(self.image_size),
            "rms_px": round(float(self.rms_px), 5),
            "model": self.model,
            "std": {k: float(f"{v:.4g}") for k, v in self.std.items()},
            **({"cov": [[float(f"{v:.6g}") for v in row] for row in self.cov]} if self.cov is not None else {}),
            **({"coverage": self.coverage} if self.coverage else {}),
            "target": self.target,
            "session": session,
            "views_used": self.views_used,
            "per_view": [{"view": v.name, "status": v.status, "points": v.points,
                          **({"rms_px": round(v.rms_px, 5)} if v.rms_px is not None else {})} for v in self.views],
        }


def disk_bias(centres: np.ndarray, normals: np.ndarray | None, radius_mm: float, rvec, tvec, K, dist,
              apex: np.ndarray | None = None, samples: int = 96, lens: str = "pinhole") -> np.ndarray:
    """(N, 2) px: where the area centroid of each projected disk lies relative to the projection of a reference
    point (its centre, or ``apex`` (N, 3)) -- the perspective and distortion bias of a detected blob centre.

    ``centres`` (N, 3) mm and ``normals`` (N, 3) (None: all +z, a flat target) in the frame ``rvec``, ``tvec`` map
    into the camera (K, dist). The disks' images are 5-10 px across here, and the bias is ~0.1 px: as large as the
    whole error budget of the dome calibration, so it cannot be left in.
    """
    centres = np.asarray(centres, np.float64).reshape(-1, 3)
    n = np.tile([0.0, 0.0, 1.0], (len(centres), 1)) if normals is None else np.asarray(normals, np.float64)
    n = n / np.linalg.norm(n, axis=1, keepdims=True)
    # an orthonormal basis (u, v) of each disk's plane
    helper = np.where(np.abs(n[:, :1]) < 0.9, [[1.0, 0.0, 0.0]], [[0.0, 1.0, 0.0]])
    u = np.cross(n, helper)
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    v = np.cross(n, u)
    a = np.linspace(0, 2 * np.pi, samples, endpoint=False)
    ring = radius_mm * (np.cos(a)[None, :, None] * u[:, None] + np.sin(a)[None, :, None] * v[:, None])
    pts = (centres[:, None, :] + ring).reshape(-1, 3)
    ref = centres if apex is None else np.asarray(apex, np.float64).reshape(-1, 3)
    uv = project_points(np.vstack([pts, ref]), rvec, tvec, K, dist, lens)
    rim = uv[: len(pts)].reshape(len(centres), samples, 2)
    x, y = rim[..., 0], rim[..., 1]
    xn, yn = np.roll(x, -1, 1), np.roll(y, -1, 1)
    cross = x * yn - xn * y
    area = cross.sum(1) / 2
    cx = ((x + xn) * cross).sum(1) / (6 * area)
    cy = ((y + yn) * cross).sum(1) / (6 * area)
    return np.stack([cx, cy], 1) - uv[len(pts):]


def calibrate_views(names: list[str], object_points: list[np.ndarray], image_points: list[np.ndarray],
                    image_size: tuple[int, int], *, circle_radius_mm: float | None = None, min_views: int = 8,
                    outlier_factor: float = 3.0, outlier_floor_px: float = 0.3, target: str = "",
                    rejected: list[ViewRecord] = (), model: str = "standard") -> CameraCalibration:
    """Calibrate from per-view correspondences (object (N, 3) mm, image (N, 2) px).

    Views whose RMS exceeds ``outlier_factor`` x the median (and ``outlier_floor_px``) are dropped one at a time,
    worst first, and the calibration repeated. ``circle_radius_mm``: correct the circles' perspective bias.
    ``model``: a key of :data:`MODELS`.
    """
    from xray6d.calibration.coverage import coverage_report

    if model not in MODELS:
        raise CalibrationError(f"camera model {model!r} unknown; allowed: {', '.join(MODELS)}")
    n_dist, flags = MODELS[model]
    lens = lens_of(model)
    views = list(rejected)
    keep = list(range(len(names)))
    obs = [np.asarray(p, np.float64).reshape(-1, 2) for p in image_points]
    obj = [np.asarray(p, np.float64).reshape(-1, 3) for p in object_points]
    while True:
        if len(keep) < min_views:
            found = len(names)
            raise CalibrationError(f"only {len(keep)} usable views (of {found} with the target found, "
                                   f"{len(names) + len(rejected)} in all); at least {min_views} are needed: add "
                                   "views with the target whole in the frame, tilted and spread over the image")
        corr = [obs[i].copy() for i in keep]
        for it in range(3 if circle_radius_mm else 1):
            o32 = [obj[i].astype(np.float32) for i in keep]
            i32 = [c.astype(np.float32) for c in corr]
            crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 200, 1e-12)
            guess, use = (None, None), flags
            if flags and lens == "pinhole":
                # The rational model's numerator and denominator trade against each other: started from nothing
                # it stopped at 7x the standard model's RMS, 5 px off in cx, on a lens the standard model fits.
                # Started from the standard model's solution it refines it.
                _, K0, d0, *_ = cv2.calibrateCamera(o32, i32, tuple(image_size), None, None, criteria=crit)
                guess = (K0, np.r_[np.asarray(d0).reshape(-1)[:5], np.zeros(n_dist - 5)])
                use = flags | cv2.CALIB_USE_INTRINSIC_GUESS
            if lens == "fisheye":
                rms, K, dist, rvecs, tvecs, per_view = _calibrate_fisheye([obj[i] for i in keep], corr,
                                                                           tuple(image_size), flags, crit)
            else:
                rms, K, dist, rvecs, tvecs, _, _, per_view = cv2.calibrateCameraExtended(
                    o32, i32, tuple(image_size), *guess, flags=use, criteria=crit)
            if circle_radius_mm and it < 2:
                corr = [obs[i] - disk_bias(obj[i], None, circle_radius_mm, rvecs[n], tvecs[n], K, dist, lens=lens)
                        for n, i in enumerate(keep)]
        per_view = np.asarray(per_view).reshape(-1)
        med = float(np.median(per_view))
        worst = int(np.argmax(per_view))
        if per_view[worst] > max(outlier_factor * med, outlier_floor_px) and len(keep) > min_views:
            views.append(ViewRecord(names[keep[worst]], "outlier", float(per_view[worst]), len(obs[keep[worst]])))
            keep.pop(worst)
            continue
        break
    dist = np.asarray(dist, np.float64).reshape(-1)[:n_dist]
    _check_radial(dist, K, image_size, model)
    cov = intrinsics_covariance([obj[i] for i in keep], corr, rvecs, tvecs, K, dist, lens)
    residuals = [corr[n] - project_points(obj[i], rvecs[n], tvecs[n], K, dist, lens) for n, i in enumerate(keep)]
    used = [ViewRecord(names[i], "used", float(per_view[n]), len(obs[i])) for n, i in enumerate(keep)]
    order = {nm: k for k, nm in enumerate(names)}
    all_views = sorted(used + views, key=lambda v: order.get(v.name, -1))
    # The covariance's diagonal is calibrateCameraExtended's std (to 1e-3, tested); cv2.fisheye gives none.
    std = dict(zip(intrinsic_names(n_dist, lens), map(float, np.sqrt(np.diag(cov)))))
    points = [corr[n] for n in range(len(keep))]
    coverage = coverage_report([obs[i] for i in keep], tuple(image_size), K, dist, cov, lens)
    return CameraCalibration(K, dist, tuple(image_size), float(rms), std, all_views, target, cov, model, coverage,
                             residuals, points)


def _calibrate_fisheye(obj: list[np.ndarray], img: list[np.ndarray], size: tuple[int, int], flags: int, crit):
    """(rms px, K, dist (4,), rvecs, tvecs, per-view RMS px) from ``cv2.fisheye.calibrate``, which gives no
    per-view errors: they are computed here as calibrateCameraExtended's are."""
    o = [np.asarray(p, np.float64).reshape(-1, 1, 3) for p in obj]
    i = [np.asarray(p, np.float64).reshape(-1, 1, 2) for p in img]
    try:
        rms, K, dist, rvecs, tvecs = cv2.fisheye.calibrate(o, i, size, None, None, flags=flags, criteria=crit)
    except cv2.error as exc:
        raise CalibrationError(f"the fisheye calibration did not converge ({str(exc).strip().splitlines()[-1]}): "
                               "add views spread over the image, tilted") from None
    dist = np.asarray(dist, np.float64).reshape(-1)
    per_view = [float(np.sqrt(np.mean(np.sum((np.asarray(p, np.float64).reshape(-1, 2) - project_points(
        q, r, t, K, dist, "fisheye")) ** 2, axis=1)))) for p, q, r, t in zip(img, obj, rvecs, tvecs)]
    return float(rms), K, dist, rvecs, tvecs, np.array(per_view)


def _corner_radius(K: np.ndarray, size: tuple[int, int]) -> float:
    """The farthest image corner's distance from the principal point, in focal lengths (distorted, normalised)."""
    w, h = size
    corner = np.array([[0, 0], [w, 0], [0, h], [w, h]], float)
    return float(np.max(np.linalg.norm((corner - K[:2, 2]) / np.diag(K)[:2], axis=1)))


def _first_failure(mapped: np.ndarray, bad: np.ndarray, target: float) -> int | None:
    """Index of the first sample where a lens's monotonic mapping goes wrong (``bad`` there, or ``mapped`` stops
    growing) before it reaches ``target``; its last sample when it never reaches it; None when it does, cleanly."""
    fold = np.diff(mapped, prepend=-np.inf) <= 0
    reach = np.flatnonzero(mapped >= target)
    end = int(reach[0]) if reach.size else len(mapped) - 1
    hit = np.flatnonzero((bad | fold)[:end + 1])
    if hit.size:
        return int(hit[0])
    return None if reach.size else end


def _check_radial(dist: np.ndarray, K: np.ndarray, image_size: tuple[int, int], model: str) -> None:
    """Refuse a model whose radial mapping folds or has a pole inside the image: r_d = r (1 + k1 r² + k2 r⁴ +
    k3 r⁶) / (1 + k4 r² + k5 r⁴ + k6 r⁶) must grow with r out to the image's corners (a fisheye's θ_d = θ (1 + k1 θ²
    + k2 θ⁴ + k3 θ⁶ + k4 θ⁸) with θ, below 90 deg). A rational model fitted to a lens the standard one describes has
    been seen to put its denominator's zero inside the image (k1 = -1.85 over k4 = -1.73): its residuals are as
    small, but the corners are pixels off and every later use of it is unstable."""
    rd_corner = _corner_radius(K, image_size)
    advice = ("the points do not pin its coefficients down: "
              + ("" if model in ("standard", "fisheye") else "use --model standard, or ")
              + "acquire a plan that reaches the image's corners (acquire camera-plan)")
    if model == "fisheye":
        t = np.linspace(0.0, np.pi / 2, 1200)
        t2 = t * t
        k1, k2, k3, k4 = np.r_[dist, np.zeros(4)][:4]
        td = t * (1 + k1 * t2 + k2 * t2 ** 2 + k3 * t2 ** 3 + k4 * t2 ** 4)
        i = _first_failure(td, np.zeros(len(t), bool), rd_corner)
        if i is not None:
            how = "folds back" if i and td[i] <= td[i - 1] else "never reaches the corners"
            raise CalibrationError(f"the fisheye lens model fitted here is degenerate: its angle mapping {how} at "
                                   f"{np.degrees(t[i]):.0f} deg, before the image's corners; {advice}")
        return
    k1, k2, p1, p2, k3, k4, k5, k6 = np.r_[dist, np.zeros(8)][:8]
    # The undistorted radius that maps to the corners' distorted one is what the mapping must reach without folding
    # (a barrel lens's is the larger).
    r = np.linspace(0.0, 3.0 * rd_corner, 1200)
    r2 = r * r
    num = 1 + k1 * r2 + k2 * r2 ** 2 + k3 * r2 ** 3
    den = 1 + k4 * r2 + k5 * r2 ** 2 + k6 * r2 ** 3
    rd = r * num / np.where(np.abs(den) < 1e-9, 1e-9, den)
    i = _first_failure(rd, den < 0.2, rd_corner)
    if i is not None:
        why = f"its denominator falls to {den[i]:.2f}" if den[i] < 0.2 else "its radial mapping folds back"
        raise CalibrationError(f"the {model} lens model fitted here is degenerate: {why} at r = {r[i]:.2f} "
                               f"(normalised), before it reaches the image's corners (r = {rd_corner:.2f} distorted); "
                               + advice)


def intrinsics_covariance(object_points: list[np.ndarray], image_points: list[np.ndarray], rvecs, tvecs,
                          K: np.ndarray, dist: np.ndarray, lens: str = "pinhole") -> np.ndarray:
    """(4 + n, 4 + n) covariance of (fx, fy, cx, cy and the n coefficients of ``dist``) at a calibration's
    solution, every view's pose
    marginalised out (the Schur complement of the Gauss-Newton normal matrix), with the residual variance as the
    points' noise. calibrateCameraExtended gives only its diagonal; the correlations (fx with fy, k1 with k2 and
    k3) are what make a focal-length error and a distortion error partly cancel in a board pose, so a label's
    error bar needs them. Views (N, 3) mm and (N, 2) px, the views' ``rvecs``/``tvecs`` as OpenCV returns them."""
    dist = np.asarray(dist, np.float64).reshape(-1)
    n = 4 + dist.size
    U = np.zeros((n, n))
    S = np.zeros((n, n))
    sq, n_obs = 0.0, 0
    for obj, img, rv, tv in zip(object_points, image_points, rvecs, tvecs):
        # The view's pose; fx, fy, cx, cy and the coefficients.
        uv, A, B = project_with_jacobian(np.asarray(obj, np.float64), rv, tv, K, dist, lens)
        r = uv - np.asarray(img, np.float64).reshape(-1, 2)
        sq += float(np.sum(r ** 2))
        n_obs += r.size
        W = B.T @ A
        U += B.T @ B
        S += W @ np.linalg.solve(A.T @ A, W.T)
    s2 = sq / max(n_obs - n - 6 * len(object_points), 1)
    return np.linalg.pinv(U - S) * s2


def plot_residuals(cal: CameraCalibration, path) -> None:
    """Residual plot (PNG): the model's predicted 1-sigma displacement over the image (the colour; where it is
    high the model extrapolates: no points there) under the residual vectors (x 200), and each view's RMS."""
    from matplotlib.figure import Figure  # not pyplot: the caller's backend stays as it is

    from xray6d.calibration.coverage import predicted_sigma

    fig = Figure(figsize=(13, 5))
    ax, bx = fig.subplots(1, 2, gridspec_kw={"width_ratios": [1.4, 1]})
    w, h = cal.image_size
    if cal.cov is not None:
        step = 16
        uv, s = predicted_sigma(cal.K, cal.dist, cal.cov, cal.image_size, step, lens_of(cal.model))
        grid = s.reshape(len(np.unique(uv[:, 1])), -1)
        im = ax.imshow(grid, extent=(0, w, h, 0), cmap="magma_r", vmin=0, vmax=max(0.1, float(grid.max())),
                       interpolation="nearest", alpha=0.7)
        fig.colorbar(im, ax=ax, fraction=0.035, pad=0.02, label="model 1-sigma (px)")
    for uv, r in zip(cal.image_points, cal.residuals):
        ax.quiver(uv[:, 0], uv[:, 1], r[:, 0], r[:, 1], angles="xy", scale_units="xy", scale=1 / 200, width=0.002)
    ax.set_xlim(0, w)
    ax.set_ylim(h, 0)
    ax.set_aspect("equal")
    uncovered = cal.coverage.get("corners_uncovered") if cal.coverage else None
    ax.set_title(f"residuals x 200 (RMS {cal.rms_px:.3f} px, {len(cal.residuals)} views)"
                 + (f"; no points: {', '.join(uncovered)}" if uncovered else ""), fontsize=9)
    names = [v.name for v in cal.views if v.rms_px is not None]
    rms = [v.rms_px for v in cal.views if v.rms_px is not None]
    colours = ["tab:blue" if v.status == "used" else "tab:red" for v in cal.views if v.rms_px is not None]
    bx.bar(range(len(rms)), rms, color=colours)
    bx.set_xticks(range(len(rms)), names, rotation=90, fontsize=6)
    bx.set_ylabel("view RMS (px); red: rejected")
    fig.tight_layout()
    fig.savefig(path, dpi=110, format="png")  # path may be an open file
