"""The C-arm's cone-beam CT of a calibration dome, exported as a DICOM CT Image series (DESIGN §5).

A real C-arm reconstructs a volume from a rotational sweep. The simulator skips the projections and samples the
dome's exact geometry instead: each voxel gets the area fraction of foam and plastic it holds (partial volume, from
a linear ramp of the signed distance over one voxel), then the reconstruction's blur and noise (``CbctKnobs``). The
volume is a cube centred on the isocentre in the patient frame of :mod:`xray6d.calibration.ct`; only calibration domes are
rendered (instruments are not part of the CBCT model).
"""

from __future__ import annotations

import datetime as _dt

import numpy as np
from pydicom.dataset import Dataset
from pydicom.uid import generate_uid
from scipy import ndimage

from xray6d.calibration.ct import CT_SOP_CLASS, PRIV_T_ISO_FROM_PATIENT, T_ISO_FROM_PATIENT
from xray6d.calibration.frames import Pose, invert_transform
from xray6d.calibration.targets import Dome
from xray6d.calibration.xray import PRIV_TABLE_MM, PRIVATE_CREATOR, PRIVATE_GROUP
from xray6d.hardware.sim.dicom import UID_PREFIX, base_dataset, ds_string
from xray6d.hardware.sim.knobs import CbctKnobs

AIR_HU = -1000.0


def _ramp(signed_distance: np.ndarray, voxel: float) -> np.ndarray:
    return np.clip(0.5 - signed_distance / voxel, 0.0, 1.0)


def dome_hu(dome: Dome, p_dome: np.ndarray, voxel_mm: float) -> np.ndarray:
    """HU at points (..., 3) of the dome frame with partial volume over a voxel of ``voxel_mm``."""
    s = dome.spec
    foam_mm, plastic_mm = dome.geometry.signed_distances(p_dome)
    # The ramp is monotone, so the union's nearest distance gives each voxel its largest cylinder fraction.
    foam, plastic = _ramp(foam_mm, voxel_mm), _ramp(plastic_mm, voxel_mm)
    return AIR_HU + (s.foam_hu - AIR_HU) * foam + (s.plastic_hu - s.foam_hu) * plastic


def cbct_volume(domes: list[tuple[Pose, Dome]], knobs: CbctKnobs, rng: np.random.Generator
                ) -> tuple[np.ndarray, np.ndarray]:
    """(HU volume (slices, rows, cols) float32, ``T_patient_from_index`` (4, 4)).

    ``domes``: (``T_iso_from_dome`` at the scan, dome) for each dome on the table.
    """
    v = knobs.voxel_mm
    n = int(round(knobs.volume_mm / v))
    first = -(n - 1) / 2 * v
    M = np.diag([v, v, v, 1.0])
    M[:3, 3] = first
    hu = np.full((n, n, n), AIR_HU, np.float32)
    axis = first + v * np.arange(n)
    for T_iso_from_dome, dome in domes:
        T_dome_from_patient = invert_transform(T_iso_from_dome.matrix) @ T_ISO_FROM_PATIENT
        # Only the voxels of the dome's bounding box need the geometry; the rest is air.
        R = dome.spec.sphere_radius_mm
        box = np.array([[x, y, z] for x in (-R, R) for y in (-R, R) for z in (0, dome.spec.height_mm)])
        T_patient_from_dome = invert_transform(T_dome_from_patient)
        pb = box @ T_patient_from_dome[:3, :3].T + T_patient_from_dome[:3, 3]
        lo = np.clip(np.searchsorted(axis, pb.min(0) - 2 * v) - 1, 0, n)
        hi = np.clip(np.searchsorted(axis, pb.max(0) + 2 * v) + 1, 0, n)
        if np.any(hi <= lo):
            continue
        xs, ys = axis[lo[0]:hi[0]], axis[lo[1]:hi[1]]
        X, Y = np.meshgrid(xs, ys)  # (rows, cols): x along columns, y along rows
        for k in range(lo[2], hi[2]):
            p = np.stack([X, Y, np.full_like(X, axis[k])], -1)
            p_dome = p @ T_dome_from_patient[:3, :3].T + T_dome_from_patient[:3, 3]
            block = dome_hu(dome, p_dome, v).astype(np.float32)
            sub = hu[k, lo[1]:hi[1], lo[0]:hi[0]]
            np.maximum(sub, block, out=sub)
    if knobs.blur_sigma_mm > 0:
        hu = ndimage.gaussian_filter(hu, knobs.blur_sigma_mm / v, mode="nearest")
    if knobs.noise_hu > 0:
        hu += rng.normal(0.0, knobs.noise_hu, hu.shape).astype(np.float32)
    return hu, M


def build_ct_series(hu: np.ndarray, T_patient_from_index: np.ndarray, table_mm: tuple[float, float, float], *,
                    study_uid: str, when: _dt.datetime | None = None, device: str = "xray6d carm-sim"
                    ) -> list[Dataset]:
    """One CT Image dataset per slice: int16 HU (rescale 1, 0), patient frame per :mod:`xray6d.calibration.ct`, the
    reported table position and ``T_iso_from_patient`` in the private block."""
    when = when or _dt.datetime.now()  # one acquisition time for the whole series
    series_uid = generate_uid(prefix=UID_PREFIX)
    frame_uid = generate_uid(prefix=UID_PREFIX)
    v = T_patient_from_index[0, 0], T_patient_from_index[1, 1], T_patient_from_index[2, 2]
    stored = np.clip(np.round(hu), -32768, 32767).astype(np.int16)
    out = []
    for k in range(hu.shape[0]):
        ds = base_dataset(CT_SOP_CLASS, "CT", study_uid=study_uid, series_uid=series_uid, series_number=2,
                          instance_number=k + 1, when=when, device=device)
        ds.ImageType = ["DERIVED", "SECONDARY", "AXIAL"]
        ds.AcquisitionDate, ds.AcquisitionTime = ds.ContentDate, ds.ContentTime
        ds.SeriesDescription = "CBCT calibration dome"
        ds.AcquisitionNumber = 1
        ds.PatientPosition = "HFS"
        ds.FrameOfReferenceUID = frame_uid
        ds.PositionReferenceIndicator = ""
        ds.ImageOrientationPatient = ["1", "0", "0", "0", "1", "0"]
        pos = T_patient_from_index[:3, :3] @ [0, 0, k] + T_patient_from_index[:3, 3]
        ds.ImagePositionPatient = [ds_string(float(x)) for x in pos]
        ds.SliceLocation = ds_string(float(pos[2]))
        ds.PixelSpacing = [ds_string(float(v[1])), ds_string(float(v[0]))]  # row spacing \ column spacing
        ds.SliceThickness = ds_string(float(v[2]))
        ds.KVP = "90"
        ds.ConvolutionKernel = "SIM"
        ds.set_pixel_data(np.ascontiguousarray(stored[k]), "MONOCHROME2", bits_stored=16)
        ds.RescaleIntercept = "0"
        ds.RescaleSlope = "1"
        ds.RescaleType = "HU"
        block = ds.private_block(PRIVATE_GROUP, PRIVATE_CREATOR, create=True)
        block.add_new(PRIV_TABLE_MM, "FD", [float(t) for t in table_mm])
        block.add_new(PRIV_T_ISO_FROM_PATIENT, "FD", [float(x) for x in T_ISO_FROM_PATIENT.reshape(-1)])
        out.append(ds)
    return out
