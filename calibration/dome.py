"""The camera-to-detector transform from a CBCT and optical views of the calibration dome (``calibrate dome``).

The paper's method, correspondence-free:

1. segment the plastic cylinders in the CT volume (threshold half-way between foam and plastic, connected
   components, centroid and principal axis per cylinder), orient each axis away from the point nearest all axes
   (the sphere's centre: the outer end is the one that faces the camera), and place the outer end where the CT
   profile along the axis crosses half-way between plastic and air -- a half-maximum edge, so the length bias of a
   plain threshold (partial volume and blur make a thresholded cylinder ~0.5 mm long) does not enter; then the
   dome file's geometry is fitted to the voxels around the cylinders as one rigid body (:func:`fit_dome_ct`), which
   takes the ends' error from ~0.015 mm RMS to ~0.002 mm;
2. find the white cylinder ends in each optical view and undistort them with ``camera.yaml``;
3. match ends to cylinders without being told the order: P3P hypotheses over triples of detections and ordered
   triples of cylinders, each verified by how many visible cylinders project onto a detection (hypothesise and
   verify over all correspondences, never ICP from a guess); a second, different correspondence set that explains
   the view as well makes the view ambiguous, and it is dropped;
4. solve ``T_det_from_cam`` jointly over all views by Levenberg-Marquardt on the reprojection error, with the dome
   carried into each view through the C-arm's reported angles, SID and table position:
   ``p_cam = T_cam_from_det · T_det_from_src(SID) · T_src_from_iso(rx, ry, rz) · (p_iso_at_scan + Δtable)``.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass, field

import cv2
import numpy as np
from scipy import ndimage
from scipy.optimize import least_squares
from scipy.special import ndtr

from xray6d.calibration.camera import CameraModel
from xray6d.calibration.carm import CarmModel
from xray6d.calibration.ct import CtVolume
from xray6d.calibration.frames import invert_transform, make_transform, transform_from_rvec, transform_points
from xray6d.calibration.intrinsics import CalibrationError, disk_bias
from xray6d.calibration.rotations import matrix_to_rodrigues, rodrigues_to_matrix, rotation_angle_between
from xray6d.calibration.targets import DomeGeometry, DomeSpec


@dataclass(frozen=True)
class Cylinders:
    """Cylinders found in a CT volume: ``ends`` (N, 3) outer end centres and ``axes`` (N, 3) outward unit vectors in
    the patient frame (mm), ``lengths_mm`` (N,) half-maximum lengths."""

    ends: np.ndarray
    axes: np.ndarray
    lengths_mm: np.ndarray
    centroids: np.ndarray
    #: how :func:`fit_dome_ct` fitted the dome to the voxels (``voxels``, ``blur_mm``, ``rms_hu``, ``moved_mm``:
    #: the median distance its ends moved from the segmented ones); None for the segmented cylinders alone
    fit: dict | None = None


def _nearest_point_to_lines(points: np.ndarray, dirs: np.ndarray) -> np.ndarray:
    A = np.zeros((3, 3))
    b = np.zeros(3)
    for p, d in zip(points, dirs):
        P = np.eye(3) - np.outer(d, d)
        A += P
        b += P @ p
    return np.linalg.lstsq(A, b, rcond=None)[0]


def segment_cylinders(vol: CtVolume, dome: DomeSpec, min_cylinders: int = 4) -> Cylinders:
    """The dome's cylinders in ``vol``; raises :class:`CalibrationError` when fewer than ``min_cylinders``."""
    thr = 0.5 * (dome.foam_hu + dome.plastic_hu)
    mask = vol.hu > thr
    mask = ndimage.binary_opening(mask, iterations=1)
    labels, n = ndimage.label(mask)
    v3 = float(np.prod(vol.voxel_mm))
    expected = np.pi * (dome.cylinder_diameter_mm / 2) ** 2 * dome.cylinder_length_mm / v3
    sizes = ndimage.sum_labels(np.ones_like(labels), labels, np.arange(1, n + 1)) if n else np.zeros(0)
    good = [k + 1 for k in range(n) if 0.3 * expected <= sizes[k] <= 3.0 * expected]
    if len(good) < min_cylinders:
        big = int(np.sum(sizes > 3.0 * expected)) if n else 0
        raise CalibrationError(f"{vol.folder}: found {len(good)} cylinder-sized components above {thr:.0f} HU "
                               f"(expected ~{expected:.0f} voxels each; {big} larger blobs); at least {min_cylinders} "
                               f"are needed: is this a CT of {dome.name}?")
    objects = ndimage.find_objects(labels)
    cents, axes = [], []
    for k in good:
        # Partial-volume weights (the plastic fraction of each voxel) in a shell around the component give the
        # centroid and axis to a fraction of a voxel; the thresholded voxels alone are ~0.05 mm off.
        sl = tuple(slice(max(s.start - 2, 0), s.stop + 2) for s in objects[k - 1])
        region = ndimage.binary_dilation(labels[sl] == k, iterations=2)
        w = np.clip((vol.hu[sl] - dome.foam_hu) / (dome.plastic_hu - dome.foam_hu), 0, 1) * region
        idx = np.argwhere(w > 0)
        wt = w[w > 0]
        pts = vol.index_to_patient((idx + [s.start for s in sl])[:, ::-1])
        c = (pts * wt[:, None]).sum(0) / wt.sum()
        C = ((pts - c) * wt[:, None]).T @ (pts - c) / wt.sum()
        evals, evecs = np.linalg.eigh(C)
        cents.append(c)
        axes.append(evecs[:, -1])
    cents, axes = np.array(cents), np.array(axes)
    centre = _nearest_point_to_lines(cents, axes)
    axes *= np.sign(np.einsum("ij,ij->i", cents - centre, axes))[:, None]
    # The cylinders are set radially (DomeSpec): each axis passes through the sphere's centre. The direction from
    # that common centre, ~55 mm away, to a cylinder's centroid is ten times more exact than the PCA axis of 10 mm of
    # blurred, noisy plastic (0.02 deg against up to 0.3 deg measured at default CBCT noise), and the end is found
    # along it. A cylinder whose PCA axis disagrees by more than 3 deg is not radial, and keeps its own axis.
    radial = cents - centre
    radial /= np.linalg.norm(radial, axis=1, keepdims=True)
    agree = np.einsum("ij,ij->i", radial, axes) > np.cos(np.radians(3.0))
    axes[agree] = radial[agree]
    air = -1000.0
    ends, lengths = [], []
    Minv = np.linalg.inv(vol.T_patient_from_index)
    L = dome.cylinder_length_mm
    steps = np.arange(-L, L / 2 + 3.0, 0.02)
    for c, a in zip(cents, axes):
        # The outer end: half-way between plastic and air on the axis; the inner end: between plastic and foam.
        line = c + np.outer(steps, a)
        ijk = line @ Minv[:3, :3].T + Minv[:3, 3]
        prof = ndimage.map_coordinates(vol.hu, ijk[:, ::-1].T, order=1, mode="nearest")
        inside = np.median(prof[np.abs(steps) < L / 4])
        out_half = 0.5 * (inside + air)
        beyond = np.nonzero((steps > 0) & (prof < out_half))[0]
        if len(beyond) == 0:
            raise CalibrationError(f"{vol.folder}: a cylinder at {np.round(c, 1).tolist()} mm has no outer end "
                                   "inside the volume")
        k = beyond[0]
        s_out = steps[k - 1] + (prof[k - 1] - out_half) / (prof[k - 1] - prof[k]) * (steps[k] - steps[k - 1])
        in_half = 0.5 * (inside + dome.foam_hu)
        before = np.nonzero((steps < 0) & (prof < in_half))[0]
        s_in = steps[before[-1]] if len(before) else -L / 2
        ends.append(c + s_out * a)
        lengths.append(s_out - s_in)
    return Cylinders(np.array(ends), axes, np.array(lengths), cents)


#: The voxels :func:`fit_dome_ct` fits: those whose centre lies within this of a cylinder's surface (mm), at the
#: segmented pose; twice the CBCT's usual blur and more than a voxel, so that every edge's whole profile is in.
FIT_BAND_MM = 2.0
#: The fitted ends may move this far (median, mm) from the segmented ones before the fit is called a mismatch of
#: the dome file and the CT (another dome, or cylinders not where the file puts them).
FIT_MOVE_MM = 0.25


def _kabsch(A: np.ndarray, B: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(R (3, 3), t (3,)) of the least-squares rigid motion taking points ``A`` (n, 3) onto ``B`` (n, 3)."""
    ca, cb = A.mean(0), B.mean(0)
    U, _, Vt = np.linalg.svd((A - ca).T @ (B - cb))
    R = Vt.T @ np.diag([1.0, 1.0, np.linalg.det(Vt.T @ U.T)]) @ U.T
    return R, cb - R @ ca


def _dome_match(cyl: Cylinders, geo: DomeGeometry) -> np.ndarray:
    """Which of the dome file's cylinders (index into ``geo``) each segmented one is, from their axes alone: the
    rotation that takes two file axes onto two found ones at the same angle, the one that puts most axes on each
    other (within 2 deg). The layout's pair angles differ, so one pair fixes it."""
    A, G = cyl.axes, geo.axes
    i, j = 0, int(np.argmin(np.abs(A @ A[0])))  # the found pair nearest a right angle
    best, match = -1, None
    for a, b in itertools.permutations(range(len(G)), 2):
        if abs(G[a] @ G[b] - A[i] @ A[j]) > 0.02:
            continue
        R, _ = _kabsch(np.array([G[a], G[b], np.cross(G[a], G[b])]), np.array([A[i], A[j], np.cross(A[i], A[j])]))
        d = (G @ R.T) @ A.T
        m = np.argmax(d, axis=0)
        score = int(np.sum(d[m, np.arange(len(A))] > np.cos(np.radians(2.0))))
        if score > best:
            best, match = score, m
    if match is None or best < len(A) or len(set(match.tolist())) < len(A):
        raise CalibrationError(f"the {len(A)} cylinders found in the CT do not match the dome file's layout "
                               f"({best if best > 0 else 0} of them do): is the CT of this dome?")
    return match


def fit_dome_ct(vol: CtVolume, dome: DomeSpec, cyl: Cylinders) -> Cylinders:
    """The cylinders ``cyl`` (:func:`segment_cylinders`) refined by fitting the dome file's geometry, as one rigid
    body, to the CT's voxels around them; the same cylinders in the same order, their ends and axes the fitted
    pose's, ``lengths_mm`` and ``centroids`` the segmented ones, and :attr:`Cylinders.fit` its record.

    The model of the volume: the foam cap's and the plastic's fractions per voxel (partial volume: a linear ramp of
    the signed distance across one voxel), each blurred by a Gaussian whose width is fitted with the pose, and
    ``a + b F + c P`` of them (air, foam and plastic levels, solved for at every step), compared with the voxels
    within :data:`FIT_BAND_MM` of a cylinder's surface. Nothing of the scanner is assumed but a Gaussian blur.
    Why: a cylinder's end located on its own profile is off by its partial volume (where the edge falls between
    voxel centres) and by the noise of the few voxels it crosses, ~0.015 mm RMS at 0.5 mm voxels and 20 HU (0.010
    mm with no noise); the ten cylinders' ~48 000 voxels fitted together put them within a few micrometres
    (bench/RESULTS.md). Raises :class:`CalibrationError` where the found cylinders do not match the file's layout,
    or the fit moves them more than :data:`FIT_MOVE_MM`."""
    geo = DomeGeometry.from_spec(dome)
    match = _dome_match(cyl, geo)
    R0, t0 = _kabsch(geo.ends[match], cyl.ends)
    voxel = float(np.mean(vol.voxel_mm))
    shape = np.array(vol.hu.shape[::-1])  # (cols, rows, slices)
    # per cylinder, the box of voxels around it that the blur of its band reaches, and the band's voxels in it
    # (4 sigma of a blur up to 0.5 mm beyond the band: a wider one, fitted, meets the box's edge a little sooner)
    reach = FIT_BAND_MM + 4 * 0.5 + geo.radius_mm + voxel
    boxes = []
    for k, m in enumerate(match):
        mid = cyl.ends[k] - 0.5 * geo.length_mm * cyl.axes[k]
        span = 0.5 * geo.length_mm + reach
        lo = np.clip(np.floor(vol.patient_to_index(mid - span)[0]).astype(int), 0, shape - 1)
        hi = np.clip(np.ceil(vol.patient_to_index(mid + span)[0]).astype(int), 0, shape - 1)
        lo, hi = np.minimum(lo, hi), np.maximum(lo, hi)
        ijk = np.stack(np.meshgrid(*(np.arange(a, b + 1) for a, b in zip(lo, hi)), indexing="ij"), -1)
        P = vol.index_to_patient(ijk.reshape(-1, 3))
        _, plastic = geo.signed_distances((P - t0) @ R0, np.full(len(P), m))
        band = (np.abs(plastic) < FIT_BAND_MM).reshape(ijk.shape[:3])
        boxes.append((m, P, ijk.shape[:3], band, vol.hu[lo[2]:hi[2] + 1, lo[1]:hi[1] + 1, lo[0]:hi[0] + 1]
                      .transpose(2, 1, 0)[band].astype(np.float64)))
    obs = np.concatenate([b[4] for b in boxes])

    def pose(x):
        return rodrigues_to_matrix(x[:3]) @ R0, t0 + x[3:6]

    def design(x):
        R, t = pose(x)
        s = np.exp(x[6]) / np.abs(np.asarray(vol.voxel_mm, dtype=np.float64))  # the blur in voxels, per axis
        cols = []
        for m, P, box_shape, band, _ in boxes:
            foam, plastic = geo.signed_distances((P - t) @ R, np.full(len(P), m))
            F = np.clip(0.5 - foam / voxel, 0.0, 1.0).reshape(box_shape)
            Pl = np.clip(0.5 - plastic / voxel, 0.0, 1.0).reshape(box_shape)
            cols.append(np.stack([ndimage.gaussian_filter(F, s, mode="nearest")[band],
                                  ndimage.gaussian_filter(Pl, s, mode="nearest")[band]], axis=1))
        c = np.concatenate(cols)
        return np.c_[np.ones(len(c)), c]

    def resid(x):
        B = design(x)
        return B @ np.linalg.lstsq(B, obs, rcond=None)[0] - obs

    x0 = np.r_[np.zeros(6), np.log(voxel)]
    sol = least_squares(resid, x0, method="lm", x_scale=np.r_[1e-3, 1e-3, 1e-3, 0.01, 0.01, 0.01, 0.1])
    R, t = pose(sol.x)
    ends = geo.ends[match] @ R.T + t
    moved = float(np.median(np.linalg.norm(ends - cyl.ends, axis=1)))
    if moved > FIT_MOVE_MM:
        raise CalibrationError(f"{vol.folder}: the dome file's geometry fitted to the CT moves the cylinders' ends by "
                               f"{moved:.2f} mm (median) from where the CT shows them (at most {FIT_MOVE_MM} mm): "
                               "is the CT of this dome, and its file's layout the one built?")
    fit = {"voxels": int(len(obs)), "blur_mm": round(float(np.exp(sol.x[6])), 4),
           "rms_hu": round(float(np.sqrt(np.mean(sol.fun ** 2))), 2), "moved_mm": round(moved, 4)}
    return Cylinders(ends, geo.axes[match] @ R.T, cyl.lengths_mm, cyl.centroids, fit)


@dataclass
class ViewMatch:
    """One optical view's correspondences: ``model`` indices into the cylinders, ``obs`` (n, 2) undistorted
    normalised coordinates; ``status`` ``used``, ``ambiguous``, ``too_few``; ``T_cam_from_iso`` (4, 4) per view."""

    name: str
    status: str
    detections: int
    model: np.ndarray = field(default_factory=lambda: np.zeros(0, int))
    obs: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    T_cam_from_iso: np.ndarray | None = None
    rms_px: float | None = None
    detection_index: np.ndarray = field(default_factory=lambda: np.zeros(0, int))  # rows of the input detections


def _visible(P_cam: np.ndarray, n_cam: np.ndarray, min_cos: float = 0.2) -> np.ndarray:
    view = -P_cam / np.linalg.norm(P_cam, axis=1, keepdims=True)
    return (P_cam[:, 2] > 1.0) & (np.einsum("ij,ij->i", view, n_cam) > min_cos)


def _score(R, t, X, N, obs, tol):
    P = X @ R.T + t
    vis = _visible(P, N @ R.T)
    if vis.sum() < 3:
        return 0, None
    uv = P[:, :2] / P[:, 2:3]
    d = np.linalg.norm(uv[:, None, :] - obs[None], axis=2)
    d[~vis] = np.inf
    # mutual nearest neighbours within tol
    m_obs = np.argmin(d, axis=1)
    m_mod = np.argmin(d, axis=0)
    pairs = [(i, j) for i, j in enumerate(m_obs) if np.isfinite(d[i, j]) and d[i, j] < tol and m_mod[j] == i]
    return len(pairs), pairs


def match_view(name: str, obs: np.ndarray, X_iso: np.ndarray, N_iso: np.ndarray, f_px: float, *,
               tol_px: float = 3.0, min_matches: int = 5, max_triples: int = 12, max_rms_px: float = 1.0,
               seed: int = 0) -> ViewMatch:
    """Correspondences between detected ends ``obs`` (M, 2, normalised) and cylinder ends ``X_iso`` (N, 3) with
    outward normals ``N_iso`` (N, 3), by P3P hypothesise-and-verify over all ordered cylinder triples."""
    M = len(obs)
    if M < max(min_matches, 3):
        return ViewMatch(name, "too_few", M)
    tol = tol_px / f_px
    rng = np.random.default_rng(seed)
    triples = list(itertools.combinations(range(M), 3))
    # Spread-out detection triples first: a wide triangle constrains P3P best.
    def _area(a, b, c):
        (x1, y1), (x2, y2) = obs[b] - obs[a], obs[c] - obs[a]
        return abs(x1 * y2 - x2 * y1)

    area = [_area(*t) for t in triples]
    order = np.argsort(area)[::-1]
    order = np.r_[order[:max_triples // 2], rng.permutation(order[max_triples // 2:])[:max_triples // 2]]
    best: list[tuple[int, tuple]] = []
    K = np.eye(3)
    for ti in order:
        tri = triples[ti]
        img = obs[list(tri)].astype(np.float64)
        found = {}
        for mt in itertools.permutations(range(len(X_iso)), 3):
            n_sol, rvecs, tvecs = cv2.solveP3P(X_iso[list(mt)], img, K, None, flags=cv2.SOLVEPNP_P3P)
            for k in range(n_sol):
                R = rodrigues_to_matrix(rvecs[k])
                score, pairs = _score(R, tvecs[k].reshape(3), X_iso, N_iso, obs, tol)
                if score >= 3:
                    key = tuple(sorted(pairs))
                    found[key] = max(found.get(key, 0), score)
        ranked = sorted(found.items(), key=lambda kv: -kv[1])
        if ranked and ranked[0][1] >= max(min_matches, int(0.7 * M)):
            best = ranked
            break
        if ranked and (not best or ranked[0][1] > best[0][1]):
            best = ranked
    if not best or best[0][1] < min_matches:
        return ViewMatch(name, "too_few", M)
    top = best[0]
    rivals = [r for r in best[1:] if r[1] >= top[1] and set(r[0]) != set(top[0])]
    if rivals:
        return ViewMatch(name, "ambiguous", M)
    pairs = np.array(top[0])
    mi, oi = pairs[:, 0], pairs[:, 1]
    ok, rvec, tvec = cv2.solvePnP(X_iso[mi], obs[oi], K, None, flags=cv2.SOLVEPNP_SQPNP)
    rvec, tvec = cv2.solvePnPRefineLM(X_iso[mi], obs[oi], K, None, rvec, tvec)
    R = rodrigues_to_matrix(rvec)
    # Re-match with the refined pose: a cylinder missed by the hypothesis may now fall on its detection.
    _, pairs = _score(R, tvec.reshape(3), X_iso, N_iso, obs, tol)
    pairs = np.array(pairs)
    if len(pairs) < min_matches:
        return ViewMatch(name, "too_few", M)
    mi, oi = pairs[:, 0], pairs[:, 1]
    rvec, tvec = cv2.solvePnPRefineLM(X_iso[mi], obs[oi], K, None, rvec, tvec)
    T = transform_from_rvec(rvec, tvec)
    P = transform_points(T, X_iso[mi])
    rms = float(np.sqrt(np.mean(np.sum((P[:, :2] / P[:, 2:] - obs[oi]) ** 2, 1)))) * f_px
    if rms > max_rms_px:
        return ViewMatch(name, "inconsistent", M, rms_px=rms)
    return ViewMatch(name, "used", M, mi, obs[oi], T, rms, oi)


@dataclass
class DomeCalibration:
    T_det_from_cam: np.ndarray
    rms_px: float
    residual_mm: float
    std_mm: tuple[float, float, float]
    std_deg: tuple[float, float, float]
    views: list[ViewMatch]
    per_view: list[dict]
    cylinders: int
    #: (6, 6) covariance of (rotation vector rad, translation mm) of ``T_det_from_cam``, parametrised as
    #: ``make_transform(rodrigues_to_matrix(r), t)`` (:func:`dome_covariance`)
    cov: np.ndarray | None = None
    #: (6, 4 + n) derivative of that (r, t) by the camera's fx, fy, cx, cy and its n coefficients
    d_intrinsics: np.ndarray | None = None


def _fit(P_det: np.ndarray, obs: np.ndarray, x0: np.ndarray, f_px: float):
    """(x, residuals px (2n,), Jacobian): ``T_det_from_cam`` = (rotation vector, translation) by Levenberg-Marquardt
    on the reprojection of the cylinder ends ``P_det`` (n, 3) onto ``obs`` (n, 2) normalised coordinates."""
    def resid(x):
        T = invert_transform(make_transform(rodrigues_to_matrix(x[:3]), x[3:]))
        P = P_det @ T[:3, :3].T + T[:3, 3]
        return ((P[:, :2] / P[:, 2:3] - obs) * f_px).ravel()

    sol = least_squares(resid, x0, method="lm", x_scale="jac", xtol=1e-15, ftol=1e-15, gtol=1e-15)
    return sol.x, sol.fun, sol.jac


def _joint_inputs(views: list[ViewMatch], X_views: list[np.ndarray], T_det_from_iso_views: list[np.ndarray]):
    """(ends in det (n, 3), observations (n, 2), view index (n,), cylinder index (n,), start x (6,))."""
    P_det = np.vstack([transform_points(Td, X[v.model]) for v, X, Td in zip(views, X_views, T_det_from_iso_views)])
    obs = np.vstack([v.obs for v in views])
    view_of = np.concatenate([np.full(len(v.model), i) for i, v in enumerate(views)])
    cyl_of = np.concatenate([v.model for v in views])
    # Start from the chordal mean of the per-view solutions.
    Xs = [Td @ invert_transform(v.T_cam_from_iso) for v, Td in zip(views, T_det_from_iso_views)]
    U, _, Vt = np.linalg.svd(sum(X[:3, :3] for X in Xs))
    R0 = U @ np.diag([1, 1, np.linalg.det(U @ Vt)]) @ Vt
    x0 = np.r_[matrix_to_rodrigues(R0), np.mean([X[:3, 3] for X in Xs], axis=0)]
    return P_det, obs, view_of, cyl_of, x0


def solve_joint(views: list[ViewMatch], X_views: list[np.ndarray], T_det_from_iso_views: list[np.ndarray],
                f_px: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Least-squares ``T_det_from_cam`` over all matched views. ``X_views``: each view's cylinder ends in iso (N, 3).
    Returns (T (4, 4), residuals px, covariance (6, 6) of (rotation vector rad, translation mm)) -- the fit's own
    covariance, which knows only the pixels' noise (:func:`dome_covariance` adds the rest)."""
    P_det, obs, _, _, x0 = _joint_inputs(views, X_views, T_det_from_iso_views)
    x, r, jac = _fit(P_det, obs, x0, f_px)
    dof = max(len(r) - 6, 1)
    s2 = float(r @ r) / dof
    cov = np.linalg.pinv(jac.T @ jac) * s2
    return make_transform(rodrigues_to_matrix(x[:3]), x[3:]), r.reshape(-1, 2), cov


#: Central-difference steps for fx, fy, cx, cy (px) and each coefficient, in OpenCV's order (k1 k2 p1 p2 k3 k4 k5 k6
#: s1 s2 s3 s4 tau_x tau_y; a fisheye's k1-k4 take the first four).
_INTRINSIC_STEPS = np.array([0.05, 0.05, 0.05, 0.05, 1e-4, 1e-4, 1e-5, 1e-5, 1e-4, 1e-4, 1e-4, 1e-4,
                             1e-5, 1e-5, 1e-5, 1e-5, 1e-5, 1e-5])


def dome_covariance(views: list[ViewMatch], X_views: list[np.ndarray], T_det_from_iso_views: list[np.ndarray],
                    camera: CameraModel, T_det_from_cam: np.ndarray, fit_cov: np.ndarray):
    """(covariance (6, 6), d x / d intrinsics (6, 4 + n)) of the joint solution x = (rotation vector rad,
    translation mm) of ``T_det_from_cam``.

    The fit's covariance treats every end's pixel as independent noise. The dome's real errors are shared: each
    cylinder end's CT position is off by the same amount in every view, and each view's C-arm angles put all of its
    ends off together. A delete-one jackknife over the views and one over the cylinders measure those two from the
    data; the covariance is the largest of the fit's and the two jackknifes' (as matrices: the sum of the
    jackknifes, which both contain the pixel noise too, or the fit's where that is larger).

    The derivative by the camera's intrinsics (fx, fy, cx, cy and its coefficients) lets a label carry the camera's
    error through the board pose and the dome at once: the dome, solved through the same camera, absorbs much of a
    focal-length error that the board pose alone would show.
    """
    f = 0.5 * (camera.K[0, 0] + camera.K[1, 1])
    P_det, obs, view_of, cyl_of, _ = _joint_inputs(views, X_views, T_det_from_iso_views)
    x = np.r_[matrix_to_rodrigues(T_det_from_cam[:3, :3]), T_det_from_cam[:3, 3]]

    def jackknife(groups: np.ndarray) -> np.ndarray:
        ids = np.unique(groups)
        if len(ids) < 4:
            return np.zeros((6, 6))
        xs = []
        for g in ids:
            keep = groups != g
            if keep.sum() < 6:
                continue
            xs.append(_fit(P_det[keep], obs[keep], x, f)[0])
        xs = np.array(xs)
        d = xs - xs.mean(0)
        return d.T @ d * (len(xs) - 1) / len(xs)

    cov = jackknife(view_of) + jackknife(cyl_of)
    if np.trace(fit_cov[3:, 3:]) > np.trace(cov[3:, 3:]):
        cov = fit_cov
    # The observations as pixels, so that other intrinsics can undistort them again.
    pix = camera.project(np.c_[obs, np.ones(len(obs))])
    K0, d0 = camera.K, camera.dist_full
    D = np.zeros((6, camera.n_intrinsics))
    for k, h in enumerate(_INTRINSIC_STEPS[:camera.n_intrinsics]):
        xs = []
        for sgn in (1, -1):
            K, dist = K0.copy(), d0.copy()
            if k < 4:
                K[(0, 1, 0, 1)[k], (0, 1, 2, 2)[k]] += sgn * h
            else:
                dist[k - 4] += sgn * h
            cam = CameraModel(K, dist, camera.image_size, camera.lens)
            xs.append(_fit(P_det, cam.undistort_points(pix), x, f)[0])
        D[:, k] = (xs[0] - xs[1]) / (2 * h)
    return cov, D


def calibrate_dome(cyl_patient: Cylinders, T_iso_from_patient: np.ndarray, table_scan: np.ndarray,
                   view_inputs: list[tuple[str, np.ndarray, dict]], camera: CameraModel, carm: CarmModel, *,
                   min_views: int = 3, gate_residual_mm: float = 0.3, gate_rms_px: float = 0.6,
                   consensus_mm: float = 3.0, consensus_deg: float = 0.5, end_radius_mm: float | None = None,
                   sphere_radius_mm: float | None = None) -> DomeCalibration:
    """``view_inputs``: (name, detected ends (M, 2) distorted px, reported state dict) per optical view.

    ``end_radius_mm``: the cylinders' radius, to correct each detected end for the offset between the centroid of
    its image and the image of its apex (the point the CT finds), which is ~0.1 px and would otherwise be the
    largest error in the result; ``sphere_radius_mm``: the dome's, for the sag of the end's rim behind its apex.

    Refuses (:class:`CalibrationError`) with fewer than ``min_views`` matched views, or a joint result whose
    ray residual exceeds ``gate_residual_mm`` (RMS) or reprojection RMS exceeds ``gate_rms_px``.
    """
    X_scan = transform_points(T_iso_from_patient, cyl_patient.ends)
    N_iso = cyl_patient.axes @ T_iso_from_patient[:3, :3].T
    f = 0.5 * (camera.K[0, 0] + camera.K[1, 1])
    matches, X_views, Tds = [], [], []
    for name, uv, state in view_inputs:
        X_iso = X_scan + (np.array([state["tx"], state["ty"], state["tz"]]) - table_scan)
        obs = camera.undistort_points(uv) if len(uv) else np.zeros((0, 2))
        m = match_view(name, obs, X_iso, N_iso, f)
        matches.append(m)
        if m.status == "used":
            X_views.append(X_iso)
            Tds.append(carm.T_det_from_iso(state).matrix)
    # Consensus: a wrong match can still fit its own view; it cannot agree with the others on T_det_from_cam.
    Xs = [Td @ invert_transform(m.T_cam_from_iso) for m, Td in zip([m for m in matches if m.status == "used"], Tds)]
    if Xs:
        def agree(a, b):
            ang = np.degrees(rotation_angle_between(a[:3, :3], b[:3, :3]))
            return np.linalg.norm(a[:3, 3] - b[:3, 3]) < consensus_mm and ang < consensus_deg
        support = [sum(agree(a, b) for b in Xs) for a in Xs]
        medoid = Xs[int(np.argmax(support))]
        keep = [agree(X, medoid) for X in Xs]
        used_idx = [i for i, m in enumerate(matches) if m.status == "used"]
        for j, i in enumerate(used_idx):
            if not keep[j]:
                matches[i].status = "inconsistent"
        X_views = [X for X, k in zip(X_views, keep) if k]
        Tds = [T for T, k in zip(Tds, keep) if k]
    used = [m for m in matches if m.status == "used"]
    if len(used) < min_views:
        summary = ", ".join(f"{m.name}: {m.status} ({m.detections} ends seen)" for m in matches[:8])
        raise CalibrationError(f"only {len(used)} of {len(matches)} views could be matched to the "
                               f"{len(X_scan)} cylinders ({summary}); at least {min_views} are needed")
    T, res, cov = solve_joint(used, X_views, Tds, f)
    if end_radius_mm:
        raw = {name: np.asarray(uv, np.float64) for name, uv, _ in view_inputs}
        sag = 0.0 if not sphere_radius_mm else sphere_radius_mm - np.sqrt(sphere_radius_mm ** 2 - end_radius_mm ** 2)
        for _ in range(2):  # the bias depends on the pose, which the corrected ends move a little
            T_cam_from_det = invert_transform(T)
            for m, X, Td in zip(used, X_views, Tds):
                Tci = T_cam_from_det @ Td
                apex, axes = X[m.model], N_iso[m.model]
                bias = disk_bias(apex - sag * axes, axes, end_radius_mm, matrix_to_rodrigues(Tci[:3, :3]), Tci[:3, 3],
                                 camera.K, camera.dist, apex=apex, lens=camera.lens)
                m.obs = camera.undistort_points(raw[m.name][m.detection_index] - bias)
            T, res, cov = solve_joint(used, X_views, Tds, f)
    rms = float(np.sqrt(np.mean(np.sum(res ** 2, 1))))
    T_cam_from_det = invert_transform(T)
    per_view, ray_res = [], []
    k = 0
    for m, X, Td in zip(used, X_views, Tds):
        n = len(m.model)
        P = transform_points(T_cam_from_det @ Td, X[m.model])
        rays = np.c_[m.obs, np.ones(n)]
        rays /= np.linalg.norm(rays, axis=1, keepdims=True)
        d = np.linalg.norm(P - np.einsum("ij,ij->i", P, rays)[:, None] * rays, axis=1)
        ray_res.append(d)
        Xv = Td @ invert_transform(m.T_cam_from_iso)
        ang = float(np.degrees(rotation_angle_between(Xv[:3, :3], T[:3, :3])))
        per_view.append({"view": m.name, "matched": int(n), "detections": int(m.detections),
                         "rms_px": round(float(np.sqrt(np.mean(np.sum(res[k:k + n] ** 2, 1)))), 4),
                         "alone_dt_mm": round(float(np.linalg.norm(Xv[:3, 3] - T[:3, 3])), 4),
                         "alone_drot_deg": round(ang, 5)})
        k += n
    residual_mm = float(np.sqrt(np.mean(np.concatenate(ray_res) ** 2)))
    if residual_mm > gate_residual_mm or rms > gate_rms_px:
        raise CalibrationError(f"joint residual {residual_mm:.3f} mm RMS ({rms:.3f} px) exceeds the gate "
                               f"({gate_residual_mm} mm, {gate_rms_px} px): check camera.yaml, the dome file and "
                               "that the table did not move between the CBCT and the views")
    cov, d_intr = dome_covariance(used, X_views, Tds, camera, T, cov)
    sd = np.sqrt(np.diag(cov))
    return DomeCalibration(T, rms, residual_mm, tuple(map(float, sd[3:])), tuple(map(float, np.degrees(sd[:3]))),
                           matches, per_view, len(X_scan), cov, d_intr)
