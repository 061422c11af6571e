"""The board's pose in one optical frame: ChArUco corners with the calibrated camera, corners the instrument hides or
blurs dropped, PnP with RANSAC and refinement, and the quality gates a label must pass (DESIGN §2, §8).

Nothing here knows the truth: the camera comes from ``camera.yaml``, the instrument's place on the board from the
plan, and the expected pose (for the plausibility gate) from the C-arm's read-back state and the lab fixture.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from xray6d.calibration.camera import CameraModel
from xray6d.calibration.charuco import BoardSpec
from xray6d.calibration.detect import charuco_corners, charuco_detector
from xray6d.calibration.frames import invert_transform, transform_from_rvec, transform_points
from xray6d.calibration.rotations import rotation_angle_between


@dataclass(frozen=True)
class Gates:
    """What a frame must pass to be labeled. ``min_corners``: ChArUco corners left for the final PnP;
    ``max_rms_px``: their reprojection RMS; ``ransac_px``: the RANSAC inlier threshold; ``occluder_margin_px``:
    corners this close to the instrument's predicted outline are dropped (a translucent cube shifts the corners
    seen through it by up to ~10 px); ``max_sigma_mm``: the label's predicted error, mm ADD 1-sigma, with this
    view's and every calibration's uncertainty propagated (:mod:`xray6d.labeling.uncertainty`; a small, far or
    steep board places the instrument worse), applied by ``label_frame``;
    ``max_state_mm`` / ``max_state_deg``: how far the board pose may be from the one the C-arm's read-back state
    predicts (a wrong detection, a moved board, a wrong calibration);
    ``distance_mm``: the range of board distances from the camera that is plausible at all."""

    min_corners: int = 20
    max_rms_px: float = 0.5
    ransac_px: float = 2.0
    occluder_margin_px: float = 8.0
    max_state_mm: float = 20.0
    max_state_deg: float = 3.0
    max_sigma_mm: float = 0.1
    distance_mm: tuple[float, float] = (100.0, 3000.0)


@dataclass
class BoardPose:
    """``status``: ``ok`` or the reason the frame is left out; ``T_cam_from_board`` (4, 4) mm when ok."""

    status: str
    T_cam_from_board: np.ndarray | None = None
    corners_found: int = 0
    corners_dropped: int = 0
    corners_used: int = 0
    rms_px: float | None = None
    state_dev_mm: float | None = None
    state_dev_deg: float | None = None
    detected: tuple[np.ndarray, np.ndarray] | None = None  # (ids (n,), px (n, 2)): every corner found
    used: tuple[np.ndarray, np.ndarray] | None = None  # the corners the final pose rests on

    def record(self) -> dict:
        out = {"status": self.status, "corners_found": self.corners_found, "corners_dropped": self.corners_dropped,
               "corners_used": self.corners_used}
        for k in ("rms_px", "state_dev_mm", "state_dev_deg"):
            v = getattr(self, k)
            if v is not None:
                out[k] = round(float(v), 6)
        return out


class BoardDetector:
    """ChArUco detection with the calibrated camera (:func:`xray6d.calibration.detect.charuco_detector`)."""

    def __init__(self, board: BoardSpec, camera: CameraModel):
        self.board = board
        self.camera = camera
        self._detector = charuco_detector(board, camera.K, camera.detector_dist)

    def corners(self, gray: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(image points (N, 2) distorted px, corner ids (N,)); empty arrays when the board is not found."""
        return charuco_corners(self._detector, gray)


def _pnp(obj: np.ndarray, img: np.ndarray, camera: CameraModel, ransac_px: float, floor_px: float = 0.25):
    """(T_cam_from_board, inlier index): RANSAC over AP3P minimal samples, SQPNP on the inliers, then
    Levenberg-Marquardt, and again without the corners whose residual exceeds 4 robust sigmas (at least
    ``floor_px``). SQPNP or IPPE as RANSAC's sample solver lose planar boards now and then (6 inliers of 76 on a
    clean view, measured with OpenCV 5.1); AP3P does not, and SQPNP is exact once the inliers are known. The second
    cut removes what RANSAC's pixel threshold lets through: corners refined a pixel or two off beside the instrument
    or in the far, foreshortened rows of a steep view."""
    # A fisheye's pixels go to OpenCV's pinhole solvers as a distortion-free pinhole of the same K would see them.
    img = camera.pnp_points(img)
    K, dist = camera.pnp_K_dist
    ok, rvec, tvec, inl = cv2.solvePnPRansac(obj, img, K, dist, iterationsCount=200,
                                             reprojectionError=ransac_px, confidence=0.999,
                                             flags=cv2.SOLVEPNP_AP3P)
    if not ok or inl is None or len(inl) < 6:
        return None, None
    inl = inl.ravel()
    ok, rvec, tvec = cv2.solvePnP(obj[inl], img[inl], K, dist, flags=cv2.SOLVEPNP_SQPNP)
    if not ok:
        return None, None
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-12)
    for _ in range(3):
        rvec, tvec = cv2.solvePnPRefineLM(obj[inl], img[inl], K, dist, rvec, tvec, crit)
        r = np.linalg.norm(cv2.projectPoints(obj, rvec, tvec, K, dist)[0].reshape(-1, 2) - img, axis=1)
        cut = max(floor_px, 4 * 1.4826 * float(np.median(r[inl])))
        keep = np.flatnonzero(r < cut)
        if len(keep) < 6 or np.array_equal(keep, inl):
            break
        inl = keep
    return transform_from_rvec(rvec, tvec), inl


def _rms(T: np.ndarray, obj: np.ndarray, img: np.ndarray, camera: CameraModel) -> np.ndarray:
    return np.linalg.norm(camera.project_from(T, obj) - img, axis=1)


def _outline(camera: CameraModel, T_cam_from_obj: np.ndarray, hull_obj: np.ndarray) -> np.ndarray | None:
    """The instrument's projected convex outline (M, 2) px, or None when it lies behind the camera."""
    P = transform_points(T_cam_from_obj, hull_obj)
    if np.any(P[:, 2] <= 1.0):
        return None
    uv = camera.project_from(np.eye(4), P).astype(np.float32)
    return cv2.convexHull(uv).reshape(-1, 2)


def board_pose(gray: np.ndarray | None, detector: BoardDetector, occluders: list[tuple[np.ndarray, np.ndarray]],
               gates: Gates, expected_T_cam_from_board: np.ndarray | None = None, *,
               corners_board: np.ndarray | None = None,
               detected: tuple[np.ndarray, np.ndarray] | None = None) -> BoardPose:
    """The board pose in one optical frame ``gray`` (h, w) uint8.

    ``occluders``: (hull points (M, 3) in ``obj`` mm, ``T_board_from_obj`` (4, 4)) per instrument on the board;
    ``expected_T_cam_from_board``: the pose the C-arm's read-back state predicts, for the plausibility gate (None:
    not checked); ``corners_board``: the corners' 3D points (N, 3) in ``board`` (default: the flat board; a
    :class:`xray6d.labeling.shape.BoardShape` gives them at their heights); ``detected``: corners found before (ids, px),
    instead of detecting them in ``gray``.
    """
    cam, board = detector.camera, detector.board
    ids, img = detected if detected is not None else detector.corners(gray)[::-1]
    res = BoardPose("board_not_found", corners_found=len(ids), detected=(ids, img))
    if len(ids) < max(gates.min_corners, 6):
        res.status = f"board not found ({len(ids)} ChArUco corners, {gates.min_corners} needed)"
        return res
    obj = (board.corners_board if corners_board is None else corners_board)[ids]
    T0, inl = _pnp(obj, img, cam, gates.ransac_px)
    if T0 is None:
        res.status = "no consistent board pose (PnP RANSAC failed)"
        return res
    # Drop corners the instrument covers or borders, as predicted from the first pose: under a translucent cube
    # they are found, but displaced by refraction and by its edges.
    keep = np.ones(len(ids), bool)
    for hull, T_board_from_obj in occluders:
        poly = _outline(cam, T0 @ T_board_from_obj, hull)
        if poly is None:
            continue
        for i, p in enumerate(img):
            if cv2.pointPolygonTest(poly, (float(p[0]), float(p[1])), True) > -gates.occluder_margin_px:
                keep[i] = False
    res.corners_dropped = int((~keep).sum())
    if keep.sum() < gates.min_corners:
        res.status = f"too few corners clear of the instrument ({int(keep.sum())}, {gates.min_corners} needed)"
        return res
    T, inl = _pnp(obj[keep], img[keep], cam, gates.ransac_px)
    if T is None:
        res.status = "no consistent board pose after dropping occluded corners"
        return res
    res.corners_used = len(inl)
    res.used = (ids[keep][inl], img[keep][inl])
    if len(inl) < gates.min_corners:
        res.status = f"too few PnP inliers ({len(inl)}, {gates.min_corners} needed)"
        return res
    res.rms_px = float(np.sqrt(np.mean(_rms(T, obj[keep][inl], img[keep][inl], cam) ** 2)))
    res.T_cam_from_board = T
    if res.rms_px > gates.max_rms_px:
        res.status = f"board reprojection RMS {res.rms_px:.3f} px exceeds {gates.max_rms_px} px"
        return res
    dist = float(np.linalg.norm(T[:3, 3]))
    if not gates.distance_mm[0] <= dist <= gates.distance_mm[1] or T[2, 2] <= 0:
        res.status = (f"implausible board pose ({dist:.0f} mm from the camera, "
                      f"{'facing' if T[2, 2] > 0 else 'facing away from'} it)")
        return res
    if expected_T_cam_from_board is not None:
        D = invert_transform(expected_T_cam_from_board) @ T
        # Measured at the board's centre, where the instrument lies, not at its corner origin.
        centre = np.r_[np.array(board.size_mm) / 2, 0.0]
        res.state_dev_mm = float(np.linalg.norm(transform_points(D, centre[None])[0] - centre))
        res.state_dev_deg = float(np.degrees(rotation_angle_between(np.eye(3), D[:3, :3])))
        if res.state_dev_mm > gates.max_state_mm or res.state_dev_deg > gates.max_state_deg:
            res.status = (f"board pose is {res.state_dev_mm:.1f} mm / {res.state_dev_deg:.2f} deg from what the "
                          f"C-arm's read-back state predicts (gate {gates.max_state_mm} mm / {gates.max_state_deg} deg)")
            return res
    res.status = "ok"
    return res
