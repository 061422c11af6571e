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

from xray6d.errors import DicomGeometryError
from xray6d.calibration.frames import Pose, make_transform, transform_points

# The private block that carries what legacy XA has no tag for (docs/formats.md, "DICOM"). Writer: hardware/sim/dicom.py.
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

    ``source_offset_mm``: where the focal spot really is against where those put it, in the detector's axes (x along
    columns, y along rows, z along the central ray towards the detector), as a flexing C-arm moves it
    (``calibrate xray`` measures it per pose). The detector and its pixels stay: the principal point moves by the
    offset's lateral part, the SID shortens by its axial part, and ``src`` moves with the focal spot (its axes stay
    the detector's), so ``K`` and ``T_src_from_det`` both include it. Zero: the header's geometry.
    """

    sid_mm: float
    pixel_spacing_mm: tuple[float, float]
    principal_point_px: tuple[float, float]
    image_size: tuple[int, int]
    source_offset_mm: tuple[float, float, float] = (0.0, 0.0, 0.0)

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
        off = tuple(float(v) for v in self.source_offset_mm)
        if len(off) != 3 or not all(np.isfinite(off)) or not abs(off[2]) < 0.5 * self.sid_mm:
            raise ValueError(f"source_offset_mm must be three finite values (mm) well inside the SID, got "
                             f"{self.source_offset_mm}")
        object.__setattr__(self, "source_offset_mm", off)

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
        dx, dy, dz = self.source_offset_mm
        f = self.sid_mm - dz
        return np.array([[f / ps_col, 0.0, u0 + dx / ps_col], [0.0, f / ps_row, v0 + dy / ps_row], [0.0, 0.0, 1.0]])

    @property
    def fov_diagonal_mm(self) -> float:
        w, h = self.image_size
        return float(np.hypot(w * self.pixel_spacing_mm[1], h * self.pixel_spacing_mm[0]))

    @property
    def T_src_from_det(self) -> Pose:
        """The detector seen from the focal spot: the SID along the central ray, less the source offset."""
        if not any(self.source_offset_mm):
            return T_src_from_det(self.sid_mm)
        dx, dy, dz = self.source_offset_mm
        return Pose(make_transform(np.eye(3), [-dx, -dy, self.sid_mm - dz]), "src", "det")

    def project(self, points_src) -> np.ndarray:
        """Points (N, 3) in ``src`` (mm, z > 0) to pixels (N, 2) (:func:`project`)."""
        p = np.asarray(points_src, dtype=np.float64).reshape(-1, 3)
        if np.any(p[:, 2] <= 0):
            raise ValueError("points must lie in front of the source (z > 0 in the src frame)")
        return project(self.K, None, p)

    def pixel_rays(self, uv) -> np.ndarray:
        """Pixels (N, 2) to ray directions (N, 3) in ``src`` with z = 1 (:func:`pixel_rays`)."""
        return pixel_rays(self.K, uv)


def T_src_from_det(sid_mm: float) -> Pose:
    """The detector seen from the focal spot: parallel to ``src``, ``sid_mm`` along the central ray."""
    return Pose(make_transform(np.eye(3), [0.0, 0.0, float(sid_mm)]), "src", "det")


def project(K: np.ndarray, T_src_from_obj: np.ndarray | None, points_mm: np.ndarray) -> np.ndarray:
    """The projection of DESIGN §3: (N, 3) points in ``obj`` (mm) to (N, 2) pixels, ``λ [u v 1]ᵀ = K (R X + t)``.

    ``K`` (3, 3) may be any affine intrinsic matrix (last row 0 0 1), as rotation or shear augmentation and crop
    windows make it; ``T_src_from_obj`` (4, 4) mm, or None for points already in ``src``. Points behind the source
    project through it (no check: callers that need z > 0 test it where it matters to them).
    """
    p = np.asarray(points_mm, dtype=np.float64) if T_src_from_obj is None else transform_points(T_src_from_obj,
                                                                                                points_mm)
    q = p.reshape(-1, 3) @ np.asarray(K, dtype=np.float64).T
    return q[:, :2] / q[:, 2:3]


def pixel_rays(K: np.ndarray, uv) -> np.ndarray:
    """The inverse of :func:`project`: pixels (N, 2) to ray directions (N, 3) in ``src`` with z = 1, so that the
    point at depth z mm on pixel ``uv`` is ``z * ray``. ``K`` (3, 3) any affine intrinsic matrix."""
    uv = np.asarray(uv, dtype=np.float64).reshape(-1, 2)
    K = np.asarray(K, dtype=np.float64)
    if K[0, 1] == 0 and K[1, 0] == 0:  # the DICOM header's K: the closed form, exact to the last bit
        return np.stack([(uv[:, 0] - K[0, 2]) / K[0, 0], (uv[:, 1] - K[1, 2]) / K[1, 1], np.ones(len(uv))], axis=1)
    rays = np.c_[uv, np.ones(len(uv))] @ np.linalg.inv(K).T
    return rays / rays[:, 2:3]


#: Plausible ranges of the geometry read from a header; a value outside is a defective export, not a C-arm.
SID_RANGE_MM = (300.0, 2500.0)
SPACING_RANGE_MM = (0.01, 5.0)

#: The functional-group sequences of an enhanced multi-frame object, searched per frame before the top level.
_PER_FRAME = "PerFrameFunctionalGroupsSequence"
_SHARED = "SharedFunctionalGroupsSequence"


def _in_groups(item, keyword: str):
    """The element ``keyword`` inside one functional-groups item (one macro level down), or None."""
    if keyword in item:
        return item[keyword]
    for elem in item:
        if elem.VR == "SQ" and elem.value:
            for sub in elem.value:
                if keyword in sub:
                    return sub[keyword]
    return None


def frame_element(ds, keyword: str, frame: int = 0):
    """The element ``keyword`` as it applies to frame ``frame`` (0-based) of ``ds``.

    Enhanced multi-frame objects (Enhanced XA/XRF, DX) carry geometry per frame in
    PerFrameFunctionalGroupsSequence (5200,9230) or once in SharedFunctionalGroupsSequence (5200,9229), each macro
    one sequence level down (ImagerPixelSpacing in FramePixelDataPropertiesSequence, DistanceSourceToDetector in
    XRayGeometrySequence); legacy objects, single- or multi-frame, hold one value at the top level. Searched in that
    order; None when absent everywhere.
    """
    per_frame = ds.get(_PER_FRAME)
    if per_frame is not None and frame < len(per_frame):
        found = _in_groups(per_frame[frame], keyword)
        if found is not None:
            return found
    shared = ds.get(_SHARED)
    if shared:
        found = _in_groups(shared[0], keyword)
        if found is not None:
            return found
    return ds[keyword] if keyword in ds else None


def _numbers(ds, keyword: str, frame: int = 0) -> list[float] | None:
    """The values of a numeric tag (for ``frame``) as floats, or None if absent, empty or not numeric."""
    elem = frame_element(ds, keyword, frame)
    if elem is None:
        return None
    v = elem.value
    if v is None or v == "":
        return None
    values = list(v) if isinstance(v, (list, tuple, MultiValue)) else [v]
    try:
        return [float(x) for x in values]
    except (TypeError, ValueError):
        return None


def _fmt(values) -> str:
    return "\\".join(f"{v:g}" for v in values)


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
    frame: int = 0,
    sid_mm: float | None = None,
    pixel_spacing_mm: tuple[float, float] | None = None,
    principal_point_px: tuple[float, float] | None = None,
) -> XrayProjection:
    """Build the projection model of one X-ray frame from its DICOM header.

    Reads DistanceSourceToDetector (0018,1110), ImagerPixelSpacing (0018,1164, row\\column), Rows and Columns, and
    the principal point from the xray6d private block (else the image centre, the geometry DICOM XA assumes), for
    ``frame`` (0-based) of a multi-frame object (:func:`frame_element`). The keyword arguments supply values a
    defective export lacks; they are used only when the tag is missing or zero, never silently invented.

    Every value is range-checked (SID 300-2500 mm, spacing 0.01-5 mm, principal point within one image size of the
    image): a NaN, an infinity or a 1e308 is a defective header, never a K. Raises :class:`DicomGeometryError`
    naming the tag and how to supply it.
    """
    modality = str(ds.get("Modality", "?"))
    sop = ds.get("SOPClassUID", None)
    sop_name = getattr(sop, "name", str(sop)) if sop is not None else "unknown SOP class"
    rows, cols = ds.get("Rows"), ds.get("Columns")
    if not rows or not cols:
        raise DicomGeometryError(path, "Rows/Columns (0028,0010)/(0028,0011)", "missing: not an image")
    not_projection = "" if modality in ("XA", "RF", "DX", "CR", "RG", "MG", "IO", "PX") else (
        f" This is a {modality} file ({sop_name}), not a projection radiograph with source geometry"
        + (": a CT slice, not a projection." if modality == "CT" else ".")
    )

    sid_values = _numbers(ds, "DistanceSourceToDetector", frame)
    sid = sid_values[0] if sid_values else None
    if sid is None or sid == 0:
        if sid_mm is None:
            what = "missing" if sid is None else f"is {sid:g}"
            raise DicomGeometryError(
                path, "DistanceSourceToDetector (0018,1110)",
                f"{what}; the SID is needed to build K.{not_projection} Supply it with sid_mm= (CLI: --sid MM).",
            )
        sid = float(sid_mm)
        _check_range(path, "--sid", sid, SID_RANGE_MM, "mm")
    else:
        _check_range(path, "DistanceSourceToDetector (0018,1110)", sid, SID_RANGE_MM, "mm",
                     " (override a wrong header with --sid MM)")

    ps = _numbers(ds, "ImagerPixelSpacing", frame)
    if ps is None or len(ps) != 2 or min(ps) == 0:
        if pixel_spacing_mm is None:
            what = "missing" if ps is None else "is " + _fmt(ps)
            note = ""
            if "PixelSpacing" in ds:
                note = (" PixelSpacing (0028,0030) is present but is calibrated at the patient plane, not the"
                        " detector, so it is not used.")
            raise DicomGeometryError(
                path, "ImagerPixelSpacing (0018,1164)",
                f"{what}; the detector pixel spacing (row\\column, mm) is needed to build K.{note}{not_projection}"
                " Supply it with pixel_spacing_mm=(row, col) (CLI: --pixel-spacing ROW,COL).",
            )
        ps = [float(v) for v in pixel_spacing_mm]
        if len(ps) != 2:
            raise DicomGeometryError(path, "--pixel-spacing", f"is {_fmt(ps)}; give two values ROW,COL in mm")
        for v in ps:
            _check_range(path, "--pixel-spacing", v, SPACING_RANGE_MM, "mm")
    else:
        for v in ps:
            _check_range(path, "ImagerPixelSpacing (0018,1164)", v, SPACING_RANGE_MM, "mm",
                         " (override a wrong header with --pixel-spacing ROW,COL)")

    if principal_point_px is None:
        priv = read_private_geometry(ds)
        principal_point_px = tuple(priv.get("principal_point_px", ((int(cols) - 1) / 2.0, (int(rows) - 1) / 2.0)))
        tag = f"private principal point ({PRIVATE_GROUP:04X},xx{PRIV_PRINCIPAL_POINT:02X})"
    else:
        tag = "principal point"
    if len(principal_point_px) != 2:
        raise DicomGeometryError(path, tag, f"has {len(principal_point_px)} values; allowed: 2 (u0, v0)")
    for v, size, axis in zip(principal_point_px, (int(cols), int(rows)), ("u0", "v0")):
        _check_range(path, f"{tag} {axis}", float(v), (-float(size), 2.0 * size), "px",
                     " (the image spans 0 to its size)")
    return XrayProjection(float(sid), (float(ps[0]), float(ps[1])), tuple(float(v) for v in principal_point_px),
                          (int(cols), int(rows)))


def _check_range(path, tag: str, value: float, allowed: tuple[float, float], unit: str, hint: str = "") -> None:
    if not (np.isfinite(value) and allowed[0] <= value <= allowed[1]):
        raise DicomGeometryError(path, tag, f"is {value:g} {unit}; allowed: {allowed[0]:g} to {allowed[1]:g} {unit}"
                                 f"{hint}")
