"""The calibration result files (DESIGN §7): ``camera.yaml`` and ``dome.yaml``, written by ``calibrate``, read by
``calibrate dome`` and ``label project``. Strict schemas: an unknown key or a malformed matrix names the file and field.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from pydantic import field_validator

from xray6d.calibration.camera import CameraModel
from xray6d.config import Strict, load_model
from xray6d.errors import ConfigError
from xray6d.calibration.frames import check_transform


class CameraFile(Strict):
    K: tuple[tuple[float, float, float], tuple[float, float, float], tuple[float, float, float]]
    dist: list[float]
    image_size: tuple[int, int]
    rms_px: float
    #: calibrate camera --model: standard (5 coefficients), rational (8), thin-prism (12), tilted (14), fisheye (4,
    #: cv2.fisheye's k1-k4)
    model: str = "standard"
    std: dict[str, float] = {}
    #: (4 + n, 4 + n) covariance of fx, fy, cx, cy and the n >= 5 coefficients (calibrate camera writes it; older
    #: files lack it)
    cov: list[list[float]] | None = None
    #: where the calibration has points, and the model's predicted uncertainty across the image
    coverage: dict | None = None
    target: str = ""
    session: str | None = None
    views_used: list[str] = []
    per_view: list[dict] = []


class DomeFile(Strict):
    T_det_from_cam: list[list[float]]
    residual_mm: float
    rms_px: float
    std_mm: tuple[float, float, float] | None = None
    std_deg: tuple[float, float, float] | None = None
    #: (6, 6) covariance of T_det_from_cam's rotation vector (rad) and translation (mm)
    cov: list[list[float]] | None = None
    #: (6, 4 + n) derivative of that rotation vector and translation by the camera's fx, fy, cx, cy and coefficients
    d_intrinsics: list[list[float]] | None = None
    cylinders: int | None = None
    #: how the dome file's geometry was fitted to the CT (voxels, blur_mm, rms_hu, moved_mm; calibration.dome.fit_dome_ct)
    ct_fit: dict | None = None
    session: str | None = None
    camera: str | None = None
    views_used: list[str] = []
    per_view: list[dict] = []

    @field_validator("T_det_from_cam")
    @classmethod
    def _rigid(cls, v):
        check_transform(np.array(v, dtype=np.float64))
        return v


def load_camera(path: str | Path) -> CameraModel:
    """The camera model of a ``camera.yaml``."""
    from xray6d.calibration.intrinsics import MODELS, lens_of

    spec = load_model(CameraFile, path)
    if spec.model not in MODELS:
        raise ConfigError(path, "model", f"{spec.model!r} unknown; allowed: {', '.join(MODELS)}")
    try:
        return CameraModel(np.array(spec.K), np.array(spec.dist), spec.image_size, lens_of(spec.model))
    except ValueError as exc:
        raise ConfigError(path, "K", str(exc)) from None


def load_dome(path: str | Path) -> np.ndarray:
    """``T_det_from_cam`` (4, 4) of a ``dome.yaml``."""
    return np.array(load_model(DomeFile, path).T_det_from_cam, dtype=np.float64)


def _matrix(path, field: str, value, shape: tuple[int, int], what: str) -> np.ndarray | None:
    """A file's matrix ``field`` as a float array of ``shape``, or None where the file has none; anything else
    (ragged, another shape, not finite) names the file and field."""
    if value is None:
        return None
    try:
        m = np.array(value, dtype=np.float64)
    except ValueError:
        m = np.zeros(0)
    if m.shape != shape or not np.all(np.isfinite(m)):
        raise ConfigError(path, field, f"must be a finite {shape[0]}x{shape[1]} matrix{what}, got shape {m.shape}")
    return m


def read_camera_covariance(path: str | Path) -> np.ndarray | None:
    """(4 + n, 4 + n) covariance of fx, fy, cx, cy and the n >= 5 coefficients from a ``camera.yaml``: its ``cov``,
    else the square of its ``std`` (a file from before ``cov`` was written), else None (no uncertainty given: taken
    as exact)."""
    from xray6d.calibration.intrinsics import intrinsic_names, lens_of

    spec = load_model(CameraFile, path)
    names = intrinsic_names(len(spec.dist), lens_of(spec.model))
    cov = _matrix(path, "cov", spec.cov, (len(names), len(names)), f" ({', '.join(names)})")
    if cov is None and all(k in spec.std for k in names):
        cov = np.diag([spec.std[k] ** 2 for k in names])
    return cov


def read_dome_covariance(path: str | Path) -> tuple[np.ndarray | None, np.ndarray | None]:
    """(covariance (6, 6) of ``T_det_from_cam``'s rotation vector (rad) and translation (mm), its derivative by the
    camera's intrinsics (6, 4 + n)) from a ``dome.yaml``: its ``cov``, else the square of ``std_deg`` and ``std_mm``,
    else None (taken as exact); ``d_intrinsics`` or None."""
    spec = load_model(DomeFile, path)
    cov = _matrix(path, "cov", spec.cov, (6, 6), " (rotation vector rad, translation mm)")
    if cov is None and spec.std_mm is not None and spec.std_deg is not None:
        cov = np.diag(np.r_[np.radians(spec.std_deg), spec.std_mm] ** 2)
    n = len(spec.d_intrinsics[0]) if spec.d_intrinsics and isinstance(spec.d_intrinsics[0], list) else 9
    if n not in (8, 9, 12, 16, 18):
        raise ConfigError(path, "d_intrinsics", f"must have 8, 9, 12, 16 or 18 columns (fx, fy, cx, cy and a camera "
                          f"model's coefficients), got {n}")
    return cov, _matrix(path, "d_intrinsics", spec.d_intrinsics, (6, n), "")
