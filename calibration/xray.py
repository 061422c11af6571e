"""The X-ray projection model of DESIGN §3, built from physical quantities, from a C-arm state, or from DICOM.

The ``src`` frame has its origin at the focal spot, z along the central ray towards the detector, x along image
columns and y along image rows (OpenCV's camera convention). A point projects as ``λ [u v 1]ᵀ = K X_src`` with

    K = [[SID / ps_col, 0, u0], [0, SID / ps_row, v0], [0, 0, 1]]

``ps_row`` and ``ps_col`` are the imager pixel spacings at the detector plane (mm), ``(u0, v0)`` the principal point
in pixels with pixel centres at integer coordinates. The detector frame ``det`` is parallel to ``src`` with its origin
where the central ray meets the detector, so ``T_src_from_det`` is a translation by ``SID`` along z.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from pydicom.multival import MultiValue

from calibration.errors import DicomGeometryError
from calibration.frames import Pose, make_transform

# The private block that carries what legacy XA has no tag for (docs/dicom.md). Writer: hardware/sim/dicom.py.
PRIVATE_GROUP = 0x0071
PRIVATE_CREATOR = "XRAY6D GEOMETRY 1"
PRIV_PRINCIPAL_POINT = 0x01  # FD, 2 values: u0, v0 in pixels (OpenCV convention)
PRIV_RZ_DEG = 0x02  # FD: C-arm rotation about the vertical iso axis, degrees
PRIV_TABLE_MM = 0x03  # FD, 3 values: table tx, ty, tz in mm
PRIV_SOURCE_ISO_MM = 0x04  # FD: distance source to isocentre, mm
PRIV_DETECTOR_MM = 0x05  # FD, 2 values: active detector width, height at the current FOV, mm
PRIV_FOV_DIAG_MM = 0x06  # FD: FOV diagonal at the detector plane, mm
PRIV_ANGLES_DEG = 0x07  # FD, 3 values: rx, ry, rz as the C-arm reported them, degrees


@dataclass(frozen=True)
class XrayProjection:
    """Per-image X-ray intrinsics from physical quantities.

    ``sid_mm``: source-image distance; ``pixel_spacing_mm``: ``(row, col)`` spacing at the detector (DICOM order);
    ``principal_point_px``: ``(u0, v0)``; ``image_size``: ``(width, height)`` pixels.
    """

    sid_mm: float
    pixel_spacing_mm: tuple[float, float]
    principal_point_px: tuple[float, float]
    image_size: tuple[int, int]

    def __post_init__(self):
        if not (np.isfinite(self.sid_mm) and self.sid_mm > 0):
            raise ValueError(f"sid_mm must be positive, got {self.sid_mm}")
        ps = tuple(float(v) for v in self.pixel_spacing_mm)
        if len(ps) != 2 or not all(np.isfinite(v) and v > 0 for v in ps):
            raise ValueError(f"pixel_spacing_mm must be two positive values (row, col), got {self.pixel_spacing_mm}")
        object.__setattr__(self, "pixel_spacing_mm", ps)
        object.__setattr__(self, "principal_point_px", tuple(float(v) for v in self.principal_point_px))
        object.__setattr__(self, "image_size", tuple(int(v) for v in self.image_size))
        object.__setattr__(self, "sid_mm", float(self.sid_mm))

    @classmethod
    def from_fov(
        cls,
        sid_mm: float,
        fov_diagonal_mm: float,
        image_size: tuple[int, int] = (960, 742),
        principal_offset_px: tuple[float, float] = (0.0, 0.0),
    ) -> "XrayProjection":
        """Square pixels with ``ps = FOV_diagonal / hypot(width, height)``; principal point at the image centre
        ``((w - 1) / 2, (h - 1) / 2)`` plus ``principal_offset_px``."""
        w, h = image_size
        ps = float(fov_diagonal_mm) / float(np.hypot(w, h))
        centre = ((w - 1) / 2.0 + principal_offset_px[0], (h - 1) / 2.0 + principal_offset_px[1])
        return cls(sid_mm, (ps, ps), centre, (w, h))

    @property
    def K(self) -> np.ndarray:
        """(3, 3) intrinsics in pixels."""
        ps_row, ps_col = self.pixel_spacing_mm
        u0, v0 = self.principal_point_px
        return np.array([[self.sid_mm / ps_col, 0.0, u0], [0.0, self.sid_mm / ps_row, v0], [0.0, 0.0, 1.0]])

    @property
    def fov_diagonal_mm(self) -> float:
        w, h = self.image_size
        return float(np.hypot(w * self.pixel_spacing_mm[1], h * self.pixel_spacing_mm[0]))

    @property
    def T_src_from_det(self) -> Pose:
        return Pose(make_transform(np.eye(3), [0.0, 0.0, self.sid_mm]), "src", "det")

    def project(self, points_src) -> np.ndarray:
        """Points (N, 3) in ``src`` (mm, z > 0) to pixels (N, 2)."""
        p = np.asarray(points_src, dtype=np.float64).reshape(-1, 3)
        if np.any(p[:, 2] <= 0):
            raise ValueError("points must lie in front of the source (z > 0 in the src frame)")
        q = p @ self.K.T
        return q[:, :2] / q[:, 2:3]

    def pixel_rays(self, uv) -> np.ndarray:
        """Pixels (N, 2) to ray directions (N, 3) in ``src`` with z = 1."""
        uv = np.asarray(uv, dtype=np.float64).reshape(-1, 2)
        K = self.K
        return np.stack([(uv[:, 0] - K[0, 2]) / K[0, 0], (uv[:, 1] - K[1, 2]) / K[1, 1], np.ones(len(uv))], axis=1)


def _numbers(ds, keyword: str) -> list[float] | None:
    """The values of a numeric tag as floats, or None if absent, empty or not numeric."""
    if keyword not in ds:
        return None
    v = ds[keyword].value
    if v is None or v == "":
        return None
    values = list(v) if isinstance(v, (list, tuple, MultiValue)) else [v]
    try:
        return [float(x) for x in values]
    except (TypeError, ValueError):
        return None


def read_private_geometry(ds) -> dict:
    """The xray6d private block as a dict of plain floats (empty if the file has none)."""
    try:
        block = ds.private_block(PRIVATE_GROUP, PRIVATE_CREATOR)
    except KeyError:
        return {}
    out = {}
    names = {
        PRIV_PRINCIPAL_POINT: "principal_point_px",
        PRIV_RZ_DEG: "rz_deg",
        PRIV_TABLE_MM: "table_mm",
        PRIV_SOURCE_ISO_MM: "source_isocenter_mm",
        PRIV_DETECTOR_MM: "detector_mm",
        PRIV_FOV_DIAG_MM: "fov_diagonal_mm",
        PRIV_ANGLES_DEG: "reported_angles_deg",
    }
    for offset, name in names.items():
        try:
            v = block[offset].value
        except KeyError:
            continue
        if isinstance(v, bytes):
            # A file read without the private dictionary keeps FD values as raw bytes.
            v = np.frombuffer(v, dtype="<f8").tolist()
            v = v[0] if len(v) == 1 else v
        out[name] = [float(x) for x in v] if isinstance(v, (list, tuple, MultiValue)) else float(v)
    return out


def xray_from_dicom(
    ds,
    path: str | Path | None = None,
    *,
    sid_mm: float | None = None,
    pixel_spacing_mm: tuple[float, float] | None = None,
    principal_point_px: tuple[float, float] | None = None,
) -> XrayProjection:
    """Build the projection model of one X-ray frame from its DICOM header.

    Reads DistanceSourceToDetector (0018,1110), ImagerPixelSpacing (0018,1164, row\\column), Rows and Columns, and
    the principal point from the xray6d private block (else the image centre, the geometry DICOM XA assumes). The
    keyword arguments supply values a defective export lacks; they are used only when the tag is missing or zero,
    never silently invented. Raises :class:`DicomGeometryError` naming the tag and how to supply it.
    """
    modality = str(ds.get("Modality", "?"))
    sop = ds.get("SOPClassUID", None)
    sop_name = getattr(sop, "name", str(sop)) if sop is not None else "unknown SOP class"
    rows, cols = ds.get("Rows"), ds.get("Columns")
    if not rows or not cols:
        raise DicomGeometryError(path, "Rows/Columns (0028,0010)/(0028,0011)", "missing: not an image")

    sid_values = _numbers(ds, "DistanceSourceToDetector")
    sid = sid_values[0] if sid_values else None
    if sid is None or sid <= 0:
        if sid_mm is None:
            what = "missing" if sid is None else f"is {sid}"
            hint = "" if modality in ("XA", "RF", "DX", "CR", "RG") else (
                f" This is a {modality} file ({sop_name}), not a projection radiograph with source geometry."
            )
            raise DicomGeometryError(
                path, "DistanceSourceToDetector (0018,1110)",
                f"{what}; the SID is needed to build K.{hint} Supply it with sid_mm= (CLI: --sid MM).",
            )
        sid = float(sid_mm)

    ps = _numbers(ds, "ImagerPixelSpacing")
    if ps is None or len(ps) != 2 or min(ps) <= 0:
        if pixel_spacing_mm is None:
            what = "missing" if ps is None else "is " + "\\".join(f"{v:g}" for v in ps)
            note = ""
            if "PixelSpacing" in ds:
                note = (" PixelSpacing (0028,0030) is present but is calibrated at the patient plane, not the"
                        " detector, so it is not used.")
            raise DicomGeometryError(
                path, "ImagerPixelSpacing (0018,1164)",
                f"{what}; the detector pixel spacing (row\\column, mm) is needed to build K.{note}"
                " Supply it with pixel_spacing_mm=(row, col) (CLI: --pixel-spacing ROW,COL).",
            )
        ps = list(pixel_spacing_mm)

    if principal_point_px is None:
        priv = read_private_geometry(ds)
        principal_point_px = tuple(priv.get("principal_point_px", ((int(cols) - 1) / 2.0, (int(rows) - 1) / 2.0)))
    return XrayProjection(float(sid), (float(ps[0]), float(ps[1])), principal_point_px, (int(cols), int(rows)))
