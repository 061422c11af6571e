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
    std: dict[str, float] = {}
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
    cylinders: int | None = None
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
    spec = load_model(CameraFile, path)
    try:
        return CameraModel(np.array(spec.K), np.array(spec.dist), spec.image_size)
    except ValueError as exc:
        raise ConfigError(path, "K", str(exc)) from None


def load_dome(path: str | Path) -> np.ndarray:
    """``T_det_from_cam`` (4, 4) of a ``dome.yaml``."""
    return np.array(load_model(DomeFile, path).T_det_from_cam, dtype=np.float64)
