"""De-identification of the DICOM frames a dataset carries (DICOM PS3.15 Annex E, Basic Profile, as it applies to
X-ray frames from a lab): identity goes, geometry stays.

Removed or emptied: patient name, id, birth date, sex, age and other ids, physicians, operators, institution and
station, accession and study ids, dates and times, free-text descriptions; the Study, Series, SOP Instance and Frame
of Reference UIDs are replaced by new ones derived from the old by a one-way hash with a per-dataset secret, so that
frames of one series still share a series but nothing links back. Kept: pixels and every geometry tag (SID,
pixel spacings, positioner angles, the xray6d private geometry block).
"""

from __future__ import annotations

import copy
import hashlib
import secrets

from pydicom.uid import UID

# Type 2 or 3 attributes that identify a person, an institution, an operator or a moment: emptied (type 2 stays present).
IDENTIFYING = ("PatientName", "PatientID", "PatientBirthDate", "PatientBirthTime", "PatientSex", "PatientAge",
               "PatientSize", "PatientWeight", "PatientAddress", "PatientComments", "OtherPatientIDs",
               "OtherPatientNames", "OtherPatientIDsSequence", "EthnicGroup", "InstitutionName",
               "InstitutionAddress", "InstitutionalDepartmentName", "ReferringPhysicianName",
               "PerformingPhysicianName", "NameOfPhysiciansReadingStudy", "OperatorsName", "AccessionNumber",
               "StationName", "StudyID", "StudyDescription", "SeriesDescription", "DeviceSerialNumber",
               "StudyDate", "StudyTime", "SeriesDate", "SeriesTime", "AcquisitionDate", "AcquisitionTime",
               "ContentDate", "ContentTime", "AcquisitionDateTime", "InstanceCreationDate", "InstanceCreationTime")
UIDS = ("StudyInstanceUID", "SeriesInstanceUID", "SOPInstanceUID", "FrameOfReferenceUID")
METHOD = "xray6d PS3.15 basic: identity, dates emptied; UIDs replaced"  # LO, at most 64 characters


def new_secret() -> str:
    """A per-dataset secret for :func:`deidentify`'s UID mapping (kept out of the dataset)."""
    return secrets.token_hex(16)


def _uid(old: str, secret: str) -> str:
    # 2.25.<integer> is the UUID-derived UID root (PS3.5 B.2); 128 bits of a keyed hash keep it unique and one-way.
    digest = hashlib.sha256(f"{secret}:{old}".encode()).digest()[:16]
    return f"2.25.{int.from_bytes(digest, 'big')}"


def deidentify(ds, secret: str, in_place: bool = False):
    """A de-identified copy of a pydicom Dataset (module docstring); ``secret`` keys the UID replacement, so the same
    secret maps one UID to the same new UID across the frames of a dataset. ``in_place``: change ``ds`` itself
    (a worker that read the file for this alone saves the copy)."""
    out = ds if in_place else copy.deepcopy(ds)
    for kw in IDENTIFYING:
        if kw in out:
            setattr(out, kw, "" if out.data_element(kw).VR != "SQ" else [])
    for kw in UIDS:
        if kw in out:
            setattr(out, kw, UID(_uid(str(getattr(out, kw)), secret)))
    if "SOPInstanceUID" in out and hasattr(out, "file_meta"):
        out.file_meta.MediaStorageSOPInstanceUID = out.SOPInstanceUID
    out.PatientIdentityRemoved = "YES"
    # Type 1C once identity is removed (dciodvfy checks it).
    out.DeidentificationMethod = METHOD
    return out
