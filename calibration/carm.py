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

from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
from pydantic import Field, model_validator

from xray6d.config import Strict, load_model
from xray6d.calibration.frames import Pose, make_transform
from xray6d.calibration.rotations import EULER_ORDERS, euler_to_matrix
from xray6d.calibration.xray import T_src_from_det, XrayProjection

CARM_AXES = ("rx", "ry", "rz", "sid", "fov")
TABLE_AXES = ("tx", "ty", "tz")
AXES = CARM_AXES + TABLE_AXES


@dataclass(frozen=True)
class RigState:
    """C-arm angles (deg), SID and FOV diagonal (mm), table position (mm)."""

    rx: float = 0.0
    ry: float = 0.0
    rz: float = 0.0
    sid: float = 1100.0
    fov: float = 300.0
    tx: float = 0.0
    ty: float = 0.0
    tz: float = 700.0

    def to_dict(self) -> dict:
        return {k: float(v) for k, v in asdict(self).items()}

    @classmethod
    def of(cls, state: "RigState | dict") -> "RigState":
        """A state, or a journal's ``commanded``/``readback`` dict (its axes; other keys ignored)."""
        if isinstance(state, cls):
            return state
        return cls(**{a: float(state[a]) for a in AXES if a in state})

    def carm(self) -> tuple[float, ...]:
        return tuple(getattr(self, a) for a in CARM_AXES)

    def table(self) -> tuple[float, ...]:
        return tuple(getattr(self, a) for a in TABLE_AXES)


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
    #: a flat panel read at its native pitch, ``(row, col)`` mm at the detector, square or not: the FOV then selects
    #: the centred part of the panel that is read out (the image shrinks with it) instead of spreading over
    #: ``image_size_px``, which is then the whole panel. None: the image keeps ``image_size_px`` at every FOV, and
    #: the FOV sets a square spacing (DESIGN §3).
    pixel_pitch_mm: tuple[float, float] | None = None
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
        if self.pixel_pitch_mm is not None:
            if not all(0.01 <= v <= 5.0 for v in self.pixel_pitch_mm):
                raise ValueError(f"pixel_pitch_mm {list(self.pixel_pitch_mm)}: allowed 0.01 to 5 mm per axis "
                                 "(row, col)")
            panel = self.panel_diagonal_mm
            if self.fov_diagonal_mm.max > panel + 0.5:
                raise ValueError(f"fov_diagonal_mm.max ({self.fov_diagonal_mm.max:g}) exceeds the panel's diagonal "
                                 f"({panel:.1f} mm = image_size_px at pixel_pitch_mm); allowed up to {panel:.1f}")
        return self

    @property
    def panel_diagonal_mm(self) -> float:
        """The whole panel's diagonal at the detector (mm): ``image_size_px`` at ``pixel_pitch_mm``."""
        (w, h), (pr, pc) = self.image_size_px, self.pixel_pitch_mm or (0.0, 0.0)
        return float(np.hypot(w * pc, h * pr))

    def xray_projection(self, sid_mm: float, fov_diagonal_mm: float) -> XrayProjection:
        """The projection model at a given SID and FOV diagonal (mm).

        Without ``pixel_pitch_mm``: square pixels, the FOV spread over the fixed ``image_size_px``. With it: the
        panel's pitch, and the centred region of the panel whose diagonal is the FOV, its pixel counts rounded to
        even so that the principal point stays on the panel's centre.
        """
        if self.pixel_pitch_mm is None:
            return XrayProjection.from_fov(sid_mm, fov_diagonal_mm, self.image_size_px, self.principal_offset_px)
        w, h = self.image_size_px
        share = min(float(fov_diagonal_mm) / self.panel_diagonal_mm, 1.0)
        size = tuple(max(2, int(round(n * share / 2.0)) * 2) if n * share < n - 1 else n for n in (w, h))
        centre = ((size[0] - 1) / 2.0 + self.principal_offset_px[0], (size[1] - 1) / 2.0 + self.principal_offset_px[1])
        return XrayProjection(float(sid_mm), tuple(float(v) for v in self.pixel_pitch_mm), centre, size)

    def R_iso_from_src(self, rx_deg: float, ry_deg: float, rz_deg: float) -> np.ndarray:
        angles = {"x": rx_deg, "y": ry_deg, "z": rz_deg}
        return euler_to_matrix(np.radians([angles[a] for a in self.rotation_order]), self.rotation_order)

    def T_iso_from_src(self, rx_deg: float, ry_deg: float, rz_deg: float) -> Pose:
        """Pose of the focal spot in the room (iso) frame for the given C-arm angles."""
        R = self.R_iso_from_src(rx_deg, ry_deg, rz_deg)
        return Pose(make_transform(R, R @ np.array([0.0, 0.0, -self.source_isocenter_mm])), "iso", "src")

    def T_iso_from_table(self, tx_mm: float, ty_mm: float, tz_mm: float) -> Pose:
        return Pose(make_transform(np.eye(3), [tx_mm, ty_mm, tz_mm - self.table.iso_height_mm]), "iso", "table")

    # The forward kinematics: where the room and the table are seen from the focal spot and from the detector at a
    # rig state (RigState, or a journal's state dict). The one place the C-arm's angles and SID become poses.

    def T_src_from_iso(self, state: "RigState | dict") -> Pose:
        s = RigState.of(state)
        return self.T_iso_from_src(s.rx, s.ry, s.rz).inverse()

    def T_det_from_iso(self, state: "RigState | dict") -> Pose:
        """The isocentre seen from the detector: the source's view moved along the central ray by the SID."""
        s = RigState.of(state)
        return T_src_from_det(s.sid).inverse() @ self.T_src_from_iso(s)

    def T_src_from_table(self, state: "RigState | dict") -> Pose:
        s = RigState.of(state)
        return self.T_src_from_iso(s) @ self.T_iso_from_table(s.tx, s.ty, s.tz)


def load_carm(path: str | Path) -> CarmModel:
    """Load and validate a C-arm model YAML; raises :class:`xray6d.errors.ConfigError` naming the field."""
    return load_model(CarmModel, path)
