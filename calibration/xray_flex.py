"""``calibrate xray``: the X-ray projection per C-arm pose, measured from the dome's X-ray views (flex).

A real C-arm flexes: as the gantry turns, gravity bends the arm and the focal spot moves against the detector by
millimetres, so the projection differs from the header's geometry by pixels. The detector, its pixels and the camera
bolted beside them stay together; what moves is the source, ``XrayProjection.source_offset_mm`` (detector axes, mm).

Per X-ray view of a dome session:

1. the dome's cylinders come from the session's CBCT (:func:`xray6d.calibration.dome.segment_cylinders`), carried
   into the view as ``calibrate dome`` carries them: through the C-arm model at the reported angles and SID to the
   detector, which goes where the C-arm model puts it (only the source moves against it). The dome sits at the
   isocentre, so the angles' read-back noise (0.02 deg) moves it by hundredths of a mm. Its pose from the camera
   instead (the ends matched in each optical frame) was 0.3-0.9 mm off along the camera's tilt, measured on the
   simulator, and is not used;
2. each cylinder's projected centroid is measured in the X-ray: the stored values are linear in the line integral
   (MONOCHROME2, ``S = white + c ln I``), so the first moment of the background-subtracted values over the
   cylinder's footprint is the centroid of its line integral, whatever the detector's gain;
3. the offset is fitted by Levenberg-Marquardt to those centroids, each predicted as the centroid of the
   cylinder's volume seen from the source, weighted by ``(SID / z)^2`` as a line-integral image weights it (not
   the projection of its centre, which differs by ~0.05 px). Its lateral part the cylinders measure to a few
   hundredths of a mm; its axial part (a longer or shorter SID) changes a 110 mm dome's magnification at ~700 mm
   too little (~1 mm per view), so it stays the header's, and the covariance carries a prior 1-sigma for it,
   :data:`AXIAL_PRIOR_MM`, into each label's error bar.

The views make a table over the angles (:class:`XrayTable`) that ``label project`` interpolates where
``CALIB/xray.yaml`` is present.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from functools import cached_property
from pathlib import Path

import cv2
import numpy as np
from scipy.optimize import least_squares
from scipy.spatial import Delaunay

from xray6d.calibration.carm import CarmModel
from xray6d.calibration.dome import Cylinders
from xray6d.calibration.frames import transform_points
from xray6d.calibration.xray import XrayProjection, project
from xray6d.config import yaml_load
from xray6d.errors import ConfigError

#: the footprint margins of the centroid measurement's passes, px: a wide first pass finds a cylinder however far the
#: header puts it (a few mm of flex is ~10 px), the narrow last ones keep neighbours and noise out
PASSES_PX = (14.0, 8.0, 5.0, 5.0)
RING_PX = 6  # width of the background ring around a footprint
#: the 1-sigma assumed for the axial offset (mm), which the dome cannot measure: an assumption, not a measurement,
#: carried into every label's error bar (``calibrate xray --axial-sigma`` for a lab that knows its C-arm better)
AXIAL_PRIOR_MM = 0.5
#: a cylinder whose centroid lies further than this, and 3x the view's median, from the fit is left out (px)
OUTLIER_PX = 0.4


@dataclass(frozen=True)
class CylinderSamples:
    """Each cylinder as points in the CT's iso-at-scan frame (mm): ``volume`` (C, S, 3) area- and length-uniform
    samples of its body, ``rims`` (C, R, 3) points around both ends' rims (their projection's hull is the
    cylinder's silhouette)."""

    volume: np.ndarray
    rims: np.ndarray


def cylinder_samples(cyl: Cylinders, T_iso_from_patient: np.ndarray, radius_mm: float, n_length: int = 8,
                     n_disk: int = 24, n_rim: int = 16) -> CylinderSamples:
    """:class:`CylinderSamples` of the CT's cylinders (``cyl`` in the patient frame), ``radius_mm`` their radius."""
    R, t = T_iso_from_patient[:3, :3], T_iso_from_patient[:3, 3]
    ends, axes = cyl.ends @ R.T + t, cyl.axes @ R.T
    # equal-area rings of equally spaced points: the samples' mean is the axis itself, which a spiral's is not
    rings, per = 4, max(n_disk // 4, 6)
    r = np.sqrt((np.arange(rings) + 0.5) / rings)[:, None]
    a = (np.arange(per) + 0.5 * (np.arange(rings) % 2)[:, None]) * 2 * np.pi / per
    disk = np.c_[(r * np.cos(a)).ravel(), (r * np.sin(a)).ravel()] * radius_mm
    phi = np.linspace(0, 2 * np.pi, n_rim, endpoint=False)
    rim = np.c_[np.cos(phi), np.sin(phi)] * radius_mm
    vol, rims = [], []
    for e, a, L in zip(ends, axes, cyl.lengths_mm):
        u = np.cross(a, [1.0, 0.0, 0.0] if abs(a[0]) < 0.9 else [0.0, 1.0, 0.0])
        u /= np.linalg.norm(u)
        v = np.cross(a, u)
        along = (np.arange(n_length) + 0.5) / n_length * L
        cross = disk[:, :1] * u + disk[:, 1:] * v
        vol.append((e - along[:, None, None] * a + cross[None]).reshape(-1, 3))
        ring = rim[:, :1] * u + rim[:, 1:] * v
        rims.append(np.vstack([e + ring, e - L * a + ring]))
    return CylinderSamples(np.array(vol), np.array(rims))


def predicted_centroids(xray: XrayProjection, volume_det: np.ndarray) -> np.ndarray:
    """(C, 2) px: where each cylinder's line-integral centroid falls, its volume samples ``volume_det`` (C, S, 3)
    given in the detector frame (mm); each sample weighs ``1 / z^2`` (z its depth from the source)."""
    C, S, _ = volume_det.shape
    P = transform_points(xray.T_src_from_det.matrix, volume_det.reshape(-1, 3))
    uv = project(xray.K, None, P).reshape(C, S, 2)
    w = (1.0 / P[:, 2] ** 2).reshape(C, S, 1)
    return (uv * w).sum(1) / w.sum(1)


def footprint_masks(xray: XrayProjection, rims_det: np.ndarray, pad_px: float, shape: tuple[int, int]) -> list:
    """Per cylinder, the dilated silhouette as a boolean (h, w) mask, or None where it leaves the image."""
    h, w = shape
    P = transform_points(xray.T_src_from_det.matrix, rims_det.reshape(-1, 3))
    uv = project(xray.K, None, P).reshape(rims_det.shape[0], -1, 2)
    out = []
    r = int(np.ceil(pad_px))
    kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1))
    for pts in uv:
        if pts[:, 0].min() - pad_px - RING_PX < 0 or pts[:, 1].min() - pad_px - RING_PX < 0 or \
                pts[:, 0].max() + pad_px + RING_PX > w - 1 or pts[:, 1].max() + pad_px + RING_PX > h - 1:
            out.append(None)
            continue
        m = np.zeros((h, w), np.uint8)
        hull = cv2.convexHull(np.round(pts * 16).astype(np.int32))
        cv2.fillConvexPoly(m, hull, 1, lineType=cv2.LINE_8, shift=4)
        out.append(cv2.dilate(m, kernel).astype(bool))
    return out


def measure_centroids(stored: np.ndarray, masks: list) -> tuple[np.ndarray, np.ndarray]:
    """((C, 2) px centroids, (C,) bool valid) of the cylinders' line integrals in ``stored`` (h, w), each over its
    footprint mask: a quadratic surface fitted to a ring around the footprint (other footprints excluded) is the
    background, and the centroid is the first moment of the background less the stored values. A footprint that touches
    another, leaves the image or holds no signal is not valid."""
    img = stored.astype(np.float64)
    C = len(masks)
    out, ok = np.full((C, 2), np.nan), np.zeros(C, bool)
    union = np.zeros(img.shape, np.uint8)
    for m in masks:
        if m is not None:
            union += m.astype(np.uint8)
    kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * RING_PX + 1, 2 * RING_PX + 1))
    for c, m in enumerate(masks):
        if m is None or (union[m] > 1).any():
            continue
        ring = cv2.dilate(m.astype(np.uint8), kernel).astype(bool) & (union == 0)
        rv, ru = np.nonzero(ring)
        if len(ru) < 30:
            continue
        # A quadratic surface: the foam cap's line integral curves, most near its silhouette.
        u0, v0 = ru.mean(), rv.mean()

        def basis(u, v):
            x, y = (u - u0) / 20.0, (v - v0) / 20.0
            return np.c_[np.ones(len(x)), x, y, x * x, x * y, y * y]

        A = basis(ru, rv)
        coef, *_ = np.linalg.lstsq(A, img[rv, ru], rcond=None)
        mv, mu = np.nonzero(m)
        e = basis(mu, mv) @ coef - img[mv, mu]
        noise = np.std(img[rv, ru] - A @ coef)
        total = e.sum()
        if not total > 5.0 * noise * np.sqrt(len(e)):
            continue
        out[c] = [(e * mu).sum() / total, (e * mv).sum() / total]
        ok[c] = True
    return out, ok


@dataclass
class ViewFlex:
    """One X-ray view's measured source offset (mm, detector axes) with its covariance (3, 3) mm², the angles
    (deg) and SID (mm) the C-arm reported, the cylinders used and the centroids' RMS residual (px)."""

    view: str
    rx: float
    ry: float
    rz: float
    sid: float
    offset_mm: np.ndarray
    cov_mm2: np.ndarray
    rms_px: float
    cylinders: int
    header_rms_px: float  # the same centroids' RMS against the header's geometry (offset 0)

    def record(self) -> dict:
        return {"view": self.view, "rx": round(self.rx, 4), "ry": round(self.ry, 4), "rz": round(self.rz, 4),
                "sid": round(self.sid, 3), "offset_mm": [round(float(v), 5) for v in self.offset_mm],
                "cov_mm2": [[float(f"{v:.5g}") for v in row] for row in self.cov_mm2],
                "rms_px": round(self.rms_px, 4), "header_rms_px": round(self.header_rms_px, 3),
                "cylinders": self.cylinders}


def fit_view(name: str, state: dict, xray: XrayProjection, stored: np.ndarray, samples_det: CylinderSamples,
             min_cylinders: int = 5, axial_prior_mm: float = AXIAL_PRIOR_MM) -> ViewFlex | str:
    """The source offset of one X-ray view, its cylinders' samples given in the detector frame (mm); a string
    saying why not where fewer than ``min_cylinders`` could be measured. The lateral part from the cylinders;
    the axial one is not measured: 0, the header's SID, with the 1-sigma ``axial_prior_mm``."""
    offset = np.zeros(3)
    obs = valid = None
    for pad in PASSES_PX:
        xr = replace(xray, source_offset_mm=tuple(offset))
        obs, valid = measure_centroids(stored, footprint_masks(xr, samples_det.rims, pad, stored.shape))
        if valid.sum() < min_cylinders:
            return f"{int(valid.sum())} cylinders measurable in the X-ray (at least {min_cylinders} needed)"
        sol = _solve(xray, samples_det.volume[valid], obs[valid], offset)
        offset = sol.x
    res = sol.fun.reshape(-1, 2)
    # One at a time, the worst cylinder out while it stands out: an end at the cap's silhouette, where the foam's
    # background bends too sharply for the ring's surface, is a pixel off where the others are a tenth.
    while valid.sum() > min_cylinders:
        r = np.linalg.norm(res, axis=1)
        worst = int(np.argmax(r))
        if r[worst] <= max(OUTLIER_PX, 3.0 * float(np.median(r))):
            break
        valid[np.flatnonzero(valid)[worst]] = False
        sol = _solve(xray, samples_det.volume[valid], obs[valid], sol.x)
        offset = sol.x
        res = sol.fun.reshape(-1, 2)
    n = int(valid.sum())
    s2 = max(float((sol.fun ** 2).sum()) / max(2 * n - 2, 1), 1e-6)
    # The axial part changes the magnification of a dome this size too little to measure (~1 mm per view): fitted
    # with a prior it came out a few tenths of a mm off on a rigid C-arm, so it stays the header's, 0, and only its
    # prior 1-sigma goes into the covariance, for the labels' error bars to carry.
    cov = np.zeros((3, 3))
    cov[:2, :2] = np.linalg.pinv(sol.jac.T @ sol.jac) * s2
    # The larger of that and a delete-one jackknife over the cylinders: an error in one cylinder's CT geometry
    # moves its centroid the same way in every pass, which the residuals alone take for noise (measured on the
    # simulator: truth within the fit's own 1-sigma in 39-50 % of views, 50-61 % with the jackknife).
    keep = np.flatnonzero(valid)
    theta = []
    for k in range(len(keep)):
        m = np.delete(keep, k)
        theta.append(_solve(xray, samples_det.volume[m], obs[m], sol.x).x[:2])
    theta = np.array(theta)
    jack = (len(theta) - 1) / len(theta) * (theta - theta.mean(0)).T @ (theta - theta.mean(0))
    if np.trace(jack) > np.trace(cov[:2, :2]):
        cov[:2, :2] = jack
    cov[2, 2] = axial_prior_mm ** 2
    header = predicted_centroids(xray, samples_det.volume[valid]) - obs[valid]
    return ViewFlex(name, float(state["rx"]), float(state["ry"]), float(state["rz"]), float(xray.sid_mm),
                    np.r_[sol.x[:2], 0.0], cov, float(np.sqrt(np.mean(np.sum(res ** 2, 1)))), n,
                    float(np.sqrt(np.mean(np.sum(header ** 2, 1)))))


def _solve(xray: XrayProjection, volume_det: np.ndarray, obs: np.ndarray, x0: np.ndarray):
    """The lateral offset by least squares, the axial part held at ``x0``'s."""
    def resid(x):
        return (predicted_centroids(replace(xray, source_offset_mm=(x[0], x[1], x0[2])), volume_det) - obs).ravel()

    sol = least_squares(resid, x0[:2], method="lm", x_scale=1.0, diff_step=1e-6)
    sol.x = np.r_[sol.x, x0[2]]
    return sol


def calibrate_views(cyl: Cylinders, T_iso_from_patient: np.ndarray, table_scan: np.ndarray, views,
                    carm: CarmModel, radius_mm: float, progress=None,
                    axial_prior_mm: float = AXIAL_PRIOR_MM) -> tuple[list[ViewFlex], list[dict]]:
    """(measured views, views left out with why) of a dome session.

    ``views``: (name, reported state dict, header :class:`XrayProjection`, stored pixels (h, w)) per X-ray frame.
    The dome goes into each view as ``calibrate dome`` carries it: the CT's cylinders at the scan, moved by the
    table since, seen from the detector through the C-arm model at the reported angles and SID. ``progress(done,
    total)`` after each view.
    """
    samples = cylinder_samples(cyl, T_iso_from_patient, radius_mm)
    done, left = [], []
    for n, (name, state, xray, stored) in enumerate(views):
        T = carm.T_det_from_iso(state).matrix.copy()
        T[:3, 3] += T[:3, :3] @ (np.array([state["tx"], state["ty"], state["tz"]], float) - table_scan)
        det = CylinderSamples(transform_points(T, samples.volume.reshape(-1, 3)).reshape(samples.volume.shape),
                              transform_points(T, samples.rims.reshape(-1, 3)).reshape(samples.rims.shape))
        fit = fit_view(name, state, xray, stored, det, axial_prior_mm=axial_prior_mm)
        if isinstance(fit, str):
            left.append({"view": name, "status": "left out", "why": fit})
        else:
            done.append(fit)
        if progress:
            progress(n + 1, len(views))
    return done, left


# ----------------------------------------------------------------------------------------------- the table

@dataclass(frozen=True)
class XrayTable:
    """``xray.yaml``'s table of source offsets over the C-arm's angles rx, ry (deg), interpolated linearly on the
    Delaunay triangulation of its nodes, the offsets and the square roots of their covariances alike. Views at the
    same angles, whatever their rz and SID, are one node: their lateral offsets averaged by inverse variance, their
    covariances not averaged down. Gravity bends the arm by how it is tilted, and rz turns about the vertical, so
    the table runs over rx and ry alone."""

    nodes: np.ndarray  # (N, 2) rx, ry deg
    offsets: np.ndarray  # (N, 3) mm
    covs: np.ndarray  # (N, 3, 3) mm²
    path: str = "xray.yaml"

    @classmethod
    def from_views(cls, views: list[dict], path: str = "xray.yaml", merge_deg: float = 1.0) -> "XrayTable":
        groups: list[list[dict]] = []
        for v in views:
            for g in groups:
                if abs(g[0]["rx"] - v["rx"]) <= merge_deg and abs(g[0]["ry"] - v["ry"]) <= merge_deg:
                    g.append(v)
                    break
            else:
                groups.append([v])
        nodes, offs, covs = [], [], []
        for g in groups:
            # The lateral offsets are averaged by inverse variance; their error is mostly the dome's geometry,
            # shared by every view, and the axial variance an assumption shared too: no number of views shrinks
            # either, so the node keeps its views' mean covariance.
            W = [np.linalg.inv(np.asarray(v["cov_mm2"], float)[:2, :2] + np.eye(2) * 1e-12) for v in g]
            C = np.mean([np.asarray(v["cov_mm2"], float) for v in g], axis=0)
            lateral = np.linalg.inv(sum(W)) @ sum(w @ np.asarray(v["offset_mm"], float)[:2] for w, v in zip(W, g))
            offs.append(np.r_[lateral, np.mean([float(v["offset_mm"][2]) for v in g])])
            covs.append(C)
            nodes.append([np.mean([v["rx"] for v in g]), np.mean([v["ry"] for v in g])])
        if len(nodes) < 3:
            raise ConfigError(path, "views", f"{len(nodes)} distinct C-arm poses; at least 3, spread over rx and ry, "
                              "are needed to interpolate (the bundled calib_xray plan has 49)")
        return cls(np.array(nodes), np.array(offs), np.array(covs), str(path))

    @cached_property
    def _triangulation(self) -> Delaunay:
        return Delaunay(self.nodes)

    @property
    def range_deg(self) -> dict:
        return {"rx": [float(self.nodes[:, 0].min()), float(self.nodes[:, 0].max())],
                "ry": [float(self.nodes[:, 1].min()), float(self.nodes[:, 1].max())]}

    def offset(self, rx: float, ry: float, tolerance_deg: float = 1.0) -> tuple[np.ndarray, np.ndarray] | None:
        """(offset (3,) mm, covariance (3, 3) mm²) at the angles (deg), or None outside the calibrated poses'
        hull by more than ``tolerance_deg`` (an extrapolated flex is a guess, not a measurement)."""
        tri = self._triangulation
        q = np.array([rx, ry], float)
        s = int(tri.find_simplex(q))
        if s < 0:
            # within the tolerance of the hull: the nearest point of the hull, where the table is defined
            best = None
            for simplex in tri.simplices:
                p = _closest_in_triangle(q, self.nodes[simplex])
                if best is None or np.linalg.norm(p - q) < np.linalg.norm(best - q):
                    best = p
            if np.linalg.norm(best - q) > tolerance_deg:
                return None
            q = best
            s = int(tri.find_simplex(q, tol=1e-9))
            if s < 0:
                return None
        T = tri.transform[s]
        b = T[:2] @ (q - T[2])
        w = np.r_[b, 1.0 - b.sum()]
        idx = tri.simplices[s]
        # The nodes' errors are taken as one error, not as independent ones that average down between them: the
        # axial part is one assumption for all, and the lateral part is mostly the dome's own geometry (its
        # cylinders as the CT found them), the same in every view. Measured on the simulator, independent errors
        # put the labels' lateral truth within 1 sigma in 30-60 % of frames.
        S = np.einsum("i,ijk->jk", w, np.array([_sqrtm(C) for C in self.covs[idx]]))
        return w @ self.offsets[idx], S @ S.T


def _sqrtm(C: np.ndarray) -> np.ndarray:
    """The symmetric square root of a covariance (3, 3)."""
    vals, vecs = np.linalg.eigh(C)
    return (vecs * np.sqrt(np.clip(vals, 0.0, None))) @ vecs.T


def _closest_in_triangle(p: np.ndarray, tri: np.ndarray) -> np.ndarray:
    """The point of the triangle ``tri`` (3, 2) nearest to ``p`` (2,)."""
    a, b, c = tri
    best, dist = None, np.inf
    for u, v in ((a, b), (b, c), (c, a)):
        d = v - u
        t = np.clip(np.dot(p - u, d) / max(np.dot(d, d), 1e-12), 0.0, 1.0)
        q = u + t * d
        if np.linalg.norm(q - p) < dist:
            best, dist = q, np.linalg.norm(q - p)
    return best


def load_xray_table(path: str | Path) -> XrayTable:
    """``xray.yaml`` as ``calibrate xray`` writes it; :class:`ConfigError` naming the field where it is not."""
    import yaml

    path = Path(path)
    try:
        data = yaml_load(path.read_text())
    except (OSError, UnicodeDecodeError, yaml.YAMLError) as exc:
        raise ConfigError(path, "<file>", f"not readable as YAML ({exc.__class__.__name__})") from None
    if not isinstance(data, dict) or not isinstance(data.get("views"), list):
        raise ConfigError(path, "views", "missing: not an xray.yaml written by calibrate xray")
    for i, v in enumerate(data["views"]):
        try:
            ok = (np.asarray(v["offset_mm"], float).shape == (3,) and np.asarray(v["cov_mm2"], float).shape == (3, 3)
                  and np.isfinite(float(v["rx"])) and np.isfinite(float(v["ry"])))
        except (KeyError, TypeError, ValueError):
            ok = False
        if not ok:
            raise ConfigError(path, f"views.{i}", "needs rx, ry (deg), offset_mm (3 values) and cov_mm2 (3x3)")
    return XrayTable.from_views(data["views"], str(path))
