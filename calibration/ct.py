"""CT volumes as a C-arm's cone-beam CT exports them: a DICOM CT Image series in the patient frame (DESIGN §4).

Each slice's ImagePositionPatient / ImageOrientationPatient / PixelSpacing place its voxels in the patient frame
(LPS, mm). A C-arm reconstructs in a patient frame tied to its own room frame: this toolkit's convention, written by
the simulator and documented in docs/formats.md, is that the patient frame's origin is the isocentre at the moment of
the scan and its axes follow a supine, head-first patient (PatientPosition HFS) on the table, so that

    T_iso_from_patient = [[1, 0, 0], [0, 0, 1], [0, -1, 0]]   (L = iso x, P = -iso z, S = iso y)

The series carries it explicitly in the xray6d private block (``PRIV_T_ISO_FROM_PATIENT``, 16 FD, row-major), with
the table position the C-arm reported at the scan (``PRIV_TABLE_MM``), so that a volume can be related to frames
taken after the table moved. A scanner that writes neither is read with the convention above and its table
position supplied by the caller.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pydicom
from pydicom.errors import InvalidDicomError

from xray6d.errors import Xray6dError
from xray6d.calibration.xray import PRIV_TABLE_MM, PRIVATE_CREATOR, PRIVATE_GROUP

CT_SOP_CLASS = "1.2.840.10008.5.1.4.1.1.2"
PRIV_T_ISO_FROM_PATIENT = 0x10  # FD, 16 values: T_iso_from_patient row-major, mm
T_ISO_FROM_PATIENT = np.array([[1.0, 0, 0, 0], [0, 0, 1, 0], [0, -1, 0, 0], [0, 0, 0, 1]])


class CtSeriesError(Xray6dError, ValueError):
    """A CT series is unusable as a volume: missing or inconsistent slices, spacing or orientation."""


@dataclass(frozen=True)
class CtVolume:
    """A CT volume: ``hu`` (slices, rows, cols) float32 in Hounsfield units and ``T_patient_from_index`` (4, 4)
    mapping a voxel index ``(col, row, slice, 1)`` to patient mm. ``table_mm`` the table position the C-arm reported
    at the scan (or None), ``T_iso_from_patient`` (4, 4) where the series records it."""

    hu: np.ndarray
    T_patient_from_index: np.ndarray
    voxel_mm: tuple[float, float, float]  # (col, row, slice) spacing
    table_mm: tuple[float, float, float] | None
    T_iso_from_patient: np.ndarray
    series_uid: str
    folder: Path

    def index_to_patient(self, ijk) -> np.ndarray:
        """Voxel indices (N, 3) as (col, row, slice) to patient mm (N, 3)."""
        ijk = np.asarray(ijk, dtype=np.float64).reshape(-1, 3)
        return ijk @ self.T_patient_from_index[:3, :3].T + self.T_patient_from_index[:3, 3]

    def patient_to_index(self, p) -> np.ndarray:
        p = np.asarray(p, dtype=np.float64).reshape(-1, 3)
        Minv = np.linalg.inv(self.T_patient_from_index)
        return p @ Minv[:3, :3].T + Minv[:3, 3]


def _private(ds, element: int):
    try:
        block = ds.private_block(PRIVATE_GROUP, PRIVATE_CREATOR)
        return block[element].value
    except KeyError:
        return None


def read_ct_series(folder: str | Path, rel_tol: float = 1e-3) -> CtVolume:
    """Read every ``*.dcm`` CT slice of one series in ``folder`` into a :class:`CtVolume`.

    Refuses (:class:`CtSeriesError`, naming the file) a folder with no CT slices, several series, slices that are
    not parallel, pixel spacing or size that changes, a duplicated or a missing slice (a gap larger than the
    spacing).
    """
    folder = Path(folder)
    files = sorted(folder.glob("*.dcm"))
    if not files:
        raise CtSeriesError(f"{folder}: no CT slices (*.dcm) found")
    slices = []
    for f in files:
        try:
            ds = pydicom.dcmread(f)
        except (InvalidDicomError, OSError, EOFError) as exc:
            raise CtSeriesError(f"{f}: not a readable DICOM file ({exc})") from None
        if ds.get("SOPClassUID") != CT_SOP_CLASS:
            raise CtSeriesError(f"{f}: SOPClassUID {ds.get('SOPClassUID')} is not CT Image Storage ({CT_SOP_CLASS})")
        for kw in ("ImagePositionPatient", "ImageOrientationPatient", "PixelSpacing"):
            if kw not in ds:
                raise CtSeriesError(f"{f}: {kw} is missing; the slice cannot be placed in the volume")
        slices.append((f, ds))
    uids = {str(ds.SeriesInstanceUID) for _, ds in slices}
    if len(uids) > 1:
        raise CtSeriesError(f"{folder}: holds {len(uids)} CT series; put one series per folder")
    f0, d0 = slices[0]
    iop = np.array(d0.ImageOrientationPatient, dtype=np.float64)
    row_dir, col_dir = iop[:3], iop[3:]
    normal = np.cross(row_dir, col_dir)
    ps = np.array(d0.PixelSpacing, dtype=np.float64)  # row spacing \ column spacing
    shape = (int(d0.Rows), int(d0.Columns))
    for f, ds in slices:
        if not np.allclose(np.array(ds.ImageOrientationPatient, float), iop, atol=1e-4):
            raise CtSeriesError(f"{f}: ImageOrientationPatient differs from {f0.name}'s; slices must be parallel")
        if not np.allclose(np.array(ds.PixelSpacing, float), ps, rtol=rel_tol):
            raise CtSeriesError(f"{f}: PixelSpacing {list(ds.PixelSpacing)} differs from {f0.name}'s {list(ps)}")
        if (int(ds.Rows), int(ds.Columns)) != shape:
            raise CtSeriesError(f"{f}: {ds.Columns}x{ds.Rows} pixels, but {f0.name} has {shape[1]}x{shape[0]}")
    pos = np.array([np.array(ds.ImagePositionPatient, float) for _, ds in slices])
    depth = pos @ normal
    order = np.argsort(depth)
    depth, pos = depth[order], pos[order]
    slices = [slices[i] for i in order]
    if len(slices) < 2:
        raise CtSeriesError(f"{folder}: a volume needs at least 2 slices, found 1")
    gaps = np.diff(depth)
    dz = float(np.median(gaps))
    if dz <= 0 or np.any(gaps < dz * (1 - 1e-3)):
        k = int(np.argmin(gaps))
        raise CtSeriesError(f"{slices[k + 1][0]}: at the same position as {slices[k][0].name} (duplicate slice)")
    if np.any(gaps > dz * (1 + 1e-3)):
        k = int(np.argmax(gaps))
        raise CtSeriesError(f"{folder}: slice missing between {slices[k][0].name} and {slices[k + 1][0].name} "
                            f"(gap {gaps[k]:.3f} mm, spacing {dz:.3f} mm)")
    off_axis = pos - pos[0] - np.outer(depth - depth[0], normal)
    if np.abs(off_axis).max() > 1e-3 * max(dz, 1.0) + 1e-4:
        raise CtSeriesError(f"{folder}: slice positions do not lie along the slice normal (a tilted gantry or "
                            "sheared stack); resample it first")
    hu = np.empty((len(slices),) + shape, np.float32)
    for k, (f, ds) in enumerate(slices):
        slope, icpt = float(ds.get("RescaleSlope", 1)), float(ds.get("RescaleIntercept", 0))
        hu[k] = ds.pixel_array.astype(np.float32) * slope + icpt
    M = np.eye(4)
    M[:3, 0] = row_dir * ps[1]  # +1 column: along the row direction by the column spacing
    M[:3, 1] = col_dir * ps[0]
    M[:3, 2] = normal * dz
    M[:3, 3] = pos[0]
    table = _private(d0, PRIV_TABLE_MM)
    T = _private(d0, PRIV_T_ISO_FROM_PATIENT)
    T_iso = np.array(T, float).reshape(4, 4) if T is not None else T_ISO_FROM_PATIENT.copy()
    return CtVolume(hu, M, (float(ps[1]), float(ps[0]), dz), None if table is None else tuple(map(float, table)),
                    T_iso, str(d0.SeriesInstanceUID), folder)
