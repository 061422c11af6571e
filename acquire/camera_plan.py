"""A circle-plate plan made for one lab's camera (``acquire camera-plan``): views that reach every part of its image.

A lens model is only measured where it has points. The bundled plate plan was laid out for the bundled camera; on a
wider camera it leaves the image's corners empty, and the fitted distortion, extrapolated there, can be pixels (on a
strong lens hundreds of pixels) off. This plan is computed from the lab file's camera and mounting, the nominal
values a lab has before any calibration:

- the C-arm rests at one state; the plate stands ``stand_mm`` above the board where the camera's optical axis meets
  that height, its long side along the image's long side;
- each placement is one tilt of the plate about its centre, relative to facing the camera: level, then ``tilt_deg``
  towards ``directions`` directions in the image (four: the diagonals, each towards a corner), the operator
  placing the plate once per tilt;
- the table carries it to a grid of image targets, corners and edges included: for each target the table offset
  that puts the plate's centre on the target's ray. A target at the border is pulled in until the whole plate, at
  that tilt, lies ``margin_px`` inside the image (the margin absorbs a nominal camera and mounting a few percent and
  degrees off). A tilt visits only the targets where the plate faces the camera within ``max_obliquity_deg``, so
  that its circles stay readable: a corner is reached by the tilts that lean towards it.

Everything is projected through the nominal camera, so the plan's coverage figures are predictions; ``calibrate
camera`` measures the real coverage from the points it finds.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from xray6d.calibration.camera import CameraModel
from xray6d.calibration.coverage import cell_grid, cells_for, corner_regions
from xray6d.calibration.frames import make_transform, transform_points
from xray6d.calibration.lab import Lab
from xray6d.calibration.rotations import euler_to_matrix, matrix_to_euler, rodrigues_to_matrix
from xray6d.calibration.targets import CirclePlate
from xray6d.hardware.state import RigState, axis_ranges


@dataclass(frozen=True)
class CameraPlan:
    """The generated plan (``plan``, a dict ready for YAML; ``tilts`` names each placement's tilt) and what it
    predicts through the nominal camera: ``views``, ``coverage`` (share of the image's cells, as ``camera.yaml``
    counts them, that a plate footprint reaches), ``corners`` (of the four corner regions, each 10 % x 10 % of the
    image, how many are reached) and ``clamped`` (targets the table's range could not reach)."""

    plan: dict
    tilts: list[str]
    views: int
    coverage: float
    corners: int
    clamped: int
    fill: float  # the level plate's extent at the image centre, as a share of the image's width or height


def _footprint(camera: CameraModel, T_cam_from_obj: np.ndarray, plate: CirclePlate) -> np.ndarray | None:
    """(N, 2) px of the plate's circle rims (each circle as 8 rim points), or None when any is behind the camera."""
    r = plate.spec.diameter_mm / 2
    a = np.linspace(0, 2 * np.pi, 8, endpoint=False)
    rim = (plate.object_points[:, None, :] + r * np.stack([np.cos(a), np.sin(a), 0 * a], 1)[None]).reshape(-1, 3)
    p = transform_points(T_cam_from_obj, rim)
    if np.any(p[:, 2] <= 1.0):
        return None
    return camera.project(p)


def camera_plan(lab: Lab, plate: CirclePlate, *, lab_ref: str, object_ref: str, sid_mm: float = 1115.0,
                tz_mm: float = 700.0, stand_mm: float = 60.0, tilt_deg: float = 25.0, directions: int = 4,
                targets: tuple[int, int] | None = None, margin_px: float | None = None,
                max_obliquity_deg: float = 50.0, seed: int = 11, name: str = "calib_camera") -> CameraPlan:
    """The plan for ``lab``'s camera (its ``camera`` block: size, focal length and distortion as nominal) on its
    mounting. ``targets`` (nx, ny): image targets across and down (default: enough that neighbouring footprints
    overlap); ``margin_px`` default 4 % of the image's short side. Units: mm, degrees, pixels."""
    cam = lab.camera
    w, h = cam.image_size
    margin = 0.04 * min(w, h) if margin_px is None else float(margin_px)
    carm = lab.carm
    state = RigState(rx=0.0, ry=0.0, rz=0.0, sid=sid_mm, fov=carm.fov_diagonal_mm.max, tx=0.0, ty=0.0, tz=tz_mm)
    ranges = axis_ranges(carm)
    T_cam_from_det = lab.T_det_from_cam.inverse().matrix
    T_cam_from_iso = T_cam_from_det @ carm.T_det_from_iso(state).matrix
    T_iso_from_board0 = carm.T_iso_from_table(0.0, 0.0, tz_mm).matrix @ lab.T_table_from_board.matrix
    T_cam_from_board0 = T_cam_from_iso @ T_iso_from_board0
    R_board_from_cam = T_cam_from_board0[:3, :3].T
    cam_in_board = -R_board_from_cam @ T_cam_from_board0[:3, 3]
    # The plate's centre: on the optical axis, stand_mm off the board on the camera's side.
    up = np.sign(cam_in_board[2]) or -1.0
    axis = R_board_from_cam[:, 2]
    lam = (up * stand_mm - cam_in_board[2]) / axis[2]
    centre_board = cam_in_board + lam * axis
    centre_obj = plate.object_points.mean(0)
    # Level: facing the camera, the plate's long side (its y, across the rows) along the image's long side.
    R_cam_from_plate0 = euler_to_matrix(np.radians([0.0, 0.0, -90.0 if w >= h else 0.0]), "xyz")
    tilts = [np.eye(3)]
    # With four directions, the diagonals: each leans towards one corner of the image.
    step = 360.0 / directions
    start = 45.0 if directions == 4 else 0.0
    for phi in np.radians(start + step * np.arange(directions)):
        tilts.append(rodrigues_to_matrix(np.radians(tilt_deg) * np.array([-np.sin(phi), np.cos(phi), 0.0])))
    # Table offsets move the board along the iso frame's x and y (the C-arm at rest angles).
    A = T_cam_from_iso[:3, :3][:, :2]
    c0 = T_cam_from_board0[:3, :3] @ centre_board + T_cam_from_board0[:3, 3]

    def table_for(target_px: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(tx, ty) putting the plate's centre on the ray of ``target_px``, and where the centre then is (cam)."""
        xy = cam.undistort_points(target_px[None])[0]
        d = np.r_[xy, 1.0]
        lam_t = np.linalg.solve(np.c_[d, -A], c0)
        t = lam_t[1:]
        return t, c0 + A @ t

    def pose(R_cam_from_plate: np.ndarray, centre_cam: np.ndarray) -> np.ndarray:
        """T_cam_from_obj of the plate turned by ``R_cam_from_plate`` about its centre, which lies at ``centre_cam``."""
        return make_transform(R_cam_from_plate, centre_cam - R_cam_from_plate @ centre_obj)

    level_fp = _footprint(cam, pose(R_cam_from_plate0, c0), plate)
    if level_fp is None:
        raise ValueError("the plate at the camera's optical axis is behind the camera: check the lab's mounting")
    fw, fh = np.ptp(level_fp, axis=0)
    if targets is None:
        nx = max(2, int(np.ceil((w - 2 * margin - fw) / (0.75 * fw))) + 1)
        ny = max(2, int(np.ceil((h - 2 * margin - fh) / (0.75 * fh))) + 1)
    else:
        nx, ny = targets
    gx = np.linspace(0.0, 1.0, nx)
    gy = np.linspace(0.0, 1.0, ny)
    far = np.array([w, h]) - 1 - margin
    placements, tilt_names, views, footprints, clamped = [], [], 0, [], 0
    for k, R_tilt in enumerate(tilts):
        R_cam_from_plate = R_tilt @ R_cam_from_plate0
        points, seen = [], set()
        for fy in gy:
            for fx in gx:
                # Start at the target (the border itself at the ends) and pull in until the plate lies inside.
                target = np.array([fx * (w - 1), fy * (h - 1)])
                ok = False
                for _ in range(40):
                    t, c = table_for(target)
                    fp = _footprint(cam, pose(R_cam_from_plate, c), plate)
                    if fp is None:
                        break
                    lo, hi = fp.min(0), fp.max(0)
                    # Inside: pull in where the plate overflows. At the border: also push out to the margin, so
                    # that a plate that shrank on its way in (farther from the camera) still reaches the edge.
                    shift = np.maximum(margin - lo, 0) - np.maximum(hi - far, 0)
                    for a, f in enumerate((fx, fy)):
                        if f == 0.0:
                            shift[a] = margin - lo[a]
                        elif f == 1.0:
                            shift[a] = far[a] - hi[a]
                    if np.all(np.abs(shift) < 0.5):
                        ok = True
                        break
                    target = target + 0.8 * shift
                if not ok:
                    continue
                ray = c / np.linalg.norm(c)
                obliquity = np.degrees(np.arccos(abs(float(R_cam_from_plate[:, 2] @ ray))))
                if obliquity > max_obliquity_deg:
                    continue
                tx = float(np.clip(t[0], ranges["tx"].min, ranges["tx"].max))
                ty = float(np.clip(t[1], ranges["ty"].min, ranges["ty"].max))
                if (tx, ty) != (float(t[0]), float(t[1])):
                    clamped += 1
                    continue
                key = (round(tx, 1), round(ty, 1))
                if key in seen:
                    continue
                seen.add(key)
                points.append({"tx": key[0], "ty": key[1]})
                footprints.append(fp)
        if not points:
            continue
        R_board_from_plate = R_board_from_cam @ R_cam_from_plate
        t_board = centre_board - R_board_from_plate @ centre_obj
        euler = np.degrees(matrix_to_euler(R_board_from_plate, "xyz"))
        tilt = "level" if k == 0 else f"{tilt_deg:g} deg towards {start + step * (k - 1):g} deg"
        placements.append({"T_board_from_obj": {"translation_mm": [round(float(v), 3) for v in t_board],
                                                "rotation_deg": [round(float(v), 4) for v in euler]},
                           "points": points})
        tilt_names.append(tilt)
        views += len(points)
    if not placements:
        raise ValueError("no tilt of the plate fits inside the image at any target: the camera or its mounting "
                         "in the lab file sees no plate at this stand height and SID")
    coverage, corners = _coverage(footprints, (w, h))
    plan = {"name": name, "lab": lab_ref, "object": object_ref, "placements": placements,
            "grid": {"rx": {"values": [0]}, "ry": {"values": [0]}, "rz": {"values": [0]},
                     "sid": {"values": [float(sid_mm)]}, "fov": {"values": [float(state.fov)]},
                     "tz": {"values": [float(tz_mm)]}, "points": [dict(p) for p in placements[0]["points"]]},
            "seed": int(seed), "order": "nearest"}
    fill = float(max(fw / w, fh / h))
    return CameraPlan(plan, tilt_names, views, coverage, corners, clamped, fill)


def _coverage(footprints: list[np.ndarray], size: tuple[int, int]):
    """(share of the image's cells (:func:`cells_for`) inside some footprint's convex hull, corner regions reached
    of 4)."""
    w, h = size
    mask = np.zeros((h, w), np.uint8)
    for fp in footprints:
        hull = cv2.convexHull(fp.astype(np.float32)).astype(np.int32)
        cv2.fillConvexPoly(mask, hull, 1)
    cov = cell_grid(mask, cells_for(size))
    corners = sum(bool(mask[r].any()) for r in corner_regions(size))
    return float(cov.mean()), corners


def best_camera_plan(lab: Lab, plate: CirclePlate, *, sid_mm: float | None = None, tz_mm: float | None = None,
                     min_views: int = 36, max_fill: float = 0.5, on_candidate=None, **kwargs) -> CameraPlan:
    """:func:`camera_plan` at the SID and table height (each fixed where given) that serve the camera best: the
    level plate no larger than ``max_fill`` of the image, all four corners reached, then the most of the image, then
    the fewest views of at least ``min_views``. Closer to the camera the plate fills more of the image, so fewer
    views reach more; too close and a tilted plate's near circles image twice the size of its far ones (the blob
    detector then misses it, and a real lens is out of focus), and too few views remain to pin the focal length.
    ``on_candidate(done, total)`` is called after each (SID, height) tried."""
    ranges = axis_ranges(lab.carm)
    sids = [sid_mm] if sid_mm is not None else list(np.linspace(ranges["sid"].min, ranges["sid"].max, 8))
    tzs = [tz_mm] if tz_mm is not None else list(np.linspace(ranges["tz"].min, ranges["tz"].max, 5))
    best, best_key, last_error = None, None, None
    done = 0
    for sid in sids:
        for tz in tzs:
            done += 1
            if on_candidate is not None:
                on_candidate(done, len(sids) * len(tzs))
            try:
                made = camera_plan(lab, plate, sid_mm=float(round(sid)), tz_mm=float(round(tz)), **kwargs)
            except ValueError as exc:
                last_error = exc
                continue
            key = (made.fill <= max_fill, made.views >= min_views, made.corners, round(made.coverage, 2),
                   -made.views)
            if best_key is None or key > best_key:
                best, best_key = made, key
    if best is None:
        raise last_error or ValueError("no SID and table height gives a plan")
    return best
