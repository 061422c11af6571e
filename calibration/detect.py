"""Finding calibration targets in optical frames: the circle plate, the ChArUco board, the dome's cylinder ends.

Each detector returns pixel coordinates in the distorted image (OpenCV convention, pixel centres at integers) and
never raises on a frame where nothing is found: it returns None or an empty array and says why.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from xray6d.calibration.charuco import BoardSpec
from xray6d.calibration.targets import CirclePlate


@dataclass(frozen=True)
class GridDetection:
    """``image_points`` (N, 2) in the order of the target's object points, or None with ``status`` saying why:
    ``found``, ``not_found`` or ``flipped`` (found in mirrored order, which no real view of the front can give)."""

    status: str
    image_points: np.ndarray | None = None
    object_points: np.ndarray | None = None


def _handedness(object_xy: np.ndarray, image_xy: np.ndarray) -> float:
    """Sign of the image-plane orientation of the target's x and y axes: positive for a view of its front (the
    target's z pointing away from the camera), negative for a mirrored ordering."""
    H, _ = cv2.findHomography(object_xy, image_xy, 0)
    if H is None:
        return 0.0
    c = object_xy.mean(0)
    w = H[2] @ [c[0], c[1], 1.0]
    u = H[:2] @ [c[0], c[1], 1.0] / w
    J = (H[:2, :2] - np.outer(u, H[2, :2])) / w
    return float(np.linalg.det(J))


def _blob_detector(image_shape: tuple[int, int], area: tuple[float, float] | None = None) -> cv2.SimpleBlobDetector:
    p = cv2.SimpleBlobDetector_Params()
    p.minArea, p.maxArea = area if area is not None else (30, 0.02 * image_shape[0] * image_shape[1])
    p.minDistBetweenBlobs = 5
    p.filterByConvexity = True
    p.minConvexity = 0.85
    p.filterByInertia = True
    p.minInertiaRatio = 0.2
    # Black board squares and marker bits are blobs too; a square's circularity is pi/4 (0.785), a circle's 1 (an ellipse
    # seen at 60 deg still ~0.9).
    p.filterByCircularity = True
    p.minCircularity = 0.8
    return cv2.SimpleBlobDetector_create(p)


def _refine_centres(gray: np.ndarray, centres: np.ndarray, dark: bool, plane: bool | None = None) -> np.ndarray:
    """Intensity-weighted centroids of each blob in a window around its first estimate (blob detector centres are
    thresholded moments, ~0.05 px off; the weighted centroid of the blurred disc is unbiased up to perspective).

    ``plane`` (default: ``dark``): the background is a plane through the ring around the blob and the contrast is
    relative to it, for printed circles on paper under uneven light; otherwise the ring's median, for bright ends
    whose ring holds the dark foam and the cylinder's own side, which a plane would follow."""
    plane = dark if plane is None else plane
    img = gray.astype(np.float64)
    out = centres.copy()
    h, w = img.shape
    for k in range(len(centres)):
        # Printed circles: the weights reach 3 px past the edge at least, where a small blurred disk still has
        # ink, and the window follows the centre four times (a cut-off tail pulls it towards the first estimate).
        # Bright ends keep the measured window of the dome calibration.
        for _ in range(4 if plane else 2):
            r = _blob_radius(img, out[k], dark)
            if r is None:
                break
            inner = max(r * 1.35, r + 3.0) if plane else r * 1.35
            half = int(np.ceil(inner + r * 0.25)) + 2
            x0, y0 = int(round(out[k, 0])) - half, int(round(out[k, 1])) - half
            x1, y1 = x0 + 2 * half + 1, y0 + 2 * half + 1
            if x0 < 0 or y0 < 0 or x1 > w or y1 > h:
                break
            win = img[y0:y1, x0:x1]
            yy, xx = np.mgrid[y0:y1, x0:x1]
            ring = np.hypot(xx - out[k, 0], yy - out[k, 1])
            # The background as a plane through the ring around the blob, and the blob's contrast relative to it:
            # vignetting and uneven light scale the paper and the ink alike, and a constant background leaves a
            # gradient inside the window that pulls every centroid towards the brighter side -- radially, from
            # the image centre, which reads as a focal length ~0.01 % short.
            sel = (ring > inner) & (ring <= inner + r * 0.25 + 1)
            if plane:
                A = np.c_[np.ones(sel.sum()), xx[sel] - out[k, 0], yy[sel] - out[k, 1]]
                coef = np.linalg.lstsq(A, win[sel], rcond=None)[0]
                bg = coef[0] + coef[1] * (xx - out[k, 0]) + coef[2] * (yy - out[k, 1])
                fg = (win - bg if not dark else bg - win) / np.maximum(bg, 1.0)
            else:
                bg = np.median(win[sel])
                fg = win - bg if not dark else bg - win
            wgt = np.clip(fg, 0, None) * (ring <= inner)
            s = wgt.sum()
            if s <= 0:
                break
            out[k] = [(wgt * xx).sum() / s, (wgt * yy).sum() / s]
    return out


def _blob_radius(img: np.ndarray, c: np.ndarray, dark: bool, max_r: int = 60) -> float | None:
    """Radius (px) of the blob around ``c``: where the mean profile along 8 directions crosses half contrast."""
    angles = np.linspace(0, 2 * np.pi, 16, endpoint=False)
    rs = np.arange(0, max_r, 0.5)
    xs = c[0] + np.outer(np.cos(angles), rs)
    ys = c[1] + np.outer(np.sin(angles), rs)
    h, w = img.shape
    if xs.min() < 0 or ys.min() < 0 or xs.max() > w - 1 or ys.max() > h - 1:
        rs = rs[: int(min(c[0], c[1], w - 1 - c[0], h - 1 - c[1]) / 0.5)]
        if len(rs) < 6:
            return None
        xs, ys = xs[:, : len(rs)], ys[:, : len(rs)]
    prof = cv2.remap(img.astype(np.float32), xs.astype(np.float32), ys.astype(np.float32), cv2.INTER_LINEAR)
    prof = np.median(prof, axis=0)
    if dark:
        prof = -prof
    inside, outside = prof[0], np.median(prof[len(prof) // 2:])
    half = (inside + outside) / 2
    below = np.nonzero(prof < half)[0]
    if inside <= outside or len(below) == 0:
        return None
    return float(rs[below[0]])


def detect_circle_grid(gray: np.ndarray, plate: CirclePlate, refine: bool = True) -> GridDetection:
    """The plate's circle centres in a frame, in :attr:`CirclePlate.object_points` order."""
    flags = cv2.CALIB_CB_ASYMMETRIC_GRID
    detector = _blob_detector(gray.shape)
    found, centres = cv2.findCirclesGrid(gray, plate.pattern_size, flags=flags, blobDetector=detector)
    if not found:
        # Other dark round blobs (marker bits, a cut board square) confuse the grid search: keep only blobs of the
        # size most of the plate's circles share, and search again.
        sizes = np.array([k.size for k in detector.detect(gray)])
        n = len(plate.object_points)
        if len(sizes) >= n:
            counts = [np.sum((sizes >= 0.75 * sz) & (sizes <= 1.33 * sz)) for sz in sizes]
            best = sizes[int(np.argmax(counts))]
            if max(counts) >= n:
                lo, hi = np.pi / 4 * (0.7 * best) ** 2, np.pi / 4 * (1.45 * best) ** 2
                found, centres = cv2.findCirclesGrid(gray, plate.pattern_size, flags=flags,
                                                     blobDetector=_blob_detector(gray.shape, (lo, hi)))
        if not found and max(counts) >= n:
            # A plate near a wide lens's corner bends its rows more than the grid search's neighbourhood rule
            # allows; clustering the blobs into the grid first finds half of those (measured on a 1920x1080 lens
            # with k1 = -0.3), and the handedness and outlier checks below still judge what it returns.
            found, centres = cv2.findCirclesGrid(gray, plate.pattern_size, flags=flags | cv2.CALIB_CB_CLUSTERING,
                                                 blobDetector=_blob_detector(gray.shape, (lo, hi)))
    if not found or centres is None or len(centres) != len(plate.object_points):
        return GridDetection("not_found")
    uv = np.asarray(centres, dtype=np.float64).reshape(-1, 2)
    if _handedness(plate.object_points[:, :2], uv) <= 0:
        return GridDetection("flipped")
    if refine:
        uv = _refine_centres(gray, uv, dark=True)
    return GridDetection("found", uv, plate.object_points)


def charuco_detector(board: BoardSpec, K: np.ndarray | None = None, dist: np.ndarray | None = None):
    """The toolkit's one ChArUco detector (``cv2.aruco.CharucoDetector``), for camera calibration and labeling.

    With a calibrated camera (``K`` (3, 3), ``dist`` in OpenCV order) the corners are interpolated from the markers
    through its model, which is more exact than a homography on a distorted image; without, by homography.
    """
    params = cv2.aruco.CharucoParameters()
    if K is not None:
        params.cameraMatrix = np.asarray(K, dtype=np.float64)
        params.distCoeffs = np.asarray(dist if dist is not None else np.zeros(5), dtype=np.float64)
    markers = cv2.aruco.DetectorParameters()
    # Two adaptive-threshold windows (7 and 21 px) instead of OpenCV's three (3, 13, 23): measured on 150
    # simulated lab frames, as many corners (9957 against 9950) in 7.7 ms instead of 11.6 ms.
    markers.adaptiveThreshWinSizeMin, markers.adaptiveThreshWinSizeMax = 7, 21
    markers.adaptiveThreshWinSizeStep = 14
    return cv2.aruco.CharucoDetector(board.cv_board, params, markers)


def charuco_corners(detector, gray: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(image points (N, 2) px, corner ids (N,)) that ``detector`` (:func:`charuco_detector`) finds in ``gray``;
    empty arrays when the board is not found."""
    corners, ids, _, _ = detector.detectBoard(gray)
    if corners is None or ids is None or len(ids) == 0:
        return np.zeros((0, 2)), np.zeros(0, int)
    return np.asarray(corners, np.float64).reshape(-1, 2), np.asarray(ids).reshape(-1)


def detect_charuco(gray: np.ndarray, board: BoardSpec, min_corners: int = 12) -> GridDetection:
    """ChArUco corners of the board (sub-pixel, :func:`charuco_detector` without a camera model yet) with their
    board-frame points."""
    uv, ids = charuco_corners(charuco_detector(board), gray)
    if len(ids) < min_corners:
        return GridDetection("not_found")
    return GridDetection("found", uv, board.corners_board[ids])


def detect_bright_ends(gray: np.ndarray, min_area: float = 12, max_area: float = 2000,
                       min_circularity: float = 0.75) -> np.ndarray:
    """Centres (N, 2) of small bright round blobs that sit on a dark surround: the white cylinder ends of a dome
    in black foam. Board squares and marker bits are rejected by size, roundness and the dark ring around each."""
    img = gray.astype(np.float32)
    dark_level = np.percentile(img, 2)
    bright_level = np.percentile(img, 99.9)
    thr = 0.5 * (dark_level + bright_level)
    mask = (img > thr).astype(np.uint8)
    n, labels, stats, cents = cv2.connectedComponentsWithStats(mask, connectivity=8)
    keep = []
    for k in range(1, n):
        area = stats[k, cv2.CC_STAT_AREA]
        bw, bh = stats[k, cv2.CC_STAT_WIDTH], stats[k, cv2.CC_STAT_HEIGHT]
        if not min_area <= area <= max_area:
            continue
        # an ellipse fills pi/4 of its bounding box; squares and bit clusters fill more, ragged shapes less
        fill = area / float(bw * bh)
        if not 0.6 <= fill <= 0.9:
            continue
        comp = (labels[stats[k, 1]:stats[k, 1] + bh, stats[k, 0]:stats[k, 0] + bw] == k).astype(np.uint8)
        contours, _ = cv2.findContours(comp, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
        perim = cv2.arcLength(contours[0], True)
        if perim <= 0 or 4 * np.pi * area / perim ** 2 < min_circularity:
            continue
        r = np.sqrt(area / np.pi)
        cx, cy = cents[k]
        ang = np.linspace(0, 2 * np.pi, 32, endpoint=False)
        rr = 2.2 * r + 2.0
        xs, ys = cx + rr * np.cos(ang), cy + rr * np.sin(ang)
        if xs.min() < 0 or ys.min() < 0 or xs.max() > img.shape[1] - 1 or ys.max() > img.shape[0] - 1:
            continue
        ring = img[np.round(ys).astype(int), np.round(xs).astype(int)]
        if np.mean(ring < thr - 0.25 * (bright_level - dark_level)) < 0.95:
            continue  # not surrounded by foam
        xs, ys = cx + 3.5 * rr * np.cos(ang), cy + 3.5 * rr * np.sin(ang)
        inside = (xs >= 0) & (ys >= 0) & (xs <= img.shape[1] - 1) & (ys <= img.shape[0] - 1)
        far = img[np.round(ys[inside]).astype(int), np.round(xs[inside]).astype(int)]
        if len(far) and np.mean(far > thr) > 0.3:
            continue  # white paper close around: a marker bit on the board, not an end on the dome
        keep.append((cx, cy))
    if not keep:
        return np.zeros((0, 2))
    return _refine_centres(gray, np.array(keep, dtype=np.float64), dark=False)
