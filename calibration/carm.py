"""The C-arm model (``fixtures/carm/*.yaml``): source-isocentre distance, ranges, rotation order, axis speeds.

Geometry at rest (rx = ry = rz = 0): the source sits ``source_isocenter_mm`` below the isocentre, the detector above
it, and the ``src`` axes are parallel to ``iso`` (x lateral, y longitudinal, z up). The C-arm rotates the whole
source-detector assembly about the isocentre by extrinsic angles in ``rotation_order`` (``"xyz"``: rx about the
fixed iso x axis first, then ry about iso y, then rz about iso z). The detector moves along the central ray with the
SID, and the optical camera moves with the detector.

The table frame ``table`` is parallel to ``iso`` with its origin on the table top; the table state ``(tx, ty, tz)`` is
in mm, and ``tz == table.iso_height_mm`` puts the table top level with the isocentre.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from pydantic import Field, model_validator

from xray6d.calibration.config import Strict, load_model
from xray6d.calibration.frames import Pose, make_transform
from xray6d.calibration.rotations import EULER_ORDERS, euler_to_matrix
from xray6d.calibration.xray import XrayProjection


class Range(Strict):
    """A closed interval with a travel speed: degrees and deg/s for rotations, mm and mm/s for lengths."""

    min: float
    max: float
    speed: float | None = Field(default=None, gt=0)

    @model_validator(mode="after")
    def _ordered(self) -> "Range":
        if not self.min <= self.max:
            raise ValueError(f"min ({self.min}) must not exceed max ({self.max})")
        return self

    def contains(self, value: float) -> bool:
        return self.min <= value <= self.max


class CarmAxes(Strict):
    rx: Range
    ry: Range
    rz: Range


class TableModel(Strict):
    iso_height_mm: float
    tx: Range
    ty: Range
    tz: Range


class CarmModel(Strict):
    name: str
    source_isocenter_mm: float = Field(gt=0)
    rotation_order: str = "xyz"
    image_size_px: tuple[int, int] = (960, 742)
    principal_offset_px: tuple[float, float] = (0.0, 0.0)
    sid_mm: Range
    fov_diagonal_mm: Range
    axes: CarmAxes
    table: TableModel
    settle_s: float = Field(default=0.5, ge=0)

    @model_validator(mode="after")
    def _consistent(self) -> "CarmModel":
        if self.rotation_order not in EULER_ORDERS:
            raise ValueError(f"rotation_order {self.rotation_order!r} unknown; allowed: {', '.join(EULER_ORDERS)}")
        if self.sid_mm.min <= self.source_isocenter_mm:
            raise ValueError(f"sid_mm.min ({self.sid_mm.min}) must exceed source_isocenter_mm "
                             f"({self.source_isocenter_mm}): the detector would sit below the isocentre")
        if min(self.image_size_px) <= 0 or self.fov_diagonal_mm.min <= 0:
            raise ValueError("image_size_px and fov_diagonal_mm must be positive")
        return self

    def xray_projection(self, sid_mm: float, fov_diagonal_mm: float) -> XrayProjection:
        """The projection model at a given SID and FOV (square pixels, FOV spread over the fixed image size)."""
        return XrayProjection.from_fov(sid_mm, fov_diagonal_mm, self.image_size_px, self.principal_offset_px)

    def R_iso_from_src(self, rx_deg: float, ry_deg: float, rz_deg: float) -> np.ndarray:
        angles = {"x": rx_deg, "y": ry_deg, "z": rz_deg}
        return euler_to_matrix(np.radians([angles[a] for a in self.rotation_order]), self.rotation_order)

    def T_iso_from_src(self, rx_deg: float, ry_deg: float, rz_deg: float) -> Pose:
        """Pose of the focal spot in the room (iso) frame for the given C-arm angles."""
        R = self.R_iso_from_src(rx_deg, ry_deg, rz_deg)
        return Pose(make_transform(R, R @ np.array([0.0, 0.0, -self.source_isocenter_mm])), "iso", "src")

    def T_iso_from_table(self, tx_mm: float, ty_mm: float, tz_mm: float) -> Pose:
        return Pose(make_transform(np.eye(3), [tx_mm, ty_mm, tz_mm - self.table.iso_height_mm]), "iso", "table")


def load_carm(path: str | Path) -> CarmModel:
    """Load and validate a C-arm model YAML; raises :class:`xray6d.calibration.errors.ConfigError` naming the field."""
    return load_model(CarmModel, path)
