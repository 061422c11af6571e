"""The YOLOv5-6D label line of DESIGN §8: one object in one frame, 35 numbers::

    class, 9 x (x, y) keypoints / (image_w, image_h), x-range / image_w, y-range / image_h,
    fx fy sensor_w sensor_h u0 v0 image_w image_h   (pixels; sensor in mm at the detector),
    rvec(3) tvec(3)                                 (T_src_from_obj, Rodrigues; tvec in metres)

The keypoints are the bbox centre then the 8 corners in :attr:`xray6d.calibration.instrument.InstrumentModel.keypoints`
order. Metres in the label line are the YOLOv5-6D convention and the one exception to mm (DESIGN §2).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from xray6d.errors import ConfigError
from xray6d.calibration.xray import project
from xray6d.calibration.frames import transform_from_rvec
from xray6d.calibration.rotations import matrix_to_rodrigues

LABEL_COLUMNS = 35
# Keypoints of an object cut by the image border may lie outside it; beyond this (in image sizes) a label is wrong.
KP_MARGIN = 1.0


@dataclass(frozen=True)
class ObjectLabel:
    """One object in one frame: its class, ``T_src_from_obj`` (4, 4) in mm, and its 9 keypoints (9, 2) in pixels."""

    class_id: int
    T_src_from_obj: np.ndarray
    keypoints_px: np.ndarray


@dataclass(frozen=True)
class FrameLabel:
    """Everything a dataset says about one frame. ``K`` (3, 3) pixels; ``sensor_mm`` (w, h) at the detector."""

    frame: str
    image_path: Path
    image_size: tuple[int, int]
    K: np.ndarray
    sensor_mm: tuple[float, float]
    objects: tuple[ObjectLabel, ...]
    mask_path: Path | None = None


def format_label(class_id: int, K: np.ndarray, T_src_from_obj: np.ndarray, keypoints_mm: np.ndarray,
                 image_size: tuple[int, int], sensor_mm: tuple[float, float]) -> str:
    """One label line (module docstring) for an object of ``class_id`` at ``T_src_from_obj`` (mm)."""
    w, h = image_size
    kp = project(K, T_src_from_obj, keypoints_mm)
    norm = kp / np.array([w, h])
    ext = (kp.max(axis=0) - kp.min(axis=0)) / np.array([w, h])
    rvec = matrix_to_rodrigues(T_src_from_obj[:3, :3])
    tvec_m = T_src_from_obj[:3, 3] / 1000.0
    vals = [*norm.ravel(), *ext, K[0, 0], K[1, 1], sensor_mm[0], sensor_mm[1], K[0, 2], K[1, 2], w, h, *rvec, *tvec_m]
    return f"{class_id} " + " ".join(f"{v:.10g}" for v in vals)


def _fail(path: Path, fld: str, msg: str):
    raise ConfigError(path, fld, msg)


def parse_label_file(path: Path, nc: int, image_size: tuple[int, int] | None = None) -> np.ndarray:
    """Parse and validate one label file: rows (M, 35) float64, or :class:`ConfigError` naming line and field."""
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as exc:
        _fail(path, "labels", f"cannot read: {exc}")
    rows = []
    for n, line in enumerate(text.splitlines(), 1):
        if not line.strip():
            continue
        parts = line.split()
        if len(parts) != LABEL_COLUMNS:
            _fail(path, f"line {n}", f"has {len(parts)} numbers; a YOLOv5-6D label line with intrinsics and pose "
                  f"has {LABEL_COLUMNS} (class, 18 keypoints, 2 ranges, 8 camera values, rvec, tvec)")
        try:
            vals = np.array([float(p) for p in parts])
        except ValueError:
            _fail(path, f"line {n}", "holds a value that is not a number")
        if not np.all(np.isfinite(vals)):
            _fail(path, f"line {n}", "holds NaN or infinity")
        c = vals[0]
        if c != int(c) or not 0 <= c < nc:
            _fail(path, f"line {n} class", f"is {parts[0]}; allowed: integers 0..{nc - 1} (dataset.yaml names)")
        kp = vals[1:19]
        if np.any(kp < -KP_MARGIN) or np.any(kp > 1 + KP_MARGIN):
            _fail(path, f"line {n} keypoints", f"must be normalised by the image size (about 0..1), got values in "
                  f"[{kp.min():.3g}, {kp.max():.3g}]; pixels instead of fractions?")
        if np.any(vals[19:21] < 0):
            _fail(path, f"line {n} ranges", f"the box's width and height range must be >= 0, got "
                  f"{vals[19]:.4g}, {vals[20]:.4g}")
        fx, fy, sw, sh, u0, v0, iw, ih = vals[21:29]
        if fx <= 0 or fy <= 0 or iw <= 0 or ih <= 0:
            _fail(path, f"line {n} camera", f"fx, fy, image_w, image_h must be positive, got {fx}, {fy}, {iw}, {ih}")
        if sw <= 0 or sh <= 0:
            _fail(path, f"line {n} sensor", f"sensor width and height (mm) must be positive, got {sw}, {sh}")
        if not (-iw <= u0 <= 2 * iw and -ih <= v0 <= 2 * ih):
            _fail(path, f"line {n} u0 v0", f"principal point ({u0:.6g}, {v0:.6g}) is more than an image size "
                  f"outside the {int(iw)}x{int(ih)} image")
        if image_size is not None and (int(iw), int(ih)) != tuple(image_size):
            _fail(path, f"line {n} image_w image_h", f"say {int(iw)}x{int(ih)} but the image is "
                  f"{image_size[0]}x{image_size[1]}")
        t = vals[32:35]
        if t[2] <= 0:
            _fail(path, f"line {n} tvec", f"z must be positive (object in front of the source), got {t[2]}")
        if np.linalg.norm(t) > 10:
            _fail(path, f"line {n} tvec", f"is {np.linalg.norm(t):.4g} long; tvec is in metres (DESIGN §8), this "
                  "looks like millimetres")
        rows.append(vals)
    return np.array(rows).reshape(-1, LABEL_COLUMNS)


def frame_from_rows(frame: str, image_path: Path, rows: np.ndarray, mask_path: Path | None) -> FrameLabel:
    """A :class:`FrameLabel` from validated label rows; the camera values are the first row's."""
    first = rows[0]
    fx, fy, sw, sh, u0, v0, iw, ih = first[21:29]
    K = np.array([[fx, 0, u0], [0, fy, v0], [0, 0, 1.0]])
    objs = []
    for r in rows:
        T = transform_from_rvec(r[29:32], r[32:35] * 1000.0)
        kp = r[1:19].reshape(9, 2) * np.array([iw, ih])
        objs.append(ObjectLabel(int(r[0]), T, kp))
    return FrameLabel(frame, image_path, (int(iw), int(ih)), K, (float(sw), float(sh)), tuple(objs), mask_path)
