"""Lab fixtures (``fixtures/lab/*.yaml``) and the rigid-transform records of data files (DESIGN §1, §5).

A lab names the C-arm model and the board on its table, and gives the detector camera and its mounting. On the
simulator these are the truth it renders from; on a real rig they are nominal values that only a calibration
(``camera.yaml``, ``dome.yaml``) replaces. This module is geometry only, so that a real run and ``label project`` load
a lab without importing the simulator.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from pydantic import Field, field_validator

from xray6d.calibration.camera import CameraModel
from xray6d.calibration.carm import CarmModel, load_carm
from xray6d.calibration.charuco import BoardSpec, load_board
from xray6d.config import Strict, load_model, resolve_relative
from xray6d.errors import ConfigError
from xray6d.calibration.frames import Pose, make_transform
from xray6d.calibration.rotations import EULER_ORDERS, euler_to_matrix


class PoseSpec(Strict):
    """A rigid transform in a data file: translation in mm, then extrinsic Euler angles in degrees."""

    translation_mm: tuple[float, float, float]
    rotation_deg: tuple[float, float, float] = (0.0, 0.0, 0.0)
    order: str = "xyz"

    @field_validator("order")
    @classmethod
    def _known_order(cls, v: str) -> str:
        if v not in EULER_ORDERS:
            raise ValueError(f"order {v!r} unknown; allowed: {', '.join(EULER_ORDERS)}")
        return v

    @field_validator("translation_mm", "rotation_deg")
    @classmethod
    def _finite(cls, v):
        if not all(np.isfinite(x) for x in v):
            raise ValueError(f"values must be finite, got {list(v)}")
        return v

    def to_pose(self, to: str, frm: str) -> Pose:
        R = euler_to_matrix(np.radians(self.rotation_deg), self.order)
        return Pose(make_transform(R, self.translation_mm), to, frm)


class CameraSpec(Strict):
    K: tuple[tuple[float, float, float], tuple[float, float, float], tuple[float, float, float]]
    dist: list[float] = Field(default_factory=lambda: [0.0] * 5)
    image_size: tuple[int, int]
    #: pinhole (OpenCV's standard family) or fisheye (cv2.fisheye; dist its k1-k4)
    lens: str = "pinhole"

    def to_model(self) -> CameraModel:
        return CameraModel(np.array(self.K), np.array(self.dist), self.image_size, self.lens)


class LabSpec(Strict):
    name: str
    carm: str
    board: str
    knobs: str | None = None
    camera: CameraSpec
    T_det_from_cam: PoseSpec
    T_table_from_board: PoseSpec


@dataclass(frozen=True)
class Lab:
    """A loaded lab fixture. ``knobs_path``: the simulator knobs file it names (None: the simulator's defaults)."""

    path: Path
    name: str
    carm: CarmModel
    board: BoardSpec
    camera: CameraModel
    T_det_from_cam: Pose
    T_table_from_board: Pose
    knobs_path: Path | None


def _load(loader, ref: str, field_name: str, base: Path):
    """Load a file a lab fixture names; I/O trouble is reported against the lab file's field."""
    try:
        return loader(resolve_relative(base, ref))
    except ConfigError:
        raise
    except OSError as exc:
        raise ConfigError(base, field_name, f"cannot read {ref}: {exc}") from None


def load_lab(path: str | Path) -> Lab:
    """Load and validate a lab fixture with the C-arm model and board it names."""
    path = Path(path)
    spec = load_model(LabSpec, path)
    carm = _load(load_carm, spec.carm, "carm", path)
    board = _load(load_board, spec.board, "board", path)
    try:
        camera = spec.camera.to_model()
    except ValueError as exc:
        raise ConfigError(path, "camera", str(exc)) from None
    knobs = resolve_relative(path, spec.knobs) if spec.knobs else None
    return Lab(path, spec.name, carm, board, camera, spec.T_det_from_cam.to_pose("det", "cam"),
               spec.T_table_from_board.to_pose("table", "board"), knobs)
