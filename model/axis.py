"""The pose of an instrument with a continuous symmetry axis (a bone screw) from points its X-ray determines.

A screw turned about its own axis looks the same, so its pose for ADD-S is the axis: five numbers. Points fixed on
the body exist only on the axis (its two ends), and ends alone cannot give the depth: a tilt towards the ray
shortens the projection as a greater distance does. What fixes the depth is a width, the one length of a body of
revolution that no tilt changes: the head's widest section seen across the ray is ``2 r f / z`` wide. For the 34 mm
screw 0.1 d of depth is 0.5 % of its distance from the source, 0.2-0.8 px of the head's width in a point-stage
window, which the point network's sub-pixel peaks resolve (the cube's balls: 0.06 px median).

So the point stage (:mod:`xray6d.model.points`) finds six points per screw, in four maps (:data:`KINDS`):

- the head's end and the tip on the axis (one map each: they look different);
- the two silhouette points of the head's widest section, ``C +- r e`` with ``e`` the unit vector across both the
  axis and the ray to the section's centre ``C`` (one map, the pair unordered: which is "+" is the turn about the
  axis, which no view shows);
- the same pair across the threaded shaft near the tip (one map).

These are defined by the view as well as the body, yet the truth gives them exactly (:meth:`AxisProfile.view_points`),
and they are what the image shows: the contour of a surface of revolution at a section where its radius is
greatest lies across the ray there.

The pose follows by geometry (:func:`solve_axis`): the head's width gives the depth of its section, the tip's ray
crosses the sphere of the axis' length around it twice, and those two roots are the X-ray's depth mirror (the tip
nearer the source than the head, or farther). Each root is fitted to all six points by least squares, and the
shaft's width, whose scale differs between them by the axis' depth extent over the distance (~4 %), chooses. Where
the image's edge cuts the head off, the shaft's width gives the depth instead. The turn about the axis is the first
stage's, which ADD-S does not see.

Units: ``obj`` mm, the source frame ``src`` (source at the origin), ``K`` (3, 3) pixels of the image the points are in.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from xray6d.calibration.rotations import rodrigues_to_matrix
from xray6d.calibration.xray import project

#: the points per instrument and the map each is found in: head end, tip, the head's pair, the shaft's pair
KINDS = (0, 1, 2, 2, 3, 3)
POINTS = len(KINDS)
MAPS = 4
#: the stations along the axis, as shares of its length from the tip: the shaft's pair's section is where the thread
#: is whole, away from the tip's cone and the head
SHAFT_AT = 0.2
#: the band of the axis' length at each end whose widest vertex tells the head from the tip
END_BAND = 0.15
#: a rim point's residual along the axis' image counts this much: the edge it lies on is straight there, so the
#: network places it along the edge far less well than across it
ALONG_WEIGHT = 0.2
#: the fit's finite-difference step, relative: least_squares' own for "2-point" (the square root of float64's eps)
STEP = float(np.sqrt(np.finfo(np.float64).eps))


@dataclass(frozen=True)
class AxisProfile:
    """An instrument of revolution along ``axis`` (3,) unit in ``obj`` through its origin, pointing to the head:
    the axis' stations (mm along it) of the head's end ``head_s``, the tip ``tip_s``, the head's widest section
    ``rim_s`` (radius ``rim_r``) and the shaft's section ``shaft_s`` (radius ``shaft_r``)."""

    axis: tuple[float, float, float]
    head_s: float
    tip_s: float
    rim_s: float
    rim_r: float
    shaft_s: float
    shaft_r: float

    @classmethod
    def of(cls, points_mm: np.ndarray, axis) -> "AxisProfile | None":
        """From the mesh's vertices (N, 3) in ``obj`` and the symmetry axis; None where the body is not longer
        than it is wide (a disc's axis is not what its X-ray shows)."""
        a = np.asarray(axis, dtype=np.float64)
        a = a / np.linalg.norm(a)
        p = np.asarray(points_mm, dtype=np.float64)
        s = p @ a
        r = np.linalg.norm(p - s[:, None] * a, axis=1)
        lo, hi = float(s.min()), float(s.max())
        length = hi - lo
        if length <= 2 * float(r.max()):
            return None
        if r[s >= hi - END_BAND * length].max() < r[s <= lo + END_BAND * length].max():
            a, s, lo, hi = -a, -s, -hi, -lo
        head = s >= (lo + hi) / 2
        rim_r = float(r[head].max())
        rim_s = float(np.mean(s[head & (r >= 0.995 * rim_r)]))
        band = (s >= lo + (SHAFT_AT - 0.1) * length) & (s <= lo + (SHAFT_AT + 0.1) * length)
        shaft_r = float(r[band].max()) if band.any() else float(r[~head].max())
        return cls(tuple(float(x) for x in a), hi, lo, rim_s, rim_r, lo + SHAFT_AT * length, shaft_r)

    def record(self) -> dict:
        return {"axis": list(self.axis), "head_s": self.head_s, "tip_s": self.tip_s, "rim_s": self.rim_s,
                "rim_r": self.rim_r, "shaft_s": self.shaft_s, "shaft_r": self.shaft_r}

    @classmethod
    def from_record(cls, d: dict) -> "AxisProfile":
        return cls(tuple(float(x) for x in d["axis"]), *(float(d[k]) for k in
                                                          ("head_s", "tip_s", "rim_s", "rim_r", "shaft_s", "shaft_r")))

    def points_on(self, centre: np.ndarray, direction: np.ndarray) -> np.ndarray:
        """(6, 3) in ``src``: the points of :data:`KINDS` for the axis through the head's widest section's centre
        ``centre`` (3,) along unit ``direction`` (3,) (towards the head); (B, 6, 3) for B axes, (B, 3) each."""
        c = np.asarray(centre, dtype=np.float64)
        v = np.asarray(direction, dtype=np.float64)
        one = c.ndim == 1
        c, v = np.atleast_2d(c), np.atleast_2d(v)

        def at(station):
            return c + (station - self.rim_s) * v

        out = [at(self.head_s), at(self.tip_s)]
        for station, radius in ((self.rim_s, self.rim_r), (self.shaft_s, self.shaft_r)):
            q = at(station)
            e = _cross(v, q)
            n = _norm(e)
            # along the view (rare) across's fallback, row by row; else its plain normal, for all rows at once
            e = np.stack([across(vi, qi) for vi, qi in zip(v, q)]) \
                if np.any(n < 1e-9 * np.maximum(_norm(q), 1.0)) else e / n
            out += [q + radius * e, q - radius * e]
        pts = np.stack(out, axis=1)
        return pts[0] if one else pts

    def centre_of(self, T_src_from_obj: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The head's widest section's centre (3,) in ``src`` and the axis' direction (3,) for the pose (4, 4)."""
        R = T_src_from_obj[:3, :3]
        return R @ (self.rim_s * np.asarray(self.axis)) + T_src_from_obj[:3, 3], R @ np.asarray(self.axis)

    def pose(self, centre: np.ndarray, direction: np.ndarray, R_turn: np.ndarray) -> np.ndarray:
        """The pose (4, 4) whose axis runs through ``centre`` (3,) along unit ``direction`` (3,), turned about it as
        ``R_turn`` (3, 3) is (the least rotation from ``R_turn``'s axis onto ``direction``)."""
        T = np.eye(4)
        T[:3, :3] = _turn_onto(R_turn, np.asarray(self.axis), direction)
        T[:3, 3] = centre - T[:3, :3] @ (self.rim_s * np.asarray(self.axis))
        return T

    def pose_points(self, T_src_from_obj: np.ndarray) -> np.ndarray:
        """(6, 3) in ``src`` for the pose (4, 4)."""
        return self.points_on(*self.centre_of(T_src_from_obj))

    def view_points(self, K: np.ndarray, T_src_from_obj: np.ndarray) -> np.ndarray:
        """(6, 2) pixels: where the points of :data:`KINDS` project for the pose, the point stage's targets."""
        return project(K, None, self.pose_points(T_src_from_obj))


def across(v: np.ndarray, q: np.ndarray) -> np.ndarray:
    """The unit vector across the axis direction ``v`` and the ray to ``q`` (both (3,)); along the view the
    section's contour is undefined, and any vector across ``v`` serves."""
    e = _cross(v, q)
    n = np.linalg.norm(e)
    if n < 1e-9 * max(np.linalg.norm(q), 1.0):
        e = np.cross(v, [1.0, 0.0, 0.0] if abs(v[0]) < 0.9 else [0.0, 1.0, 0.0])
        n = np.linalg.norm(e)
    return e / n


_PROFILES: dict = {}


def axis_profile(obj) -> AxisProfile | None:
    """The :class:`AxisProfile` of a class (:class:`xray6d.calibration.instrument.ObjectModel`) with a continuous
    symmetry, no fiducials and its mesh's points; None for any other."""
    axis = obj.symmetry_axis
    if axis is None or obj.fiducials is not None or obj.points_mm is None or not len(obj.points_mm):
        return None
    key = (obj.name, len(obj.points_mm), float(np.sum(obj.points_mm)), tuple(axis))
    if key not in _PROFILES:
        _PROFILES[key] = AxisProfile.of(obj.points_mm, axis)
    return _PROFILES[key]


@dataclass(frozen=True)
class AxisFit:
    """What :func:`solve_axis` found: the pose (4, 4), the RMS of the points' residuals (px), the
    points used, which depth root won (0: the tip nearer the source than the head, 1: farther) and the other
    root's RMS (px), the margin of that choice, with its pose (4, 4; None where its fit failed); ``agreeing``: the
    windows' fits it was brought to one from (:func:`consensus`), 1 for one window's."""

    T_src_from_obj: np.ndarray
    residual_px: float
    matched: int
    root: int
    other_px: float
    T_other: np.ndarray | None = None
    agreeing: int = 1
    #: whose width gave the depth: 2 the head's section, 3 the shaft's (the head cut by the image's edge)
    section: int = 2


def _unit(x: np.ndarray) -> np.ndarray:
    return x / np.linalg.norm(x)


def _basis(v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    b1 = across(v, np.array([0.0, 0.0, 1.0]) if abs(v[2]) < 0.99 else np.array([1.0, 0.0, 0.0]))
    return b1, _cross(v, b1)


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise cross product of (B, 3) arrays (either may be (3,)): np.cross' axis handling costs more than the
    product for the few rows of :meth:`AxisProfile.points_on`."""
    a, b = np.broadcast_arrays(a, b)
    return np.stack([a[..., 1] * b[..., 2] - a[..., 2] * b[..., 1], a[..., 2] * b[..., 0] - a[..., 0] * b[..., 2],
                     a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]], axis=-1)


def _norm(x: np.ndarray) -> np.ndarray:
    """Row norms (B, 1) of (B, k)."""
    return np.sqrt(np.sum(x * x, axis=1, keepdims=True))


def _residuals(prof: AxisProfile, K: np.ndarray, obs: np.ndarray, centres: np.ndarray, directions: np.ndarray
               ) -> np.ndarray:
    """Pixel residuals (B, 12) of B fits (``centres`` (B, 3) mm in ``src`` of the head's section, unit
    ``directions`` (B, 3)) against their observed points ``obs`` (B, 6, 2) px in :data:`KINDS`' order, NaN where a
    kind is not seen: the axis' ends in x and y, then each pair's points, matched to the fit's either way round,
    across the axis' image in full and along it by :data:`ALONG_WEIGHT`. A residual whose point is not seen is 0.

    All the fits of a frame's windows, both depth roots each, and a Jacobian's forward differences go through one
    call (:func:`_levenberg_marquardt`): the arithmetic of a row is a few dozen flops, so a call per row cost its
    numpy overhead many times over (1.5 ms a window in Python floats; one batch of 24 rows costs what one row did)."""
    K = np.asarray(K, dtype=np.float64)
    c, v = np.asarray(centres, dtype=np.float64), np.asarray(directions, dtype=np.float64)
    s = c + (prof.shaft_s - prof.rim_s) * v
    pts = [c + (prof.head_s - prof.rim_s) * v, c + (prof.tip_s - prof.rim_s) * v]
    for q, r in ((c, prof.rim_r), (s, prof.shaft_r)):
        e = _cross(v, q)
        n = _norm(e)
        along = n[:, 0] < 1e-9 * np.maximum(_norm(q)[:, 0], 1.0)
        if np.any(along):  # seen along the axis (rare): any vector across it serves, as across() chooses
            e[along] = np.stack([across(vi, qi) for vi, qi in zip(v[along], q[along])])
            n[along] = 1.0
        e = e / n
        pts += [q + r * e, q - r * e]
    P = np.stack(pts, axis=1) @ K.T  # (B, 6, 3)
    uv = P[..., :2] / P[..., 2:]
    ends = (obs[:, :2] - uv[:, :2]).reshape(len(uv), 4)
    axis_img = uv[:, 0] - uv[:, 1]
    n = np.sqrt(np.sum(axis_img * axis_img, axis=1, keepdims=True))
    line = np.where(n > 1e-9, axis_img / np.where(n > 1e-9, n, 1.0), [1.0, 0.0])
    out = [ends]
    for i in (2, 4):
        p0, p1, a, b = obs[:, i], obs[:, i + 1], uv[:, i], uv[:, i + 1]
        swap = (_dist(p0, a) + _dist(p1, b) > _dist(p0, b) + _dist(p1, a))[:, None]
        a, b = np.where(swap, b, a), np.where(swap, a, b)
        for d in (p0 - a, p1 - b):
            out.append(np.stack([d[:, 1] * line[:, 0] - d[:, 0] * line[:, 1],
                                 ALONG_WEIGHT * (d[:, 0] * line[:, 0] + d[:, 1] * line[:, 1])], axis=1))
    r = np.concatenate(out, axis=1)
    # a point not seen leaves its residuals at 0 (they come out NaN); a fit that is NaN itself stays so
    seen = np.isfinite(obs[:, :, 0])[:, [0, 0, 1, 1, 2, 2, 3, 3, 4, 4, 5, 5]]
    return np.where(seen, r, 0.0)


def _dist(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise distances (B,) of (B, 2) points."""
    d = a - b
    return np.sqrt(np.sum(d * d, axis=1))


#: The fits' Levenberg-Marquardt (:func:`_levenberg_marquardt`): the iterations allowed, the relative change of the
#: cost or the parameters below which a fit has converged (MINPACK's defaults, which least_squares "lm" used), and
#: the first damping, relative to the largest curvature (near Gauss-Newton, as MINPACK's first trust region is).
LM_ITERATIONS = 100
LM_FTOL = 1e-8
LM_XTOL = 1e-8
LM_LAMBDA0 = 1e-6
#: the fit's parameters' sizes (:func:`solve_axes`): the centre in mm, the axis' turn in radians
X_SCALE = np.array([1.0, 1.0, 10.0, 0.01, 0.01])


def _solve(A: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(B, n): ``A`` (B, n, n) x = ``b`` (B, n), NaN rows where a matrix is singular (numpy's batched solve
    fails the whole batch for one)."""
    try:
        return np.linalg.solve(A, b[..., None])[..., 0]
    except np.linalg.LinAlgError:
        out = np.full(b.shape, np.nan)
        for i in range(len(b)):
            try:
                out[i] = np.linalg.solve(A[i], b[i])
            except np.linalg.LinAlgError:
                pass
        return out


def _levenberg_marquardt(fun, x0: np.ndarray, x_scale: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Least squares for B independent problems at once: ``fun(x, rows)`` gives the residuals (N, m) of parameters
    ``x`` (N, n) of the problems ``rows`` (N,); ``x0`` (B, n). Returns the parameters (B, n) and their residuals
    (B, m); a problem whose residuals at ``x0`` are not finite keeps ``x0`` and NaN residuals.

    Levenberg-Marquardt damped in the units of ``x_scale`` (n,), the parameters' characteristic sizes, as MINPACK's
    fixed scaling (least_squares' ``x_scale``) is, with forward-difference Jacobians stepped as least_squares'
    "2-point" steps them. Every problem's Jacobian and trial step go through one call of ``fun``, which is what
    makes it fast: the problems are a frame's windows and depth roots, each a few dozen flops. On 1,900 windows of
    the screw's val and phantom frames it ended within 1e-4 px of least_squares' residual on all but 13, 7 of
    them higher (by at most 0.2 px) and 6 lower, all fits of four or five points. Damped by the diagonal of JᵀJ
    instead (Marquardt's), 37 ended higher, by up to 1.6 px."""
    x = np.array(x0, dtype=np.float64)
    B, n = x.shape
    w = 1.0 / np.asarray(x_scale, dtype=np.float64) ** 2
    idx = np.arange(B)
    r = fun(x, idx)
    cost = np.sum(r * r, axis=1)
    active = np.isfinite(cost)
    r[~active] = np.nan
    lam = np.full(B, LM_LAMBDA0)
    for _ in range(LM_ITERATIONS):
        rows = np.flatnonzero(active)
        if not len(rows):
            break
        xa = x[rows]
        h = STEP * np.maximum(1.0, np.abs(xa))  # (A, n)
        stepped = (xa[:, None, :] + h[:, :, None] * np.eye(n)).reshape(-1, n)
        f = fun(stepped, np.repeat(rows, n)).reshape(len(rows), n, -1)
        J = np.transpose((f - r[rows][:, None, :]) / h[:, :, None], (0, 2, 1))  # (A, m, n)
        A = np.transpose(J, (0, 2, 1)) @ J
        g = np.einsum("amn,am->an", J, r[rows])
        # the damping in the parameters' scaled units, relative to the largest curvature there
        D = w * np.maximum(np.max(np.diagonal(A, axis1=1, axis2=2) / w, axis=1), 1e-30)[:, None]
        step = _solve(A + lam[rows, None, None] * D[:, :, None] * np.eye(n), -g)
        trial = xa + step
        rt = fun(trial, rows)
        ct = np.sum(rt * rt, axis=1)
        better = np.isfinite(ct) & (ct < cost[rows])
        done = ~np.isfinite(step).all(1)
        acc = rows[better]
        drop = cost[acc] - ct[better]
        converged = (drop <= LM_FTOL * cost[acc]) | (np.linalg.norm(step[better], axis=1)
                                                     <= LM_XTOL * (np.linalg.norm(xa[better], axis=1) + LM_XTOL))
        x[acc], r[acc], cost[acc] = trial[better], rt[better], ct[better]
        lam[acc] = np.maximum(lam[acc] / 3.0, 1e-12)
        worse = rows[~better]
        lam[worse] *= 4.0
        # a damping this large moves nothing: the cost is at its floor (exact points) or the fit is stuck
        done_rows = np.concatenate([acc[converged], rows[done], worse[lam[worse] > 1e12]])
        active[done_rows] = False
    return x, r


#: A pair's candidates: its map's strongest peaks.
PAIR_CANDIDATES = 6
#: A pair is at least this share of the width the axis' image allows: a section of radius r is 2 r f / z across at
#: any tilt, the axis' image at most L f / z long, so a pair under 2 r / L of it is two peaks on one edge. The slack
#: is the points' own error and the perspective along the axis.
PAIR_SLACK = 0.75
#: Below this length (px) the axis' image gives no line the pair can be told to straddle: the view along the axis.
LINE_MIN_PX = 8.0


def _pairs(points: np.ndarray, scores: np.ndarray, radius: float, length: float, ends: list) -> np.ndarray | None:
    """The two points (2, 2) of a pair map (``points`` (N, 2) px, ``scores`` (N,), strongest first) that are a
    section's silhouette pair of ``radius`` (mm) on an axis ``length`` (mm) long, given the axis' observed ``ends``
    (head end, tip; each (1, 2) or None): of the candidates that qualify, the pair of the highest summed score;
    None where no two do.

    Two peaks on one edge are the pair's error that costs most (a pair 2 px wide puts the screw at 20 times its
    distance), so where both ends are seen a pair is at least :data:`PAIR_SLACK` of the width the axis' image
    allows and, where that image is a line, one point on either side of it."""
    pts = np.asarray(points, dtype=np.float64)[:PAIR_CANDIDATES]
    sc = np.asarray(scores, dtype=np.float64)[:PAIR_CANDIDATES]
    if len(pts) < 2:
        return None
    min_px, side = 2.0, None
    if ends[0] is not None and ends[1] is not None:
        axis_img = ends[0][0] - ends[1][0]
        n = float(np.linalg.norm(axis_img))
        min_px = max(min_px, PAIR_SLACK * 2 * radius / length * n)
        if n >= LINE_MIN_PX:
            normal = np.array([-axis_img[1], axis_img[0]]) / n
            side = (pts - ends[1][0]) @ normal
    best, best_score = None, -np.inf
    for i in range(len(pts)):
        for j in range(i + 1, len(pts)):
            if np.linalg.norm(pts[i] - pts[j]) < min_px or (side is not None and side[i] * side[j] >= 0):
                continue
            if sc[i] + sc[j] > best_score:
                best, best_score = np.stack([pts[i], pts[j]]), sc[i] + sc[j]
    return best


def solve_axis(K: np.ndarray, prof: AxisProfile, maps: list[tuple[np.ndarray, np.ndarray]],
               T_start: np.ndarray | None = None) -> AxisFit | None:
    """The pose from the point stage's peaks ``maps`` (per kind of :data:`KINDS`: points (N, 2) px in the image of
    ``K``, strongest first, and their scores), or None where both pairs, or both axis ends, are missing. The depth
    is the head's pair's; where the image's edge cuts the head off, the shaft's pair gives it (:attr:`AxisFit.section`
    3), from the seen end farther along the axis. On the out-of-geometry screw run's val set (the network alone, 12
    views) it took two screws cut at the head from 145 and 486 mm of ADD-S to 4.5 and 175 mm; no frame crossed
    0.1d either way (bench/RESULTS.md).

    ``T_start`` (4, 4): the first stages' pose, whose turn about the axis the result keeps (ADD-S does not see it).
    """
    return solve_axes(K, prof, [maps], T_start)[0]


def solve_axes(K: np.ndarray, prof: AxisProfile, windows: list[list[tuple[np.ndarray, np.ndarray]]],
               T_start: np.ndarray | None = None) -> list[AxisFit | None]:
    """:func:`solve_axis` for each of several ``windows``' maps of one object (all in the image of ``K``), their
    least squares solved together (:func:`_levenberg_marquardt`)."""
    K = np.asarray(K, dtype=np.float64)
    Kinv = np.linalg.inv(K)
    length = prof.head_s - prof.tip_s
    problems = []  # (window, observed points (6, 2), v0, c1, c2, x0 (5,))
    sections: list[int | None] = []
    observed: dict[int, np.ndarray] = {}  # per window solved: its points (6, 2), NaN where not seen
    for w, maps in enumerate(windows):
        obs: list = [None] * MAPS
        for kind in (0, 1):
            if len(maps) > kind and len(maps[kind][0]):
                obs[kind] = np.asarray(maps[kind][0][:1], dtype=np.float64)
        for kind, radius in ((2, prof.rim_r), (3, prof.shaft_r)):
            if len(maps) > kind:
                obs[kind] = _pairs(maps[kind][0], maps[kind][1], radius, length, obs)
        # The depth comes from a section's width: the head's, else (the head cut by the image's edge) the shaft's.
        sec = 2 if obs[2] is not None else 3 if obs[3] is not None else None
        if sec is None or (obs[0] is None and obs[1] is None):
            sections.append(None)
            continue
        sections.append(sec)
        radius, sec_s = (prof.rim_r, prof.rim_s) if sec == 2 else (prof.shaft_r, prof.shaft_s)

        def ray(p):
            return Kinv @ np.array([p[0], p[1], 1.0])

        u1, u2 = ray(obs[sec][0]), ray(obs[sec][1])
        # The pair lies across the ray at the section's centre: its two rays' angle is the width over the distance.
        cos = float(u1 @ u2 / (np.linalg.norm(u1) * np.linalg.norm(u2)))
        dist = radius / max(np.sin(0.5 * np.arccos(np.clip(cos, -1.0, 1.0))), 1e-9)
        centre = dist * _unit(_unit(u1) + _unit(u2))
        # The seen end farthest along the axis from the section, on its ray at that length from the section's
        # centre: the sphere cuts the ray twice (the mirror). From the head's section that is the tip where seen.
        kind, station = max(((k, st) for k, st in ((1, prof.tip_s), (0, prof.head_s)) if obs[k] is not None),
                            key=lambda e: abs(e[1] - sec_s))
        u = _unit(ray(obs[kind][0]))
        span = abs(station - sec_s)
        b = float(u @ centre)
        disc = b * b - (float(centre @ centre) - span ** 2)
        seen = np.full((6, 2), np.nan)
        for k, rows in ((0, [0]), (1, [1]), (2, [2, 3]), (3, [4, 5])):
            if obs[k] is not None:
                seen[rows] = obs[k]
        observed[w] = seen
        for z in (b - np.sqrt(max(disc, 0.0)), b + np.sqrt(max(disc, 0.0))):
            end = z * u
            # the axis points to the head: from the end to the section where the end is below it (the tip)
            v0 = _unit(centre - end) if station < sec_s else _unit(end - centre)
            b1, b2 = _basis(v0)
            # the fit's centre is the head's section's, on the axis at its station
            problems.append((w, seen, v0, _cross(b1, v0), _cross(b2, v0),
                             np.concatenate([centre + (prof.rim_s - sec_s) * v0, [0.0, 0.0]])))
    fits: list[list] = [[] for _ in windows]
    if problems:
        owner, seen, V0, C1, C2, X0 = (np.array(a) for a in zip(*problems))
        counted = 2 * np.isfinite(seen[:, :, 0]).sum(1)  # the residuals a fit's seen points give, two each

        def unpack(x, rows):
            # v0 turned by the rotation vector w = x3 b1 + x4 b2, across v0 (Rodrigues with k . v0 = 0), per row;
            # b1, b2 are orthonormal, so |w| and w x v0 are the rotation vector's components' own
            a, b = x[:, 3:4], x[:, 4:5]
            theta = np.sqrt(a * a + b * b)
            return x[:, :3], np.cos(theta) * V0[rows] + np.sinc(theta / np.pi) * (a * C1[rows] + b * C2[rows])

        X, R = _levenberg_marquardt(lambda x, rows: _residuals(prof, K, seen[rows], *unpack(x, rows)), X0,
                                    X_SCALE)
        C, V = unpack(X, np.arange(len(X)))
        ss = np.sum(R * R, axis=1)
        for i in np.flatnonzero(np.isfinite(ss)):
            fits[owner[i]].append((float(ss[i]), C[i], V[i], float(np.sqrt(ss[i] / counted[i]))))
    R0 = T_start[:3, :3] if T_start is not None else np.eye(3)
    out: list[AxisFit | None] = []
    for w, sec in enumerate(sections):
        if not fits[w]:
            out.append(None)
            continue
        order = sorted(range(len(fits[w])), key=lambda i: fits[w][i][0])
        _, c, v, rms = fits[w][order[0]]
        # which end is nearer the source in the chosen fit: its tip's depth against its head's
        pts = prof.points_on(c, v)
        root = int(np.linalg.norm(pts[1]) > np.linalg.norm(pts[0]))
        matched = int(np.isfinite(observed[w][:, 0]).sum())
        if len(fits[w]) > 1:
            _, c2, v2, other = fits[w][order[1]]
            out.append(AxisFit(prof.pose(c, v, R0), rms, matched, root, other, prof.pose(c2, v2, R0), section=sec))
        else:
            out.append(AxisFit(prof.pose(c, v, R0), rms, matched, root, float("nan"), section=sec))
    return out


def _turn_onto(R0: np.ndarray, axis: np.ndarray, v: np.ndarray) -> np.ndarray:
    """``R0`` (3, 3) turned by the least rotation that takes its axis ``R0 @ axis`` onto ``v`` (3,)."""
    a = R0 @ axis
    w = np.cross(a, v)
    s, c = np.linalg.norm(w), float(a @ v)
    if s < 1e-12:
        if c > 0:
            return R0.copy()
        # half a turn about any axis across a
        k = across(a, np.array([0.0, 0.0, 1.0]))
        return (2 * np.outer(k, k) - np.eye(3)) @ R0
    return rodrigues_to_matrix(w / s * np.arctan2(s, c)) @ R0


#: Fits of one screw from several windows agree where their head sections' distances from the source are within
#: this share of each other and their axes within :data:`AGREE_DEG`: a fit on a wrong pair is metres off, one on the
#: other depth root tens of degrees.
AGREE_DEPTH = 0.02
AGREE_DEG = 10.0


def _agreement(fits: list[AxisFit], prof: AxisProfile) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The fits' head section centres (n, 3) mm and axes (n, 3) in ``src``, and which agree (n, n) bool
    (:data:`AGREE_DEPTH`, :data:`AGREE_DEG`)."""
    centres, dirs = (np.array(x) for x in zip(*(prof.centre_of(f.T_src_from_obj) for f in fits)))
    dist = np.linalg.norm(centres, axis=1)
    agree = (np.abs(dist[:, None] / dist[None, :] - 1) < AGREE_DEPTH) & \
        (dirs @ dirs.T > np.cos(np.radians(AGREE_DEG)))
    return centres, dirs, agree


def headed(fits: list[AxisFit]) -> list[AxisFit]:
    """The ``fits`` whose depth is the head's width, or all of them where none is: a shaft's fit is a fallback for
    a head the image's edge cuts off. Its width is half the head's, and a window whose head pair failed would
    pull the other windows' consensus off (two whole-in-view val screws lost of the 60-minute out-of-geometry run)."""
    return [f for f in fits if f.section == 2] or list(fits)


def distinct(fits: list[AxisFit], prof: AxisProfile) -> list[AxisFit]:
    """``fits`` of one object, lowest residual first, less each that agrees (:func:`consensus`' test) with one
    kept before it: the poses they tell apart. Shaft fits only where no fit has the head (:func:`headed`)."""
    fits = headed(fits)
    if not fits:
        return []
    order = sorted(range(len(fits)), key=lambda i: fits[i].residual_px)
    agree = _agreement(fits, prof)[2]
    kept: list[int] = []
    for i in order:
        if not any(agree[i, k] for k in kept):
            kept.append(i)
    return [fits[i] for i in kept]


def consensus(fits: list[AxisFit], prof: AxisProfile, T_start: np.ndarray | None = None) -> AxisFit | None:
    """One pose from fits of the same object in several windows (:func:`solve_axis` each): the mean head section
    centre and axis of the largest group that agrees (:data:`AGREE_DEPTH`, :data:`AGREE_DEG`; ties to the lower
    residuals), turned about the axis as ``T_start``. The residual, root and mirror are the group's best fit's;
    ``matched`` counts the group's points. None for no fits.

    Why several windows: the point network's error at a width's edge changes with where the window puts it on the
    output grid and how it turns it (trained over all turns), far more than it repeats, and 0.1d of the screw's
    depth is 0.5 % of its head's width."""
    if not fits:
        return None
    fits = headed(fits)
    centres, dirs, agree = _agreement(fits, prof)
    rms = np.array([f.residual_px for f in fits])
    lead = min(range(len(fits)), key=lambda i: (-int(agree[i].sum()), float(rms[agree[i]].sum())))
    group = np.flatnonzero(agree[lead])
    best = fits[group[np.argmin(rms[group])]]
    c = centres[group].mean(axis=0)
    v = _unit(dirs[group].mean(axis=0))
    T = prof.pose(c, v, (T_start if T_start is not None else best.T_src_from_obj)[:3, :3])
    return AxisFit(T, best.residual_px, int(sum(fits[i].matched for i in group)), best.root, best.other_px,
                   best.T_other, len(group), best.section)
