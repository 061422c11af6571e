"""``label project``: a session and its lab's two calibrations become a labeled dataset (DESIGN §2, §8).

Per frame (:func:`label_frame`, run in a process pool): the board pose from the optical frame
(:mod:`xray6d.labeling.board`), then

    T_src_from_obj = T_src_from_det(SID) · T_det_from_cam · T_cam_from_board · T_board_from_obj

with SID, pixel spacing and principal point from that frame's DICOM (and, where the calibration folder has an
``xray.yaml``, the focal spot's offset measured at the frame's C-arm angles: ``XrayProjection.source_offset_mm``),
``T_det_from_cam`` from ``dome.yaml`` and ``T_board_from_obj`` from the session's plan; then the 9 projected
keypoints, the true silhouette (the mesh rasterised in the X-ray frame) and the frame's files. Nothing reads
``truth/``: :mod:`xray6d.labeling.report` compares with it afterwards, where a simulated session has it.

The dataset folder is built in ``<out>.partial/`` and renamed when complete; a journal (``labeling.jsonl``) records
every frame done or left out, so an interrupted run continues where it stopped, and a re-run over a finished
dataset labels only frames the session gained since and rewrites nothing valid.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from xray6d.acquire.session import SessionReader, read_journal
from xray6d.atomic import BackgroundWriter, write_bytes_atomic
from xray6d.calibration.camera import CameraModel
from xray6d.calibration.charuco import BoardSpec, load_board
from xray6d.errors import ConfigError, DicomGeometryError, Xray6dError
from xray6d.png import read_gray
from xray6d.calibration.frames import Pose
from xray6d.calibration.instrument import InstrumentModel
from xray6d.calibration.raster import silhouette
from xray6d.calibration.results import load_camera, load_dome, read_camera_covariance, read_dome_covariance
from xray6d.calibration.dicomfile import DicomReadError, read_xray_frame
from xray6d.labeling.board import BoardDetector, Gates, board_pose
from xray6d.dataset.deid import new_secret
from xray6d.labeling.shape import BoardShape, estimate_shape
from xray6d.labeling.uncertainty import PRINT_PRIOR_SIGMA, InputCovariance, Rest, label_sigma
from xray6d.calibration.xray import project
from xray6d.calibration.xray_flex import XrayTable, load_xray_table
from xray6d.dataset.splits import split_frames
from xray6d.dataset.writer import MASK_DIR, outer_meshes, write_frame, write_index

JOURNAL = "labeling.jsonl"
INPUTS = "labeling.json"
SECRET = "labeling.secret"  # only in <out>.partial/ while building (see label_session)


class LabelingError(Xray6dError, ValueError):
    """The session, the calibration or the output folder cannot be labeled as asked."""


@dataclass(frozen=True)
class Calibration:
    """The lab's calibration: the detector camera and its mounting ``T_det_from_cam`` (4, 4) mm, with their
    covariances where the files give them (``camera_cov`` (4 + n, 4 + n), ``dome_cov`` (6, 6); None: taken as exact)."""

    camera: CameraModel
    T_det_from_cam: np.ndarray
    files: dict[str, str]
    camera_cov: np.ndarray | None = None
    dome_cov: np.ndarray | None = None
    dome_d_intrinsics: np.ndarray | None = None  # (6, 4 + n): how the dome's solution moves with the camera's K, dist
    #: the focal spot's offset per C-arm pose (``xray.yaml``, :mod:`xray6d.calibration.xray_flex`); None: the header's
    xray: XrayTable | None = None

    @property
    def digest(self) -> str:
        h = hashlib.sha256()
        h.update(np.asarray(self.camera.K).tobytes() + np.asarray(self.camera.dist).tobytes())
        h.update(np.asarray(self.T_det_from_cam).tobytes())
        if self.xray is not None:
            h.update(self.xray.nodes.tobytes() + self.xray.offsets.tobytes() + self.xray.covs.tobytes())
        # The covariances set each label's error bar and the gate on it.
        for c in (self.camera_cov, self.dome_cov, self.dome_d_intrinsics):
            h.update(b"-" if c is None else np.asarray(c).tobytes())
        return h.hexdigest()[:16]


def load_calibration(folder: str | Path) -> Calibration:
    """``camera.yaml`` and ``dome.yaml`` of a calibration folder, as ``calibrate`` writes them, and ``xray.yaml``
    where the folder has one."""
    folder = Path(folder)
    paths = {"camera": folder / "camera.yaml", "dome": folder / "dome.yaml"}
    for name, p in paths.items():
        if not p.is_file():
            raise ConfigError(folder, f"{name}.yaml", f"not found; `calibrate {name}` writes it (the folder must "
                              "hold camera.yaml and dome.yaml)")
    camera = load_camera(paths["camera"])
    dome_cov, d_intrinsics = read_dome_covariance(paths["dome"])
    if d_intrinsics is not None and d_intrinsics.shape[1] != camera.n_intrinsics:
        raise ConfigError(paths["dome"], "d_intrinsics", f"runs over {d_intrinsics.shape[1]} intrinsics, but "
                          f"camera.yaml's model has {camera.n_intrinsics}: this dome.yaml was calibrated through "
                          "another camera.yaml; run calibrate dome again with this one")
    xray = None
    if (folder / "xray.yaml").is_file():
        paths["xray"] = folder / "xray.yaml"
        xray = load_xray_table(paths["xray"])
    return Calibration(camera, load_dome(paths["dome"]), {k: str(v.resolve()) for k, v in paths.items()},
                       read_camera_covariance(paths["camera"]), dome_cov, d_intrinsics, xray)


@dataclass(frozen=True)
class SessionGeometry:
    """What the plan of a session says about the scene: the board, the instrument and ``T_board_from_obj`` (4, 4)
    per placement, and the C-arm model and nominal board placement for the plausibility gate."""

    folder: Path
    board: BoardSpec
    instrument_path: Path
    instrument: InstrumentModel
    T_board_from_obj: tuple[np.ndarray, ...]
    carm: object
    T_table_from_board: np.ndarray
    plan_digest: str


def session_geometry(reader: SessionReader, board: BoardSpec | None = None) -> SessionGeometry:
    """Load what the session's resolved plan names. ``board``: a board file to use instead of the lab's (the
    measured square size of the print, which absorbs the printer's scale error)."""
    plan = reader.resolved_plan()
    if not isinstance(plan.instrument, InstrumentModel):
        raise LabelingError(f"{reader.folder}: the plan's object is the calibration target {plan.instrument.name}; "
                            "label project labels instrument sessions (calibrate takes target sessions)")
    from xray6d.calibration.lab import load_lab

    lab = load_lab(plan.lab_path)
    poses = [p.matrix.copy() for p in plan.board_poses]
    if board is not None:
        same = ("dictionary", "squares_x", "squares_y")
        if any(getattr(board, k) != getattr(lab.board, k) for k in same):
            raise ConfigError(board.name, "squares_x", f"the board file describes a {board.squares_x}x{board.squares_y} "
                              f"{board.dictionary} board, the lab's is {lab.board.squares_x}x{lab.board.squares_y} "
                              f"{lab.board.dictionary}; --board is the lab's board as measured on the print")
        # The plan places the instrument by the print (its centre, offsets along it): where the print is larger,
        # so is the distance from the board's origin.
        ratio = np.array([board.square_mm * board.scale_x, board.square_mm * board.scale_y]) / lab.board.square_mm
        for T in poses:
            T[:2, 3] *= ratio
    return SessionGeometry(reader.folder, board or lab.board, plan.object_path, plan.instrument, tuple(poses),
                           lab.carm, lab.T_table_from_board.matrix, reader.meta.get("plan_digest", plan.digest))


def expected_T_cam_from_board(geo: SessionGeometry, T_det_from_cam: np.ndarray, state: dict) -> np.ndarray:
    """The board pose a read-back rig state (deg, mm) predicts through the C-arm model and the lab fixture."""
    T_iso_from_table = geo.carm.T_iso_from_table(state["tx"], state["ty"], state["tz"])
    return (Pose(T_det_from_cam, "det", "cam").inverse() @ geo.carm.T_det_from_iso(state) @ T_iso_from_table
            @ Pose(geo.T_table_from_board, "table", "board")).matrix


# ----------------------------------------------------------------------------------------------------- the worker

@dataclass(frozen=True)
class FrameJob:
    """Everything a worker needs to label one session's frames (picklable)."""

    geo: SessionGeometry
    calib: Calibration
    gates: Gates
    root: Path
    secret: str
    prefix: str = ""
    write_dicom: bool = True
    shape: BoardShape | None = None  # the session's board shape (labeling.shape), None: flat
    #: the print scale's covariance (2, 2) or 1-sigma (x, y), and whether it is the printer prior of an unmeasured
    #: board
    board_sigma: tuple = (0.0, 0.0)
    board_prior: bool = False


@dataclass(frozen=True)
class _Prepared:
    """What every frame of one job shares, built once per worker: the detector, the instrument's convex hull (M, 3)
    in ``obj``, the board's corners (N, 3) at their estimated heights (None: flat) and ``T_board_from_obj`` (4, 4)
    per placement as the instrument rests on that board."""

    detector: BoardDetector
    hull: np.ndarray
    corners: np.ndarray | None
    T_board_from_obj: tuple[np.ndarray, ...]
    #: per placement, the rest on the estimated surface with its uncertainty (labeling.uncertainty.Rest); None: flat
    rests: tuple | None = None
    corner_sd: np.ndarray | None = None  # (N,) mm: 1-sigma of each corner's estimated height


_worker_cache: dict = {}


def _prepared(job: FrameJob) -> _Prepared:
    # Keyed by content, not identity: each chunk of frames arrives in a worker as a fresh unpickled job.
    key = (str(job.geo.folder), job.calib.digest, job.geo.board.square_mm, job.geo.board.scale_x,
           job.geo.board.scale_y, job.shape)
    if key not in _worker_cache:
        _worker_cache.clear()
        import trimesh

        hull = np.asarray(trimesh.util.concatenate(outer_meshes(job.geo.instrument)).convex_hull.vertices)
        poses = job.geo.T_board_from_obj
        corners = rests = corner_sd = None
        if job.shape is not None:
            sh = job.shape
            spots = [(round(float(T[0, 3]), 3), round(float(T[1, 3]), 3)) for T in poses]
            # placements that differ only by the side up share their spot on the board, and its uncertainty
            sd = {spot: sh.rest_uncertainty(*spot) for spot in set(spots)}
            rests = tuple(Rest(T, float(sh.z(*spot)), *sh.slope(*spot), sd[spot]) for T, spot in zip(poses, spots))
            poses = tuple(sh.rest(T) for T in poses)
            corners = sh.corners(job.geo.board)
            corner_sd = np.asarray(sh.corner_sd) if len(sh.corner_sd) == len(corners) else None
        _worker_cache[key] = _Prepared(BoardDetector(job.geo.board, job.calib.camera), hull, corners, poses, rests,
                                       corner_sd)
    return _worker_cache[key]


def _optical(job: FrameJob, rec: dict) -> tuple[np.ndarray | None, str | None]:
    """The frame's optical image, or (None, why not)."""
    cam = job.calib.camera
    opt_path = job.geo.folder / rec["files"]["optical"]
    gray, why = read_gray(opt_path)
    if gray is None:
        return None, why
    if (gray.shape[1], gray.shape[0]) != cam.image_size:
        return None, (f"optical frame is {gray.shape[1]}x{gray.shape[0]}, the calibrated camera "
                      f"{cam.image_size[0]}x{cam.image_size[1]}")
    return gray, None


#: The first pass fits a flat board to a board that may bulge, so its gates allow the bulge's misfit: on 0.8 mm
#: bulges, 19 of a session's 44 views fit a flat board 0.5-0.9 px RMS, over the labeling gate, and those are the
#: steep views, which see the heights best. With them (and the shape's own outliers left out,
#: :func:`xray6d.labeling.shape.estimate_shape`) the label rotation on three such labs went from 0.021-0.036 deg
#: off to 0.006-0.017 (median; bench/RESULTS.md). Every frame is then labeled under the full gates.
SHAPE_PASS_RMS_PX = 2.0
SHAPE_PASS_RANSAC_PX = 4.0


def observe_frame(job: FrameJob, rec: dict) -> dict:
    """The first pass over a frame: ChArUco corners and the board pose on a flat board, for the board-shape
    estimate (:mod:`xray6d.labeling.shape`). Returns ``frame``, ``detected`` (ids, px) and, where the pose passed the gates,
    ``used`` (ids, px) and ``T``."""
    out = {"frame": job.prefix + rec["frame"]}
    gray, why = _optical(job, rec)
    if gray is None:
        return out
    prep = _prepared(job)
    T_board_from_obj = job.geo.T_board_from_obj[int(rec["placement"])]
    g = job.gates
    gates = replace(g, max_rms_px=max(g.max_rms_px, SHAPE_PASS_RMS_PX), ransac_px=max(g.ransac_px, SHAPE_PASS_RANSAC_PX))
    bp = board_pose(gray, prep.detector, [(prep.hull, T_board_from_obj)], gates)
    out["detected"] = bp.detected
    if bp.status == "ok":
        out["used"], out["T"] = bp.used, bp.T_cam_from_board
    return out


def label_frame(job: FrameJob, rec: dict, detected: tuple[np.ndarray, np.ndarray] | None = None,
                writer: BackgroundWriter | None = None) -> dict:
    """Label one journal record of the session; returns the dataset journal's record for it (``status`` ``ok`` with
    ``T_src_from_obj`` and quality figures, or ``rejected`` with the ``reason``). Writes the frame's files when ok.
    ``detected``: the frame's ChArUco corners (ids, px) from :func:`observe_frame`, so they are not found twice.
    ``writer``: hand the files to it (written once its ``wait()`` returns) instead of writing them before
    returning."""
    frame = job.prefix + rec["frame"]
    out = {"frame": frame, "session_frame": rec["frame"], "session": str(job.geo.folder)}
    prep = _prepared(job)
    gray = None
    if detected is None:
        gray, why = _optical(job, rec)
        if gray is None:
            return out | {"status": "rejected", "reason": why}
    xray_path = job.geo.folder / rec["files"]["xray"]
    try:
        xframe = read_xray_frame(xray_path)
    except (DicomGeometryError, DicomReadError) as exc:
        return out | {"status": "rejected", "reason": str(exc)}
    xray, ds = xframe.xray, xframe.dataset
    T_board_from_obj = prep.T_board_from_obj[int(rec["placement"])]
    state = rec.get("readback") or rec.get("commanded")
    xray_cov = None
    if job.calib.xray is not None:
        # The focal spot where xray.yaml measured it at this pose, not where the header's geometry puts it.
        if state is None:
            return out | {"status": "rejected", "reason": "the frame has no C-arm angles (no readback or commanded "
                          "state in frames.jsonl), which xray.yaml's table needs"}
        at = job.calib.xray.offset(float(state["rx"]), float(state["ry"]))
        if at is None:
            r = job.calib.xray.range_deg
            return out | {"status": "rejected", "reason": f"the C-arm's angles (rx {float(state['rx']):.1f}, ry "
                          f"{float(state['ry']):.1f} deg) lie outside the poses xray.yaml measured (rx "
                          f"{r['rx'][0]:.0f} to {r['rx'][1]:.0f}, ry {r['ry'][0]:.0f} to {r['ry'][1]:.0f} deg); "
                          "calibrate xray over them, or label without xray.yaml"}
        xray = replace(xray, source_offset_mm=tuple(float(v) for v in at[0]))
        xray_cov = at[1]
    expected = None if state is None else expected_T_cam_from_board(job.geo, job.calib.T_det_from_cam, state)
    bp = board_pose(gray, prep.detector, [(prep.hull, T_board_from_obj)], job.gates, expected,
                    corners_board=prep.corners, detected=detected)
    out["board"] = bp.record()
    if bp.status != "ok":
        return out | {"status": "rejected", "reason": bp.status}
    # DESIGN §2's chain, frame-checked: a term in the wrong place raises instead of labeling wrongly.
    T_src = (xray.T_src_from_det @ Pose(job.calib.T_det_from_cam, "det", "cam")
             @ Pose(bp.T_cam_from_board, "cam", "board") @ Pose(T_board_from_obj, "board", "obj")).matrix
    kp = project(xray.K, T_src, job.geo.instrument.keypoints)
    board = job.geo.board
    corners = board.corners_board if prep.corners is None else prep.corners
    sig = label_sigma(xray.T_src_from_det.matrix, job.calib.T_det_from_cam, bp.T_cam_from_board, T_board_from_obj,
                      corners[bp.used[0]], bp.used[1], job.calib.camera, bp.rms_px,
                      InputCovariance(job.calib.camera_cov, job.calib.dome_cov, job.board_sigma, job.board_prior,
                                      job.calib.dome_d_intrinsics, xray_cov),
                      (board.scale_x, board.scale_y), xray.K, job.geo.instrument.vertices,
                      job.geo.instrument.keypoints,
                      rest=None if prep.rests is None else prep.rests[int(rec["placement"])],
                      corner_sd=None if prep.corner_sd is None else prep.corner_sd[bp.used[0]])
    out["sigma"] = sig.record()
    gated = sig.gated_add_mm(job.board_prior)
    if gated > job.gates.max_sigma_mm:
        parts = ", ".join(f"{k} {v:.3f}" for k, v in sig.by_source.items()
                          if k != "xray" and not (k == "board" and job.board_prior))
        return out | {"status": "rejected", "reason": f"the label's predicted error is {gated:.3f} mm ADD (1 sigma; "
                      f"{parts} mm), over --max-sigma {job.gates.max_sigma_mm} mm"}
    w, h = xray.image_size
    if not (0 <= kp[0, 0] <= w - 1 and 0 <= kp[0, 1] <= h - 1) or T_src[2, 3] <= 0:
        return out | {"status": "rejected", "reason": "the instrument's centre projects outside the X-ray image"}
    mask = silhouette(outer_meshes(job.geo.instrument), T_src, xray.K, xray.image_size, 1)
    if not mask.any():
        return out | {"status": "rejected", "reason": "the instrument's silhouette misses the X-ray image"}
    write_frame(job.root, frame, xframe.stored, xray.K, xray.pixel_spacing_mm, [(0, T_src)], [job.geo.instrument],
                mask, bits_stored=xframe.bits_stored, dicom=ds if job.write_dicom else None,
                secret=job.secret, in_place_dicom=True, writer=writer)
    return out | {"status": "ok", "T_src_from_obj": [np.round(T_src, 12).tolist()], "K": xray.K.tolist(),
                  "kp_px": np.round(kp, 4).tolist(), "mask_px": int(mask.sum())}


def _observe_chunk(items: list) -> list[dict]:
    """:func:`observe_frame` over a few frames ([job, rec] each)."""
    return [observe_frame(job, rec) for job, rec in items]


#: The most frames a worker takes at a time (a chunk carries one pickled job: 1.3 MB for the screw's mesh).
MAX_CHUNK = 8


def _chunks(items: list, jobs: int) -> list[list]:
    """``items`` cut into the chunks that workers take one at a time, shrinking towards the end ("guided"
    scheduling): each is 1/(4 jobs) of what is left, 1 to :data:`MAX_CHUNK` frames. Equal chunks of 8 left one
    worker idle for up to a chunk (0.1-0.2 s) at the end of each pass; the last chunks here are of one frame."""
    out, i = [], 0
    while i < len(items):
        size = max(1, min(MAX_CHUNK, -(-(len(items) - i) // (4 * jobs))))
        out.append(items[i:i + size])
        i += size
    return out


def _label_chunk(items: list) -> list[dict]:
    """Label a few frames ([job, rec, detected] each); their records come back once all their files are durable.
    The files are written by a thread while the next frame is labeled, so that waiting on the disk costs no CPU."""
    writer = BackgroundWriter()
    out = []
    try:
        for job, rec, detected in items:
            try:
                out.append(label_frame(job, rec, detected, writer))
            except Xray6dError as exc:
                out.append({"frame": job.prefix + rec["frame"], "session_frame": rec["frame"], "status": "rejected",
                            "reason": str(exc)})
    finally:
        writer.close()
    return out


# --------------------------------------------------------------------------------------------------- the session

@dataclass
class LabelResult:
    out: Path
    records: list[dict]
    skipped: list[dict] = field(default_factory=list)  # session frames that never reached labeling
    new: int = 0
    elapsed_s: float = 0.0
    shapes: dict = field(default_factory=dict)  # per session folder: the board shape record of labeling.json
    #: where the board's print scale came from: ``source`` ``measured`` (CALIB/board.yaml, from calibrate board),
    #: ``given`` (--board) or ``nominal, unmeasured`` (the lab's file as it is), with ``file`` and ``scale``
    board: dict = field(default_factory=dict)
    #: where the X-ray's geometry came from: ``source`` ``measured`` (CALIB/xray.yaml, from calibrate xray, with
    #: ``file``) or ``header`` (each frame's DICOM header as it is)
    xray: dict = field(default_factory=dict)


def _journal_append(path: Path, rec: dict) -> None:
    with open(path, "ab") as fh:
        fh.write((json.dumps(rec, separators=(",", ":")) + "\n").encode())
        fh.flush()
        os.fsync(fh.fileno())


def _inputs(sessions: list[SessionGeometry], calib: Calibration, gates: Gates, seed: int, val: float) -> dict:
    return {"sessions": [{"folder": str(g.folder.resolve()), "plan_digest": g.plan_digest,
                          "board_square_mm": g.board.square_mm,
                          **({"board_scale": [g.board.scale_x, g.board.scale_y]}
                             if (g.board.scale_x, g.board.scale_y) != (1.0, 1.0) else {})} for g in sessions],
            "calibration": calib.files | {"digest": calib.digest}, "gates": gates.__dict__ | {},
            "seed": seed, "val_fraction": val}


def _same_inputs(a: dict, b: dict) -> bool:
    return json.loads(json.dumps(a)) == json.loads(json.dumps(b))


#: the ``label project`` option each recorded input comes from, for the message that refuses a re-run
_GATE_OPTIONS = {"min_corners": "--min-corners", "max_rms_px": "--max-rms", "max_sigma_mm": "--max-sigma",
                 "max_state_mm": "--max-state-mm", "max_state_deg": "--max-state-deg"}


def changed_inputs(before: dict, now: dict) -> list[str]:
    """What differs between the inputs a dataset was labeled from and this run's, each as the option (or
    argument) that sets it with both values: ``--seed: 0 before, 1 now``."""
    a, b = json.loads(json.dumps(before)), json.loads(json.dumps(now))
    out = []

    def differ(name: str, x, y) -> None:
        if x != y:
            out.append(f"{name}: {x} before, {y} now")

    sa, sb = a.get("sessions", []), b.get("sessions", [])
    for k, name in enumerate(("SESSION", "--test")):
        x, y = (sa[k] if k < len(sa) else None), (sb[k] if k < len(sb) else None)
        if x is None or y is None:
            differ(name, None if x is None else x["folder"], None if y is None else y["folder"])
            continue
        differ(name, x["folder"], y["folder"])
        if x["folder"] == y["folder"] and x["plan_digest"] != y["plan_digest"]:
            out.append(f"{name}: its plan changed since ({x['plan_digest'][:12]} before, {y['plan_digest'][:12]} now)")
        differ("--board (square mm)", x.get("board_square_mm"), y.get("board_square_mm"))
        differ("--board (print scale x, y)", x.get("board_scale", [1.0, 1.0]), y.get("board_scale", [1.0, 1.0]))
    ca, cb = a.get("calibration", {}), b.get("calibration", {})
    if ca != cb:
        files = [k for k in sorted(set(ca) | set(cb)) if k != "digest" and ca.get(k) != cb.get(k)]
        out.append("--calib: " + (", ".join(f"{k} {ca.get(k)} before, {cb.get(k)} now" for k in files)
                                  or "the calibration files' contents changed"))
    for key, name in _GATE_OPTIONS.items():
        differ(name, a.get("gates", {}).get(key), b.get("gates", {}).get(key))
    differ("--seed", a.get("seed"), b.get("seed"))
    differ("--val", a.get("val_fraction"), b.get("val_fraction"))
    if a.get("board_shape", True) != b.get("board_shape", True):
        out.append(f"--flat-board: {'off' if a.get('board_shape', True) else 'on'} before, "
                   f"{'off' if b.get('board_shape', True) else 'on'} now")
    return out or ["the recorded inputs differ"]


def die_with_parent(parent: int) -> None:
    """Pool-worker initializer: the kernel kills the worker when the process that started it dies, so that a
    SIGKILLed ``label project`` leaves no worker behind (reparented, asleep, ~140 MB each). Linux only
    (prctl PR_SET_PDEATHSIG); elsewhere the pool's own shutdown is all there is.

    OpenCV's thread count is left as it is: ``cv2.setNumThreads`` here, in a child forked while the parent's OpenCV
    pool was busy, waited forever on that pool's lock (a hung ``bench/label.py``), and one thread a worker had
    not measured faster."""
    if sys.platform.startswith("linux"):
        import ctypes
        import signal

        ctypes.CDLL(None, use_errno=True).prctl(1, int(signal.SIGKILL))  # 1 = PR_SET_PDEATHSIG
    if os.getppid() != parent:  # the parent died before the line above took effect
        os._exit(1)


def label_session(session: str | Path, calib_dir: str | Path, out: str | Path, *, test_session: str | Path | None = None,
                  gates: Gates = Gates(), seed: int = 0, val_fraction: float = 0.3, jobs: int | None = None,
                  board: str | Path | None = None, dicom: bool = True, board_shape: bool = True,
                  progress=None) -> LabelResult:
    """Label ``session`` (and ``test_session``, whose frames become the test split) into the dataset ``out``.

    ``board_shape``: estimate each session's board shape from all its views first (:mod:`xray6d.labeling.shape`) and
    label with it; False treats the board as flat. ``progress(done, total, new_records, phase)`` is called as frames
    finish (``phase``: ``shape`` for the first pass, ``label``). Raises :class:`LabelingError` or
    :class:`ConfigError` (exit 2) for input that cannot be labeled at all; frames that fail a gate are listed in the
    result and in ``report.json``.
    """
    t0 = time.monotonic()
    out = Path(out)
    calib = load_calibration(calib_dir)
    measured = Path(calib_dir) / "board.yaml"
    if board is not None:
        board_spec = load_board(board)
        board_info = {"source": "given", "file": str(Path(board).resolve())}
    elif measured.is_file():
        board_spec = load_board(measured)
        board_info = {"source": "measured", "file": str(measured.resolve())}
    else:
        board_spec, board_info = None, {"source": "nominal, unmeasured"}
    readers = [SessionReader.open(session)] + ([SessionReader.open(test_session)] if test_session else [])
    geos = [session_geometry(r, board_spec) for r in readers]
    if len(geos) == 2 and geos[1].instrument.name != geos[0].instrument.name:
        raise LabelingError(f"{test_session}: its plan's object is {geos[1].instrument.name}, the session's "
                            f"{geos[0].instrument.name}; a test split must show the same instrument")
    inputs = _inputs(geos, calib, gates, seed, val_fraction) | {"board_shape": board_shape}
    if out.exists() and not (out / INPUTS).is_file():
        raise LabelingError(f"{out}: exists and is not a dataset from label project; choose a new --out")
    root = out if out.exists() else out.with_name(out.name + ".partial")
    secret, done, shapes = new_secret(), {}, {}
    if (root / INPUTS).is_file():
        prev = json.loads((root / INPUTS).read_text())
        if not _same_inputs(prev["inputs"], inputs):
            raise LabelingError(f"{out}: was labeled from other sessions, calibration or options "
                                f"({root / INPUTS}): {'; '.join(changed_inputs(prev['inputs'], inputs))}; "
                                "choose a new --out, or remove it to label it anew")
        shapes = prev.get("shapes", {})
        if (root / SECRET).is_file():
            secret = (root / SECRET).read_text().strip()
        done = {r["frame"]: r for r in read_journal(root / JOURNAL, repair=True)}

    board_sigma, board_prior = _board_sigma(geos[0].board, board_info)
    todo, skipped = [], []
    for k, (reader, geo) in enumerate(zip(readers, geos)):
        job = FrameJob(geo, calib, gates, root, secret, "test-" if k == 1 else "", dicom,
                       board_sigma=board_sigma, board_prior=board_prior)
        for rec in reader.frames:
            fid = job.prefix + rec["frame"]
            if rec["status"] != "ok":
                skipped.append({"frame": fid, "reason": f"acquisition {rec['status']}: {rec.get('error', '')}".strip()})
            elif fid not in done:
                todo.append([job, rec, None])
    if not done and not todo:
        raise LabelingError(f"{session}: no frame with status ok in {readers[0].folder / 'frames.jsonl'}")
    _check_first(todo, calib)

    # Inputs are valid: from here on the folder exists and every step is journaled.
    fresh = not root.exists()
    root.mkdir(parents=True, exist_ok=True)
    for sub in ("images", "labels", MASK_DIR, "dicom"):
        (root / sub).mkdir(exist_ok=True)
        for tmp in (root / sub).glob(".*.tmp"):
            tmp.unlink()  # left by a killed write; its frame has no journal line and is redone
    jobs = jobs or min(os.cpu_count() or 1, 8)
    pool = ProcessPoolExecutor(jobs, initializer=die_with_parent, initargs=(os.getpid(),)) \
        if jobs > 1 and len(todo) > 1 else None

    def run(fn, items):
        """``fn`` over the chunks of ``items`` (:func:`_chunks`); each chunk's results, in the chunks' order."""
        yield from (pool.map if pool is not None else map)(fn, _chunks(items, jobs))

    try:
        # First pass, once per session: the board's shape from all its views, kept with the inputs.
        for k, (reader, geo) in enumerate(zip(readers, geos)):
            key = str(geo.folder.resolve())
            if board_shape and key not in shapes:
                shapes[key], detected = _estimate_shape(reader, FrameJob(geo, calib, gates, root, secret,
                                                                         "test-" if k == 1 else "", dicom),
                                                        run, progress)
                for item in todo:
                    item[2] = detected.get(item[0].prefix + item[1]["frame"], item[2])
        # A session with too few views of its own (a short test session) takes the shape from the other session of
        # this run: the same lab's board, which is then assumed not to have been moved in between.
        good = [k for k, v in shapes.items() if v.get("corner_z")]
        for k, v in shapes.items():
            if not v.get("corner_z") and good and not v.get("from"):
                shapes[k] = {**shapes[good[0]], "from": good[0], "why": v.get("why", "")}
        write_bytes_atomic(root / INPUTS, json.dumps({"inputs": inputs, "shapes": shapes}, indent=1).encode())
        if root != out:
            write_bytes_atomic(root / SECRET, secret.encode())
        # Each session's job, once, with its board shape: the frames of a chunk then share one pickled job.
        with_shape: dict[int, FrameJob] = {}
        for item in todo:
            job = item[0]
            if id(job) not in with_shape:
                sh = shapes.get(str(job.geo.folder.resolve()))
                with_shape[id(job)] = replace(job, shape=BoardShape.from_dict(sh)) if sh and sh.get("corner_z") else job
            item[0] = with_shape[id(job)]

        total, new = len(done) + len(todo), []
        if progress:
            progress(len(done), total, new, "label")
        for chunk in run(_label_chunk, todo):
            for rec in chunk:
                _journal_append(root / JOURNAL, rec)
                done[rec["frame"]] = rec
                new.append(rec)
                if progress:
                    progress(len(done), total, new, "label")
        records = [done[f] for f in sorted(done)]
        ok = [r["frame"] for r in records if r["status"] == "ok"]
        if not ok:
            reasons = sorted({r.get("reason", "") for r in records})[:3]
            if fresh:
                shutil.rmtree(root, ignore_errors=True)
            raise LabelingError(f"{session}: no frame passed the gates; nothing is written ({'; '.join(reasons)})")
        train_ids = [f for f in ok if not f.startswith("test-")] if test_session else ok
        splits = split_frames(train_ids, seed, val_fraction)
        if test_session:
            test_ids = [f for f in ok if f.startswith("test-")]
            if test_ids:
                splits["test"] = test_ids
        extra = {"source": {"sessions": [str(g.folder.resolve()) for g in geos]},
                 "labeling": {"calibration": calib.files, "command": "label project"}}
        # BOP's scene_gt_info gets each label's error bar: 1-sigma ADD (mm) and keypoints (px), and the covariance of
        # (rotation vector rad, translation mm) in the camera (X-ray source) frame, row-major.
        gt_info = {r["frame"]: [{"pose_sigma": {"add_mm": r["sigma"]["add_mm"], "kp_px": r["sigma"]["kp_px"],
                                                "cov_r_rad_t_mm": [v for row in r["sigma"]["cov"] for v in row]}}]
                   for r in records if r["status"] == "ok" and "sigma" in r}
        # The index (split lists, meshes, BOP's export) and the report write disjoint files from the same records:
        # with a pool, a worker writes the index while this process writes the report (0.3 s each on 100 frames,
        # which no frame count spreads).
        index_args = (root, [geos[0].instrument], splits, 1, extra)
        index_kw = {"final_root": out, "gt_info": gt_info}
        index = None
        if pool is not None:
            index = pool.submit(write_index, *index_args, **index_kw)
        else:
            write_index(*index_args, **index_kw)
        b = geos[0].board
        board_info = {**board_info, "scale": [b.scale_x, b.scale_y], "square_mm": b.square_mm,
                      **({"measured": b.measured} if b.measured else {})}
        xray_info = {"source": "measured", "file": calib.files["xray"], "range_deg": calib.xray.range_deg} \
            if calib.xray is not None else {"source": "header"}
        result = LabelResult(out, records, skipped, len(new), time.monotonic() - t0, shapes, board_info, xray_info)
        from xray6d.labeling.report import write_report

        write_report(root, result, readers, geos, splits, calib.files)
        if index is not None:
            index.result()
    finally:
        if pool is not None:
            pool.shutdown(cancel_futures=True)
    if root != out:
        # The key of the UID replacement would let whoever holds the original UIDs confirm a match: it stays with
        # an unfinished build only. Frames added to a finished dataset later get UIDs under a new key.
        (root / SECRET).unlink(missing_ok=True)
        os.replace(root, out)
    return result


def _board_sigma(board: BoardSpec, info: dict) -> tuple[tuple[float, float], bool]:
    """(the print scale's covariance (2, 2) or 1-sigma (x, y), whether it is the printer prior): ``calibrate
    board``'s measured covariance (or, in an older file, its 1-sigma);
    for the lab's file as it is, :data:`~xray6d.labeling.uncertainty.PRINT_PRIOR_SIGMA`; a given or measured file
    without one is taken as exact."""
    if info.get("source") == "nominal, unmeasured":
        return (PRINT_PRIOR_SIGMA, PRINT_PRIOR_SIGMA), True
    measured = board.measured or {}
    cov = measured.get("cov")
    if isinstance(cov, list) and np.shape(cov) == (2, 2):
        return tuple(tuple(float(v) for v in row) for row in cov), False
    std = measured.get("std")
    if isinstance(std, (list, tuple)) and len(std) == 2:
        return (float(std[0]), float(std[1])), False
    return (0.0, 0.0), False


MIN_SHAPE_VIEWS = 8


def _estimate_shape(reader: SessionReader, job: FrameJob, run, progress) -> tuple[dict, dict]:
    """(shape record for ``labeling.json``, {frame id: detected corners}) from a first pass over the session."""
    recs = [r for r in reader.frames if r["status"] == "ok"]
    views, detected = [], {}
    n = 0
    for chunk in run(_observe_chunk, [(job, r) for r in recs]):
        for obs in chunk:
            n += 1
            if obs.get("detected") is not None:
                detected[obs["frame"]] = obs["detected"]
            if "used" in obs:
                views.append((obs["used"][0], obs["used"][1], obs["T"]))
            if progress:
                progress(n, len(recs), [], "shape")
    if len(views) < MIN_SHAPE_VIEWS:
        return {"corner_z": None, "views": len(views), "why": f"{len(views)} usable views of the board; the shape "
                f"needs {MIN_SHAPE_VIEWS}, so the board is taken as flat"}, detected
    return estimate_shape(views, job.geo.board, job.calib.camera).to_dict(), detected


def _check_first(todo: list, calib: Calibration) -> None:
    """A calibration of another camera is an error for the whole session, not a reason per frame."""
    if not todo:
        return
    job, rec = todo[0][0], todo[0][1]
    path = job.geo.folder / rec["files"]["optical"]
    img, _ = read_gray(path)  # an unreadable frame is that frame's reason, given when it is labeled
    if img is not None and (img.shape[1], img.shape[0]) != calib.camera.image_size:
        raise ConfigError(calib.files["camera"], "image_size", f"is {list(calib.camera.image_size)} but the "
                          f"session's optical frames are [{img.shape[1]}, {img.shape[0]}] ({path}); this "
                          "calibration is of another camera")
