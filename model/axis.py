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

import math
from dataclasses import dataclass

import numpy as np
from scipy.optimize import least_squares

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
    e = np.cross(v, q)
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
    return b1, np.cross(v, b1)


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise cross product of (B, 3) arrays (either may be (3,)): np.cross' axis handling costs more than the
    product for the few rows of :meth:`AxisProfile.points_on`."""
    a, b = np.broadcast_arrays(a, b)
    return np.stack([a[..., 1] * b[..., 2] - a[..., 2] * b[..., 1], a[..., 2] * b[..., 0] - a[..., 0] * b[..., 2],
                     a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]], axis=-1)


def _norm(x: np.ndarray) -> np.ndarray:
    """Row norms (B, 1) of (B, k)."""
    return np.sqrt(np.sum(x * x, axis=1, keepdims=True))


def _residuals(prof: AxisProfile, K: np.ndarray, obs: list, centres: np.ndarray, directions: np.ndarray
               ) -> np.ndarray:
    """Pixel residuals (B, n) of the observed points ``obs`` (per kind: (n, 2) or None) against each of B fits'
    (``centres`` (B, 3) mm in ``src``, unit ``directions`` (B, 3)): the axis' points in x and y, each pair matched
    to the fit's either way round, across the axis' image in full and along it by :data:`ALONG_WEIGHT`. B is 1 for
    a residual, 6 for a Jacobian's forward differences (:func:`solve_axis`).

    Row by row in Python floats, :meth:`AxisProfile.points_on`'s arithmetic written out: a fit calls this ~16
    times per depth root and window (12 windows a frame) on 1-6 rows, where numpy's per-call overhead was the
    whole cost (100 us a call, 2.9 ms a solve_axis; 1.5 ms now)."""
    (k00, k01, k02), (k10, k11, k12), (k20, k21, k22) = np.asarray(K, dtype=np.float64).tolist()
    ends = [None if obs[kind] is None else obs[kind][0].tolist() for kind in (0, 1)]
    pairs = [None if obs[kind] is None else obs[kind].tolist() for kind in (2, 3)]
    h, t, k = prof.head_s - prof.rim_s, prof.tip_s - prof.rim_s, prof.shaft_s - prof.rim_s
    rows = []
    for (cx, cy, cz), (vx, vy, vz) in zip(np.atleast_2d(centres).tolist(), np.atleast_2d(directions).tolist()):
        # the head's section's centre c, the shaft's s, and the unit vectors across the axis and the ray to each
        sx, sy, sz = cx + k * vx, cy + k * vy, cz + k * vz
        across_pts = []
        for qx, qy, qz, r in ((cx, cy, cz, prof.rim_r), (sx, sy, sz, prof.shaft_r)):
            ex, ey, ez = vy * qz - vz * qy, vz * qx - vx * qz, vx * qy - vy * qx
            n = math.sqrt(ex * ex + ey * ey + ez * ez)
            if n < 1e-9 * max(math.sqrt(qx * qx + qy * qy + qz * qz), 1.0):  # seen along the axis
                ex, ey, ez = across(np.array([vx, vy, vz]), np.array([qx, qy, qz])).tolist()
            else:
                ex, ey, ez = ex / n, ey / n, ez / n
            across_pts += [(qx + r * ex, qy + r * ey, qz + r * ez), (qx - r * ex, qy - r * ey, qz - r * ez)]
        u, w = [], []
        for x, y, z in [(cx + h * vx, cy + h * vy, cz + h * vz), (cx + t * vx, cy + t * vy, cz + t * vz)] + across_pts:
            d = k20 * x + k21 * y + k22 * z
            u.append((k00 * x + k01 * y + k02 * z) / d)
            w.append((k10 * x + k11 * y + k12 * z) / d)
        row = []
        for kind in (0, 1):
            if ends[kind] is not None:
                row += [ends[kind][0] - u[kind], ends[kind][1] - w[kind]]
        lx, ly = u[0] - u[1], w[0] - w[1]
        n = math.sqrt(lx * lx + ly * ly)
        lx, ly = (lx / n, ly / n) if n > 1e-9 else (1.0, 0.0)
        for pair, i in zip(pairs, (2, 4)):
            if pair is None:
                continue
            (p0x, p0y), (p1x, p1y) = pair
            a, b = (u[i], w[i]), (u[i + 1], w[i + 1])
            if math.dist((p0x, p0y), a) + math.dist((p1x, p1y), b) > math.dist((p0x, p0y), b) + \
                    math.dist((p1x, p1y), a):
                a, b = b, a
            for dx, dy in ((p0x - a[0], p0y - a[1]), (p1x - b[0], p1y - b[1])):
                row += [dy * lx - dx * ly, ALONG_WEIGHT * (dx * lx + dy * ly)]
        rows.append(row)
    return np.array(rows)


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
    K = np.asarray(K, dtype=np.float64)
    Kinv = np.linalg.inv(K)
    obs: list = [None] * MAPS
    for kind in (0, 1):
        if len(maps) > kind and len(maps[kind][0]):
            obs[kind] = np.asarray(maps[kind][0][:1], dtype=np.float64)
    length = prof.head_s - prof.tip_s
    for kind, radius in ((2, prof.rim_r), (3, prof.shaft_r)):
        if len(maps) > kind:
            obs[kind] = _pairs(maps[kind][0], maps[kind][1], radius, length, obs)
    # The depth comes from a section's width: the head's, else (the head cut by the image's edge) the shaft's.
    sec = 2 if obs[2] is not None else 3 if obs[3] is not None else None
    if sec is None or (obs[0] is None and obs[1] is None):
        return None
    radius, sec_s = (prof.rim_r, prof.rim_s) if sec == 2 else (prof.shaft_r, prof.shaft_s)

    def ray(p):
        return Kinv @ np.array([p[0], p[1], 1.0])

    u1, u2 = ray(obs[sec][0]), ray(obs[sec][1])
    # The pair lies across the ray at the section's centre: its two rays' angle is the width over the distance.
    cos = float(u1 @ u2 / (np.linalg.norm(u1) * np.linalg.norm(u2)))
    dist = radius / max(np.sin(0.5 * np.arccos(np.clip(cos, -1.0, 1.0))), 1e-9)
    centre = dist * _unit(_unit(u1) + _unit(u2))
    # The seen end farthest along the axis from the section, on its ray at that length from the section's centre:
    # the sphere cuts the ray twice (the mirror). From the head's section that is the tip where it is seen.
    kind, station = max(((k, st) for k, st in ((1, prof.tip_s), (0, prof.head_s)) if obs[k] is not None),
                        key=lambda e: abs(e[1] - sec_s))
    u = _unit(ray(obs[kind][0]))
    length = abs(station - sec_s)
    b = float(u @ centre)
    disc = b * b - (float(centre @ centre) - length ** 2)
    roots = [b - np.sqrt(max(disc, 0.0)), b + np.sqrt(max(disc, 0.0))]
    fits = []
    for z in roots:
        end = z * u
        # the axis points to the head: from the end to the section where the end is below it (the tip)
        v0 = _unit(centre - end) if station < sec_s else _unit(end - centre)
        b1, b2 = _basis(v0)
        c1, c2 = np.cross(b1, v0), np.cross(b2, v0)

        def unpack(x, v0=v0, c1=c1, c2=c2):
            # v0 turned by the rotation vector w = x3 b1 + x4 b2, across v0 (Rodrigues with k . v0 = 0), per row;
            # b1, b2 are orthonormal, so |w| and w x v0 are the rotation vector's components' own
            x = np.atleast_2d(x)
            a, b = x[:, 3:4], x[:, 4:5]
            theta = np.sqrt(a * a + b * b)
            return x[:, :3], np.cos(theta) * v0 + np.sinc(theta / np.pi) * (a * c1 + b * c2)

        def fun(x, unpack=unpack):
            return _residuals(prof, K, obs, *unpack(x))[0]

        def jac(x, unpack=unpack):
            # forward differences, as least_squares' own "2-point" steps them, all columns in one call
            h = STEP * np.maximum(1.0, np.abs(x))
            f = _residuals(prof, K, obs, *unpack(np.vstack([x, x + np.diag(h)])))
            return ((f[1:] - f[0]) / h[:, None]).T

        # the fit's centre is the head's section's, on the axis at its station
        x0 = np.concatenate([centre + (prof.rim_s - sec_s) * v0, [0.0, 0.0]])
        try:
            sol = least_squares(fun, x0, jac=jac, method="lm", x_scale=np.array([1.0, 1.0, 10.0, 0.01, 0.01]))
        except ValueError:
            continue
        c, v = (a[0] for a in unpack(sol.x))
        fits.append((float(np.sum(sol.fun ** 2)), c, v, float(np.sqrt(np.mean(sol.fun ** 2)))))
    if not fits:
        return None
    order = sorted(range(len(fits)), key=lambda i: fits[i][0])
    _, c, v, rms = fits[order[0]]
    # which end is nearer the source in the chosen fit: its tip's depth against its head's
    pts = prof.points_on(c, v)
    root = int(np.linalg.norm(pts[1]) > np.linalg.norm(pts[0]))
    R0 = T_start[:3, :3] if T_start is not None else np.eye(3)
    matched = sum(0 if o is None else len(o) for o in obs)
    if len(fits) > 1:
        _, c2, v2, other = fits[order[1]]
        return AxisFit(prof.pose(c, v, R0), rms, matched, root, other, prof.pose(c2, v2, R0), section=sec)
    return AxisFit(prof.pose(c, v, R0), rms, matched, root, float("nan"), section=sec)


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
