"""Reading an instrument's fiducials in the X-ray: which of the poses its body alone cannot tell apart is the true
one, and the pose refined on the fiducials' centres.

The calibration cube's PMMA body has the 24 rotations of a cube; only its five 2 mm steel balls break them. The
whole-frame network cannot read the balls (4 px at a 384 letterbox of a 960x742 frame) and learns the poses its view
allows (:func:`xray6d.model.geometry.view_poses`: the 24 and their mirrors in depth); the zoom-in stage
(:mod:`xray6d.model.zoom`) learns the true one. As an optional refinement (``--refine``) the balls are also read
directly: in the source image they are 8 to 25 px wide and the darkest things there.

1. dark blobs of the balls' projected size in the object's region (a difference of Gaussians at that scale);
2. each of the 24 candidate poses (48 with the mirrors) projects the ball centres; the candidate whose projections
   lie nearest the blobs is the pose;
3. where none fits, the pose solved from the balls alone by P3P, held near the network's position and depth;
4. with ``refine``, PnP on the matched blob centres (sub-pixel, where the network's keypoints are pixels off);
5. where fewer than four balls are there to fit (an object cut by the frame's edge), with ``refine`` and the body's
   mesh: the poses three balls allow, judged by how well the body's shadow explains the image around it.

Images are (h, w) float32 in [0, 1] with attenuation dark, as :func:`xray6d.model.data.read_image` gives them; ``K`` (3, 3)
is the source image's, poses are ``T_src_from_obj`` (4, 4) in mm.
"""

from __future__ import annotations

from dataclasses import dataclass
from itertools import combinations, permutations

import cv2
import numpy as np

from xray6d.calibration.frames import transform_from_rvec
from xray6d.calibration.instrument import Fiducials
from xray6d.calibration.rotations import matrix_to_rodrigues, rotation_angle_between
from xray6d.calibration.xray import project
from xray6d.model.geometry import depth_mirror
from xray6d.model.register import Mesh, shadow_residual


@dataclass(frozen=True)
class Reading:
    """What :func:`resolve` found: the pose, the candidate it chose (index into ``body_symmetries``, then their
    mirrors), the mean
    distance (px) from the chosen candidate's projected centres to their blobs, how many centres were matched and
    whether the pose was refined on them; ``outline``: whether it was solved from three balls and chosen by the
    body's shadow (:func:`_from_body`), ``matched`` then counting those three."""

    T_src_from_obj: np.ndarray
    member: int
    residual_px: float
    matched: int
    refined: bool
    outline: bool = False


def dark_blobs(image: np.ndarray, box: tuple[int, int, int, int], diameter_px: float, expected: int = 0
               ) -> np.ndarray:
    """Centres (N, 2) in source pixels of blobs about ``diameter_px`` across, darker than their surroundings, in the
    window ``box`` (x0, y0, x1, y1) of ``image``; strongest first.

    A difference of Gaussians at the blob's scale marks candidates; a peak counts when it stands 6 robust standard
    deviations above the window's response, which the image's own noise sets, and, with ``expected`` pieces of one
    material and size, at least half the median of the ``expected`` strongest responses (pieces of one size and
    material answer alike, edges and noise far less). Each centre is the darkness-weighted centroid of the peak's
    disk (sub-pixel), over a background plane fitted on the ring around it, the disk re-centred on its own
    estimate where the blob is one ball alone (:func:`_centroid`).
    """
    x0, y0, x1, y1 = box
    win = image[y0:y1, x0:x1].astype(np.float32)
    if win.size == 0 or min(win.shape[:2]) < 4:
        return np.zeros((0, 2))
    s = max(diameter_px / (2 * np.sqrt(2)), 0.7)  # a disk of radius r answers a LoG of sigma r / sqrt(2) most
    response = cv2.GaussianBlur(win, (0, 0), 2.5 * s) - cv2.GaussianBlur(win, (0, 0), s)
    k = max(3, int(round(diameter_px)) | 1)
    peaks = (response == cv2.dilate(response, np.ones((k, k), np.uint8))) & (response > 0)
    med = np.median(response)
    mad = np.median(np.abs(response - med)) * 1.4826 + 1e-9
    ys, xs = np.nonzero(peaks & (response > med + 6 * mad))
    order = np.argsort(-response[ys, xs])
    if expected and len(order):
        ranked = response[ys[order], xs[order]]
        order = order[ranked >= np.median(ranked[:expected]) / 2]
    r = max(diameter_px / 2, 1.0)
    out = [c for y, x in zip(ys[order], xs[order]) if (c := _centroid(win, int(x), int(y), r)) is not None]
    return np.asarray(out, dtype=np.float64).reshape(-1, 2) + [x0, y0]


#: re-centrings of a blob's window on its own sub-pixel centre (:func:`_centroid`)
CENTRING = 4
#: a blob whose darkness spreads this many times more along one axis than across is two balls merged
#: (:func:`_centroid`): one ball's spread is the same in every direction, two at half a radius apart already
#: spread 1.3 times more along their axis
ELONGATED = 1.25


def _centroid(win: np.ndarray, x: int, y: int, r: float, passes: int = CENTRING) -> np.ndarray | None:
    """The darkness-weighted centre (2,) in ``win``'s pixels of the blob of radius ``r`` px whose peak is at the
    pixel (``x``, ``y``), over a background plane fitted on the ring around it (both cut at the window's edge);
    None where no ring or no darkness is left.

    The first pass weighs the disk of 1.2 ``r`` around the peak. Held there, the disk cuts a blurred ball's rim
    unevenly, which pulls the centre 0.1-0.2 px towards that pixel: the estimate depended on where the search
    started, and PnP turned the difference into 1-2 mm of depth. So the disk is re-centred on its estimate up to
    ``passes - 1`` more times, its rim weighted by the share of each pixel inside it. Where the first pass's
    darkness spreads :data:`ELONGATED` times more along one axis than across, or the walk leaves the peak by more
    than 1.5 px (a quarter of ``r`` for large balls; a ball's peak pixel is within 0.7 px of its centre), the blob
    is not one ball but two merged, and the first pass, whose disk holds both about their midpoint, is kept.
    """
    h, w = win.shape[:2]
    c, first = np.array([x, y], dtype=np.float64), None
    for k in range(passes):
        rr = int(np.ceil(r * 1.5)) + (k > 0)
        xi, yi = int(round(c[0])), int(round(c[1]))
        ya, yb, xa, xb = max(0, yi - rr), min(h, yi + rr + 1), max(0, xi - rr), min(w, xi + rr + 1)
        patch = win[ya:yb, xa:xb]
        gy, gx = np.mgrid[ya:yb, xa:xb]
        dist = np.hypot(gx - c[0], gy - c[1])
        if k == 0:
            share = (dist <= 1.2 * r).astype(np.float64)
            ring = share == 0
        else:
            share = np.clip(1.2 * r + 0.5 - dist, 0.0, 1.0)
            ring = (dist > 1.2 * r + 0.5) & (dist <= 1.5 * r + 1.0)
        if ring.sum() < 3:
            return None
        # The body around a ball thickens towards the object's middle; a constant background would pull the
        # centroid inwards by ~0.1 px, which PnP turns into ~1 mm of depth. A plane fitted on the ring does not.
        # A neighbouring ball in the ring would tilt the plane away from it; its pixels are dropped as outliers.
        G = np.column_stack([np.ones(int(ring.sum())), gx[ring] - c[0], gy[ring] - c[1]])
        v = patch[ring]
        keep = np.ones(len(v), bool)
        for _ in range(3):
            coef = np.linalg.lstsq(G[keep], v[keep], rcond=None)[0]
            res = v - G @ coef
            sd = 1.4826 * np.median(np.abs(res[keep])) + 1e-6
            keep = res > -3 * sd
            if keep.sum() < 3:
                keep[:] = True
                break
        bg = coef[0] + coef[1] * (gx - c[0]) + coef[2] * (gy - c[1])
        wts = np.clip(bg - patch, 0, None) * share
        if wts.sum() <= 0:
            return None if first is None else first
        nxt = np.array([(wts * gx).sum(), (wts * gy).sum()]) / wts.sum()
        if first is None:
            first = nxt
            dx, dy = gx - nxt[0], gy - nxt[1]
            cov = np.array([[(wts * dx * dx).sum(), (wts * dx * dy).sum()],
                            [(wts * dx * dy).sum(), (wts * dy * dy).sum()]]) / wts.sum()
            lo, hi = np.linalg.eigvalsh(cov)
            if hi > ELONGATED * max(lo, 1e-9):
                return first
        done = np.abs(nxt - c).max() < 1e-3
        c = nxt
        if done:
            break
    return first if np.linalg.norm(c - [x, y]) > max(1.5, 0.25 * r) else c


def _align(proj: np.ndarray, blobs: np.ndarray, tol: float, max_turn_deg: float = 30.0,
           scale: tuple[float, float] = (0.6, 1.6)) -> np.ndarray:
    """``proj`` (M, 2) moved by the image similarity (translation, turn within ``max_turn_deg``, scale within
    ``scale``) that brings the most centres within ``tol`` of a blob, ties to the smaller mean distance.

    The network's pose is often tens of pixels off and its depth tens of percent, more than the balls' spacing lets
    nearest-neighbour matching absorb; a similarity covers both. Hypotheses are every pair of centres sent onto
    every pair of blobs. With one blob only, the translation onto it (:func:`_shift`).
    """
    M, N = len(proj), len(blobs)
    if N < 2 or M < 2:
        return _shift(proj, blobs, tol)
    p = proj[:, 0] + 1j * proj[:, 1]
    b = blobs[:, 0] + 1j * blobs[:, 1]
    i, j = np.triu_indices(M, 1)
    a, c = np.nonzero(~np.eye(N, dtype=bool))
    z = (b[c][None, :] - b[a][None, :]) / (p[j] - p[i])[:, None]  # (pairs of centres, pairs of blobs)
    keep = (np.abs(z) >= scale[0]) & (np.abs(z) <= scale[1]) & (np.abs(np.angle(z)) <= np.deg2rad(max_turn_deg))
    pi, bi = np.nonzero(keep)
    if not len(pi):
        return proj
    zz = z[pi, bi]
    moved = b[a][bi][:, None] + zz[:, None] * (p[None, :] - p[i][pi][:, None])  # (H, M)
    d = np.abs(moved[:, :, None] - b[None, None, :]).min(axis=2)
    inl = d < tol
    n = inl.sum(axis=1)
    score = n - np.where(inl, d, 0).sum(axis=1) / (tol * (n + 1))
    m = moved[int(np.argmax(score))]
    return np.column_stack([m.real, m.imag])


def _overlap(points: np.ndarray, d_px: float) -> bool:
    """Whether projected centres (n, 2) claiming one blob are balls that overlap in projection (n > 1, spread
    within the ball's ``d_px``): attenuation adds along a ray, so the darkness-weighted centroid of two equal balls
    that overlap lies midway between them, and the blob stands for their midpoint."""
    return len(points) > 1 and float(np.ptp(points, axis=0).max()) <= d_px


def _nearest(proj: np.ndarray, blobs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Each projected centre (M, 2) to its nearest blob: the blob's index (M,) and the distance (M,)."""
    dist = np.linalg.norm(proj[:, None, :] - blobs[None], axis=-1)
    near = dist.argmin(axis=1)
    return near, dist[np.arange(len(near)), near]


def _pairs(proj: np.ndarray, blobs: np.ndarray, gate: float, centres: np.ndarray, d_px: float
           ) -> tuple[np.ndarray, np.ndarray]:
    """3-D points (n, 3) and blob centres (n, 2) to fit: each centre alone on its blob within ``gate``, and for
    centres that :func:`_overlap` on one blob, their mean. A blob claimed by centres further apart is ambiguous and
    left out."""
    near, d = _nearest(proj, blobs)
    within = d < gate
    obj, img = [], []
    for b in np.unique(near[within]):
        mine = within & (near == b)
        if mine.sum() > 1 and not _overlap(proj[mine], d_px):
            continue
        obj.append(centres[mine].mean(axis=0))
        img.append(blobs[b])
    return np.asarray(obj, dtype=np.float64).reshape(-1, 3), np.asarray(img, dtype=np.float64).reshape(-1, 2)


def _explained(proj: np.ndarray, blobs: np.ndarray, d_px: float, tol: float = 1.5) -> tuple[np.ndarray, np.ndarray]:
    """Per centre (M,), whether a blob explains it within ``tol`` px, and the distance: to its own nearest blob,
    or, for centres that :func:`_overlap` on one blob, from their midpoint."""
    near, d = _nearest(proj, blobs)
    for b in np.unique(near):
        mine = near == b
        if _overlap(proj[mine], d_px):
            d[mine] = np.linalg.norm(proj[mine].mean(axis=0) - blobs[b])
    return d < tol, d


def _shift(proj: np.ndarray, blobs: np.ndarray, tol: float) -> np.ndarray:
    """``proj`` (M, 2) moved by the translation, among those sending a centre onto a blob, that brings the most
    centres within ``tol`` of a blob, ties to the smaller mean distance: how a candidate is judged when too few
    balls are in view to fit it, keeping the network's scale and turn."""
    offs = (blobs[None, :, :] - proj[:, None, :]).reshape(-1, 2)
    d = np.linalg.norm(proj[None, :, None, :] + offs[:, None, None, :] - blobs[None, None], axis=-1).min(axis=2)
    inl = d < tol
    score = inl.sum(axis=1) - np.where(inl, d, 0).sum(axis=1) / (tol * (inl.sum(axis=1) + 1))
    return proj + offs[int(np.argmax(score))]


#: how far a fit may move from the network's pose: relative depth, and degrees of rotation
TRUST_DEPTH, TRUST_DEG = 0.4, 35.0
#: how far in relative depth a pose solved from the balls alone may lie from the network's: it must bring four
#: balls within 1.5 px of blobs, which wrong assignments almost never do, and the network's depth is at times
#: 40 % off while its image position is not
SEARCH_DEPTH = 0.6
#: a pose that brings every ball this close (px) to a blob ends the search: the blobs' centres are found to
#: 0.05 px median, and no other pose of the body fits all of them within a pixel
DECISIVE_PX = 0.25
#: where fewer than four balls can be fitted (:func:`_from_body`): how far in depth (log of the ratio) a pose from
#: three balls may lie from the network's, whose depth is farthest off on exactly these frames (more than 60 % on
#: some); how many balls it may put in the image with no blob there (one ball in view can be missed where it lies
#: over the body's edge or on another ball); and the strongest blobs tried (steel is the darkest thing there: 5
#: instead of 4 changed no validation frame and took 2.5 times as long where edges add blobs). The body's shadow
#: judges, so the range is wide.
BODY_DEPTH, BODY_MISSING, BODY_BLOBS = 0.7, 1, 4
#: and how far in the image (widths of the body's projection) its centre may lie from the network's: on the
#: validation frames of a 20-minute cube model the network's centre was within 0.4 widths wherever a ball was in
#: view (median 0.08), and the poses three wrong blobs allow are mostly elsewhere, each costing a judgement
BODY_REACH = 1.0
#: the body's linear attenuation (1/mm) in its image model: a plastic's (PMMA at diagnostic energies). Through a
#: few cm of plastic the shadow is linear in the path length, so the fitted contrast takes up any error in it.
BODY_MU = 0.02
#: the body's shadow is judged first with about this many pixels across it, then the JUDGE_AGAIN best poses at
#: full resolution
JUDGE_PX, JUDGE_AGAIN = 40, 3
#: a fitted candidate looser than this (px) is checked against the pose solved from the balls alone
#: (:func:`_search`): the true pose fits the centres to 0.01-0.1 px; at 0.5 a turned pose 8 mm off in depth, which
#: fitted them to 0.44 px, was kept on 1 of 180 validation frames
SETTLED_PX = 0.2


def _fit(K: np.ndarray, T: np.ndarray, obj: np.ndarray, img: np.ndarray, start: np.ndarray) -> np.ndarray | None:
    """PnP of ``obj`` (n, 3) onto ``img`` (n, 2) from ``T``; None when it fails or leaves the trust region around
    ``start`` (the candidate as the network placed it): four points on four wrong blobs can often be fitted
    exactly by a pose far away in depth or turned, which no candidate near the network's answer is."""
    rvec = matrix_to_rodrigues(T[:3, :3]).reshape(3, 1)
    done, rvec, tvec = cv2.solvePnP(obj, img, K, None, rvec.copy(), T[:3, 3].reshape(3, 1).copy(),
                                    useExtrinsicGuess=True, flags=cv2.SOLVEPNP_ITERATIVE)
    if not done or not tvec[2, 0] > 0:
        return None
    out = transform_from_rvec(rvec, tvec)
    turn = np.degrees(rotation_angle_between(start[:3, :3], out[:3, :3]))
    if abs(out[2, 3] / start[2, 3] - 1) > TRUST_DEPTH or turn > TRUST_DEG:
        return None
    return out


def resolve(image: np.ndarray, K: np.ndarray, T: np.ndarray, fid: Fiducials, refine: bool = True,
            iterations: int = 3, body: Mesh | None = None, blobs: np.ndarray | None = None,
            precision_px: float | None = None) -> Reading:
    """The pose among ``T S`` (``S`` in ``fid.body_symmetries``, and their mirrors in depth where the body is
    point-symmetric: :func:`xray6d.model.geometry.view_poses`) whose fiducial centres fit dark blobs of their size in
    ``image`` best and, with ``refine``, that pose re-solved by PnP on the matched blob centres.

    ``T`` is any of those poses (what the whole-frame network predicts), tens of pixels and percent of depth off. Each candidate's projected centres are first aligned to the blobs by
    an image similarity (:func:`_align`), then fitted (match the nearest, PnP from the candidate, match again,
    ``iterations`` times): only the true one brings every centre onto a blob, because no rotation of the body maps
    the centres onto themselves. The winner has the most centres matched within 1.5 px of a blob, less half a point
    for each centre that lands in the image on no blob, then the smallest mean distance. A candidate with fewer than
    4 centres matched is judged where it lies, shifted only. Unless the winner fits 4 or more balls to under
    :data:`SETTLED_PX`, the pose is also solved from the balls alone (:func:`_search`) and the better of the two
    kept; a refined pose still that loose is fitted once more without its worst ball (:func:`_without_worst`).
    Where no pose fits four balls, with ``refine`` and the ``body`` mesh (``obj``, mm), the pose comes from three
    balls and the body's shadow (:func:`_from_body`) where that explains the image better than the candidate
    chosen. With no blob found ``T`` comes back unchanged (``matched`` 0).

    ``blobs`` (N, 2) source px, strongest first: centres found otherwise (the point network's,
    :mod:`xray6d.model.points`), used instead of reading the image's dark blobs; ``image`` then gives only its size
    (and the body's shadow, where ``body`` is given). ``precision_px``: how precise those centres are (source px),
    which sets the fits that end the search (:data:`DECISIVE_PX`) and that need no check against it
    (:data:`SETTLED_PX`), both set for the image's blobs (0.05 px); a fit to 1.5 times ``precision_px`` ends it.
    """
    decisive = DECISIVE_PX if precision_px is None else max(DECISIVE_PX, 1.5 * precision_px)
    settled = SETTLED_PX if precision_px is None else max(SETTLED_PX, 1.5 * precision_px)
    K = np.asarray(K, dtype=np.float64)
    T = np.asarray(T, dtype=np.float64)
    if not T[2, 3] > 0:
        return Reading(T, 0, float("inf"), 0, False)
    cands = []
    for S in fid.body_symmetries:
        c = T.copy()
        c[:3, :3] = T[:3, :3] @ S
        cands.append(c)
    if fid.point_symmetric:
        # A point-symmetric body's depth mirror casts the same shadow (model.geometry.view_poses): a network that
        # reads the body alone may have predicted it, so its members are candidates too, after the others.
        M = depth_mirror(T)
        for S in fid.body_symmetries:
            c = T.copy()
            c[:3, :3] = -(M @ T[:3, :3]) @ S
            cands.append(c)
    d_px = float(np.sqrt(K[0, 0] * K[1, 1])) * fid.diameter_mm / float(T[2, 3])
    proj = np.stack([project(K, c, fid.centres_mm) for c in cands])  # (S, M, 2)
    h, w = image.shape[:2]
    spread = float(np.ptp(proj[0], axis=0).max())
    lo = np.floor(proj.reshape(-1, 2).min(axis=0) - 3 * d_px - 0.5 * spread).astype(int)
    hi = np.ceil(proj.reshape(-1, 2).max(axis=0) + 3 * d_px + 0.5 * spread).astype(int)
    if blobs is None:
        blobs = dark_blobs(image, (max(0, lo[0]), max(0, lo[1]), min(w, hi[0]), min(h, hi[1])), d_px,
                           len(fid.centres_mm))
    blobs = np.asarray(blobs, dtype=np.float64).reshape(-1, 2)
    if not len(blobs):
        return Reading(T, 0, float("inf"), 0, False)
    blobs = blobs[:4 * len(fid.centres_mm)]
    gate = 0.75 * d_px

    def judge(p: np.ndarray, fitted: bool) -> tuple[tuple[float, float], int, float]:
        # A centre is explained by a blob within 1.5 px once fitted, within the gate before (two centres
        # overlapping in projection by the blob at their midpoint). One that falls in the image with no blob
        # there counts against the pose; one outside the image (an object cut by the frame's edge) says nothing.
        close, d = _explained(p, blobs, d_px, 1.5 if fitted else gate)
        seen = _in_view(p, d_px, w, h)
        residual = float(d[close].mean()) if close.any() else float("inf")
        return (int(close.sum()) - 0.5 * int((seen & ~close).sum()), -residual), int(close.sum()), residual

    if precision_px is not None:
        # Centres from a network are the balls and nothing else, and precise: solving the pose from them alone is
        # one search (8 ms), where fitting the candidates from a first stage whose rotation is ~30 deg off (beyond
        # the fits' trust region) tried all 48 and then searched anyway (52 ms a frame on the validation frames).
        found = _search(K, blobs, fid.centres_mm, T, d_px, gate)
        if found is not None:
            score, matched, residual = judge(project(K, found, fid.centres_mm), True)
            if score[0] >= 4 and residual < settled:
                k = int(np.argmax([np.trace(found[:3, :3].T @ c[:3, :3]) for c in cands]))
                return Reading(found if refine else cands[k], k, residual, matched, refine)
    best = None
    for k, c in enumerate(cands):
        # The network's error also turns the pattern out of the image plane, which no similarity undoes: the first
        # match is loose, the later ones, from a fitted pose, tight. Three pairs fit exactly and may bring the rest
        # within the next, tight match; a pose counts as fitted only on four or more.
        pose, p, fitted = c, _align(proj[k], blobs, 2 * gate), False
        for it in range(iterations):
            obj, img = _pairs(p, blobs, 2 * gate if it == 0 else gate, fid.centres_mm, d_px)
            if len(obj) < 3:
                break
            nxt = _fit(K, pose, obj, img, c)
            if nxt is None:
                break
            pose, p, fitted = nxt, project(K, nxt, fid.centres_mm), len(obj) >= 4
        # A fitted candidate must bring its centres within 1.5 px. One with too few blobs in view to fit (an
        # object cut by the frame's edge) is judged on its projection shifted, not scaled or turned, within the
        # gate: two balls fit any similarity exactly, so the network's scale and turn are all there is to go on.
        if not fitted:
            pose, p = c, _shift(proj[k], blobs, gate)
        score, matched, residual = judge(p, fitted)
        if best is None or score > best[0]:
            best = (score, k, pose, fitted, matched, residual)
        if fitted and matched == len(fid.centres_mm) and residual < decisive:
            break
    score, k, pose, fitted, matched, residual = best
    # Under near-orthographic viewing a pose mirrored in depth fits the balls to about a pixel; the true one fits
    # them to the blobs' own precision (0.05 px median), so anything looser is checked against the search.
    if not (fitted and score[0] >= 4 and residual < settled):
        found = _search(K, blobs, fid.centres_mm, T, d_px, gate)
        if found is not None:
            judged = judge(project(K, found, fid.centres_mm), True)
            if judged[0] > score:
                (score, matched, residual), pose, fitted = judged, found, True
                k = int(np.argmax([np.trace(pose[:3, :3].T @ c[:3, :3]) for c in cands]))
    if refine and not fitted and body is not None:
        found = _from_body(image, K, T, blobs, fid.centres_mm, d_px, body)
        if found is not None and found[1] < shadow_residual(image, K, cands[k], body, BODY_MU):
            pose = found[0]
            k = int(np.argmax([np.trace(pose[:3, :3].T @ c[:3, :3]) for c in cands]))
            return Reading(pose, k, found[2], 3, True, outline=True)
    if not refine or not fitted:
        return Reading(cands[k], k, residual, matched, False)
    if residual >= settled:
        pose = _without_worst(K, pose, blobs, fid.centres_mm, d_px, gate)
    return Reading(pose, k, residual, matched, True)


def _without_worst(K: np.ndarray, pose: np.ndarray, blobs: np.ndarray, centres: np.ndarray, d_px: float,
                   gate: float) -> np.ndarray:
    """``pose`` re-fitted without the one ball whose blob is off, where 5 or more are matched and the rest then
    fit to under half of :data:`SETTLED_PX` while it lies over 1 px from its blob; else ``pose`` unchanged.

    A ball whose disk straddles the body's edge in projection has its centroid pulled across the edge by up to
    2 px; fitted with the others it spreads that error over all of them (0.56 px mean, 3.6 mm of depth on one
    validation frame), without it the rest fit to 0.02 px."""
    obj, img = _pairs(project(K, pose, centres), blobs, gate, centres, d_px)
    if len(obj) < 5:
        return pose
    best = None
    for i in range(len(obj)):
        rest = np.arange(len(obj)) != i
        fit = _fit(K, pose, obj[rest], img[rest], pose)
        if fit is None:
            continue
        err = np.linalg.norm(project(K, fit, obj) - img, axis=1)
        spread = float(err[rest].mean())
        if spread < SETTLED_PX / 2 and err[i] > 1.0 and (best is None or spread < best[0]):
            best = (spread, fit)
    return pose if best is None else best[1]


def _search(K: np.ndarray, blobs: np.ndarray, centres: np.ndarray, T: np.ndarray, d_px: float, gate: float,
            top: int = 6) -> np.ndarray | None:
    """The pose from the balls alone, when no candidate near the network's rotation fits them to a fraction of a
    pixel: every 3 of the centres on every 3 of the ``top`` strongest blobs, solved by P3P, kept within the
    network's depth (:data:`SEARCH_DEPTH`) and a cube's width of its position, and judged on all the balls (two
    that overlap in projection by their shared blob). The network's translation is good long before its rotation
    is (measured: 2.5 mm and 8 % median, against 39 deg even modulo the body's symmetries, at half of a 60-minute
    budget). Returns the pose that explains 4 or more balls on as many blobs best, re-fitted on them, or None."""
    b = blobs[:top]
    if len(b) < 3 or len(centres) < 4:
        return None
    origin = project(K, T, np.zeros((1, 3)))[0]
    reach = float(np.ptp(project(K, T, centres), axis=0).max()) + 2 * d_px
    best = None
    for _, poses in _p3p(K, b, centres):
        for pose in poses:
            if abs(pose[2, 3] / T[2, 3] - 1) > SEARCH_DEPTH:
                continue
            if np.linalg.norm(project(K, pose, np.zeros((1, 3)))[0] - origin) > reach:
                continue
            p = project(K, pose, centres)
            close, d = _explained(p, blobs, d_px)
            # Two balls overlapping on one blob are one point to fit: on three blobs a P3P pose can lay two
            # centres on one of them and claim four balls (on frames cut by the edge, 100 mm off).
            if close.sum() < 4 or len(np.unique(_nearest(p[close], blobs)[0])) < 4:
                continue
            score = (int(close.sum()), -float(d[close].mean()))
            if best is None or score > best[0]:
                best = (score, pose)
        if best is not None and best[0][0] == len(centres) and -best[0][1] < DECISIVE_PX:
            break
    if best is None:
        return None
    pose = best[1]
    obj, img = _pairs(project(K, pose, centres), blobs, gate, centres, d_px)
    fitted = _fit(K, pose, obj, img, pose) if len(obj) >= 4 else None  # held near the solved pose
    return pose if fitted is None else fitted


def _from_body(image: np.ndarray, K: np.ndarray, T: np.ndarray, blobs: np.ndarray, centres: np.ndarray,
               d_px: float, body: Mesh) -> tuple[np.ndarray, float, float] | None:
    """The pose from three balls where no more can be fitted (an object cut by the frame's edge): every 3 of the
    centres on every 3 of the :data:`BODY_BLOBS` strongest blobs, solved by P3P, within :data:`BODY_DEPTH` of the
    network's depth and :data:`BODY_REACH` of its position, putting at most :data:`BODY_MISSING` ball in the image
    where there is no blob; the one whose body (``body`` (mesh, mm in ``obj``), its shadow modelled as registration
    models it, :func:`xray6d.model.register.shadow_residual`) explains the image best. Three balls allow up to 4 poses for each
    assignment, and 4-22 survive on such frames; the body's outline, which alone has 24 equal poses, tells them
    apart. Returns (pose (4, 4), its shadow's residual, mean distance (px) of the three balls to their blobs) or
    None.

    Measured on the 180 validation frames of a 20-minute cube model (``eval-pose``): it chose the pose on 6
    frames with three blobs found, 118-577 mm ADD before; 5 came within 0.1d (0.02-2.9 mm), one to 24 mm, where
    a blob was pulled off its ball. ADD 0.1d went from 94.4 to 97.2 %, 1 mm from 92.8 to 95.0 %."""
    b = blobs[:BODY_BLOBS]
    if len(b) < 3 or len(centres) < 3:
        return None
    h, w = image.shape[:2]
    width = np.sqrt(K[0, 0] * K[1, 1]) * float(np.ptp(body.vertices, axis=0).max()) / T[2, 3]
    centre = project(K, T, np.zeros((1, 3)))[0]
    # Judged first on the image reduced f times to about JUDGE_PX across the body (the mean of each f x f block,
    # so that the reduced K maps centres as u' = (u + 0.5) / f - 0.5), the few best again at full resolution.
    f = max(1, int(width // JUDGE_PX))
    small = image
    if f > 1:
        small = cv2.resize(image[:h - h % f, :w - w % f], (w // f, h // f), interpolation=cv2.INTER_AREA)
    K_small = np.array([[1 / f, 0, 0.5 / f - 0.5], [0, 1 / f, 0.5 / f - 0.5], [0, 0, 1]]) @ K
    tried: list[tuple[float, np.ndarray, float]] = []
    seen_keys: list[np.ndarray] = []
    for perm, poses in _p3p(K, b, centres):
        for pose in poses:
            if abs(np.log(pose[2, 3] / T[2, 3])) > BODY_DEPTH:
                continue
            if np.linalg.norm(project(K, pose, np.zeros((1, 3)))[0] - centre) > BODY_REACH * width:
                continue
            p = project(K, pose, centres)
            close, d = _explained(p, blobs, d_px)
            if int((_in_view(p, d_px, w, h) & ~close).sum()) > BODY_MISSING:
                continue
            # Other triples of the same balls give the same pose again; its shadow is judged once.
            key = np.r_[pose[:3, :3].ravel(), pose[:3, 3] / 500.0]  # 1e-3 of rotation, 0.5 mm
            if seen_keys and np.abs(np.asarray(seen_keys) - key).max(axis=1).min() < 1e-3:
                continue
            seen_keys.append(key)
            tried.append((shadow_residual(small, K_small, pose, body, BODY_MU), pose, float(d[list(perm)].mean())))
    if not tried:
        return None
    tried.sort(key=lambda t: t[0])
    judged = [(shadow_residual(image, K, q, body, BODY_MU), q, e) for _, q, e in tried[:JUDGE_AGAIN]]
    r, pose, e = min(judged, key=lambda t: t[0])
    return pose, r, e


def _p3p(K: np.ndarray, blobs: np.ndarray, centres: np.ndarray):
    """Every 3 of ``centres`` (M, 3) on every 3 of ``blobs`` (N, 2), solved by P3P: per assignment, the ordered
    centres' indices and the poses (4, 4) in front of the source that send them onto those blobs (up to 4)."""
    for sub in combinations(range(len(blobs)), 3):
        img = np.ascontiguousarray(blobs[list(sub)], dtype=np.float64)
        for perm in permutations(range(len(centres)), 3):
            obj = np.ascontiguousarray(centres[list(perm)], dtype=np.float64)
            n, rvecs, tvecs = cv2.solveP3P(obj, img, K, None, flags=cv2.SOLVEPNP_P3P)
            poses = []
            for rvec, tvec in zip(rvecs[:n], tvecs[:n]):
                if tvec[2, 0] > 0:
                    poses.append(transform_from_rvec(rvec, tvec))
            yield perm, poses


def _in_view(p: np.ndarray, d_px: float, w: int, h: int) -> np.ndarray:
    """Per projected centre (M, 2), whether its ball lies wholly inside a ``w`` x ``h`` image."""
    return np.all((p >= d_px / 2) & (p <= np.array([w, h]) - 1 - d_px / 2), axis=1)
