"""DICOM XA writer for simulated exposures (legacy X-Ray Angiographic Image, DESIGN §4).

16 bits allocated, 12 stored, MONOCHROME2, Explicit VR Little Endian. Geometry in standard tags; what legacy XA has
no tag for goes in the xray6d private block (layout in ``calibration.xray`` and docs/formats.md). Files carry no
patient identity: the patient is the phantom ``XRAY6D^PHANTOM``. Writes are atomic: a temporary file in the target
folder, fsync, rename.
"""

from __future__ import annotations

import datetime as _dt
from pathlib import Path

import numpy as np
from pydicom.dataset import Dataset, FileMetaDataset
from pydicom.uid import ExplicitVRLittleEndian, PYDICOM_IMPLEMENTATION_UID, generate_uid

from xray6d.atomic import atomic_open
from xray6d.calibration.xray import (
    PRIV_ANGLES_DEG, PRIV_DETECTOR_MM, PRIV_FOV_DIAG_MM, PRIV_PRINCIPAL_POINT, PRIV_RZ_DEG, PRIV_SOURCE_ISO_MM,
    PRIV_TABLE_MM, PRIVATE_CREATOR, PRIVATE_GROUP, XrayProjection,
)

XA_SOP_CLASS = "1.2.840.10008.5.1.4.1.1.12.1"
#: UID root for instances made by the simulator; pydicom's registered root keeps them globally unique.
UID_PREFIX = "1.2.826.0.1.3680043.8.498."


def ds_string(value: float) -> str:
    """A DS string of at most 16 characters holding ``value`` as precisely as fits."""
    for digits in range(12, 2, -1):
        s = f"{value:.{digits}g}"
        if len(s) <= 16:
            return s
    raise ValueError(f"cannot encode {value} as DS")


def base_dataset(sop_class: str, modality: str, *, study_uid: str, series_uid: str, series_number: int,
                 instance_number: int, when: _dt.datetime | None = None, device: str = "xray6d carm-sim") -> Dataset:
    """The modules every simulated object shares: file meta (Explicit VR Little Endian), SOP common, the phantom
    patient, study, series and equipment; dates and times from ``when`` (now when None)."""
    when = when or _dt.datetime.now()
    date, time = when.strftime("%Y%m%d"), when.strftime("%H%M%S.%f")
    meta = FileMetaDataset()
    meta.MediaStorageSOPClassUID = sop_class
    meta.MediaStorageSOPInstanceUID = generate_uid(prefix=UID_PREFIX)
    meta.TransferSyntaxUID = ExplicitVRLittleEndian
    meta.ImplementationClassUID = PYDICOM_IMPLEMENTATION_UID

    ds = Dataset()
    ds.file_meta = meta
    ds.SOPClassUID = sop_class
    ds.SOPInstanceUID = meta.MediaStorageSOPInstanceUID
    ds.SpecificCharacterSet = "ISO_IR 100"
    ds.StudyDate = ds.SeriesDate = ds.ContentDate = date
    ds.StudyTime = ds.SeriesTime = ds.ContentTime = time
    ds.Modality = modality
    ds.Manufacturer = "xray6d"
    ds.ManufacturerModelName = device
    ds.DeviceSerialNumber = "SIM-0001"
    ds.SoftwareVersions = "xray6d"
    ds.ReferringPhysicianName = ""
    ds.AccessionNumber = ""
    ds.StudyID = "1"
    ds.StudyInstanceUID = study_uid
    ds.SeriesInstanceUID = series_uid
    ds.SeriesNumber = int(series_number)
    ds.InstanceNumber = int(instance_number)
    ds.PatientName = "XRAY6D^PHANTOM"
    ds.PatientID = "PHANTOM"
    ds.PatientBirthDate = ""
    ds.PatientSex = ""
    ds.BodyPartExamined = "SPINE"
    return ds


def build_xa_dataset(pixels: np.ndarray, xray: XrayProjection, reported: dict, *, source_isocenter_mm: float,
                     study_uid: str, series_uid: str, instance_number: int, when: _dt.datetime | None = None,
                     device: str = "xray6d carm-sim") -> Dataset:
    """Build the XA dataset for one exposure.

    Args:
        pixels: (rows, cols) uint16 stored values, 0..4095.
        xray: the projection model of this exposure (SID, imager pixel spacing, principal point).
        reported: the rig state as the C-arm reports it: rx, ry, rz (deg), tx, ty, tz (mm), fov (mm).
        source_isocenter_mm: distance from the focal spot to the isocentre.
    """
    if pixels.dtype != np.uint16 or pixels.ndim != 2:
        raise ValueError(f"pixels must be a 2-D uint16 array, got {pixels.dtype} {pixels.shape}")
    rows, cols = pixels.shape
    if (cols, rows) != tuple(xray.image_size):
        raise ValueError(f"pixels are {cols}x{rows} but the projection model is {xray.image_size}")
    ds = base_dataset(XA_SOP_CLASS, "XA", study_uid=study_uid, series_uid=series_uid, series_number=1,
                      instance_number=instance_number, when=when, device=device)
    ds.ImageType = ["ORIGINAL", "PRIMARY", "SINGLE PLANE"]
    ds.AcquisitionDateTime = ds.ContentDate + ds.ContentTime
    ds.InstitutionName = ""
    ds.PatientOrientation = ""
    ds.ImageLaterality = "U"
    ds.PositionerMotion = "STATIC"
    ds.TableMotion = "STATIC"
    ds.PositionerPrimaryAngle = ds_string(reported["ry"])  # LAO(+)/RAO(-): about the longitudinal (iso y) axis
    ds.PositionerSecondaryAngle = ds_string(reported["rx"])  # CRA(+)/CAU(-): about the lateral (iso x) axis
    ds.DistanceSourceToDetector = ds_string(xray.sid_mm)
    ds.DistanceSourceToPatient = ds_string(source_isocenter_mm)
    ds.EstimatedRadiographicMagnificationFactor = ds_string(xray.sid_mm / source_isocenter_mm)
    ds.ImagerPixelSpacing = [ds_string(xray.pixel_spacing_mm[0]), ds_string(xray.pixel_spacing_mm[1])]
    det_w, det_h = cols * xray.pixel_spacing_mm[1], rows * xray.pixel_spacing_mm[0]
    ds.IntensifierSize = ds_string(xray.fov_diagonal_mm)
    ds.FieldOfViewShape = "RECTANGLE"
    ds.FieldOfViewDimensions = [int(round(det_h)), int(round(det_w))]  # row\column extent in mm, IS
    ds.KVP = "70"
    ds.RadiationSetting = "GR"
    ds.ExposureTime = "10"
    ds.XRayTubeCurrent = "10"
    ds.Exposure = "1"
    ds.PixelIntensityRelationship = "LOG"
    ds.set_pixel_data(np.ascontiguousarray(pixels), "MONOCHROME2", bits_stored=12)
    # The Modality LUT macro is required (1C) once the intensity relationship is stated: identity.
    ds.RescaleIntercept = "0"
    ds.RescaleSlope = "1"
    ds.RescaleType = "US"

    block = ds.private_block(PRIVATE_GROUP, PRIVATE_CREATOR, create=True)
    block.add_new(PRIV_PRINCIPAL_POINT, "FD", [float(v) for v in xray.principal_point_px])
    block.add_new(PRIV_RZ_DEG, "FD", float(reported["rz"]))
    block.add_new(PRIV_TABLE_MM, "FD", [float(reported["tx"]), float(reported["ty"]), float(reported["tz"])])
    block.add_new(PRIV_SOURCE_ISO_MM, "FD", float(source_isocenter_mm))
    block.add_new(PRIV_DETECTOR_MM, "FD", [float(det_w), float(det_h)])
    block.add_new(PRIV_FOV_DIAG_MM, "FD", float(xray.fov_diagonal_mm))
    block.add_new(PRIV_ANGLES_DEG, "FD", [float(reported["rx"]), float(reported["ry"]), float(reported["rz"])])
    return ds


def write_atomic(ds: Dataset, path: str | Path) -> Path:
    """Save ``ds`` as a conformant Part 10 file at ``path``: temporary file, fsync, rename."""
    with atomic_open(path) as fh:
        ds.save_as(fh, enforce_file_format=True)
    return Path(path)


def representable(xray: XrayProjection) -> XrayProjection:
    """``xray`` with SID and pixel spacing rounded to what their DS tags can hold.

    The simulator renders with this model, so that the K rebuilt from the written header is the K of the render,
    bit for bit.
    """
    return XrayProjection(float(ds_string(xray.sid_mm)), tuple(float(ds_string(v)) for v in xray.pixel_spacing_mm),
                          xray.principal_point_px, xray.image_size)
