"""The X-ray projection model: round trips with several K and seeds, and DICOM geometry with its defects."""

import cv2
import numpy as np
import pydicom
import pytest
from pydicom.uid import RLELossless, generate_uid

from xray6d.errors import DicomGeometryError
from xray6d.calibration.frames import make_transform
from xray6d.calibration.rotations import euler_to_matrix
from xray6d.calibration.xray import XrayProjection, read_private_geometry, xray_from_dicom
from xray6d.hardware.sim.dicom import build_xa_dataset, representable, write_atomic

STATE = dict(rx=12.5, ry=-30.25, rz=7.0, tx=1.0, ty=-2.0, tz=705.0)

PROJECTIONS = [
    XrayProjection.from_fov(950.0, 156.0),
    XrayProjection.from_fov(1230.0, 484.0, principal_offset_px=(6.5, -4.0)),
    XrayProjection(1100.0, (0.31, 0.29), (470.2, 380.9), (960, 742)),  # non-square pixels
    XrayProjection.from_fov(1000.0, 300.0, image_size=(1024, 1024)),
]


@pytest.mark.parametrize("xray", PROJECTIONS)
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_project_then_solve_pnp_recovers_pose(xray, seed, cube):
    rng = np.random.default_rng(seed)
    R = euler_to_matrix(rng.uniform(-np.pi, np.pi, 3))
    t = np.array([rng.uniform(-30, 30), rng.uniform(-30, 30), rng.uniform(650, 850)])
    T = make_transform(R, t)
    pts = cube.keypoints
    uv = xray.project(pts @ R.T + t)
    ok, rvec, tvec = cv2.solvePnP(pts, uv, xray.K, None, flags=cv2.SOLVEPNP_ITERATIVE)
    assert ok
    R_est, _ = cv2.Rodrigues(rvec)
    assert np.allclose(R_est, T[:3, :3], atol=1e-7)
    assert np.allclose(tvec.ravel(), t, atol=1e-4)


def test_k_from_physical_quantities():
    x = XrayProjection(1000.0, (0.25, 0.2), (480.0, 371.0), (960, 742))
    assert np.allclose(x.K, [[5000, 0, 480], [0, 4000, 371], [0, 0, 1]])
    f = XrayProjection.from_fov(1100, 400)
    assert np.isclose(f.pixel_spacing_mm[0], 400 / np.hypot(960, 742))
    assert f.principal_point_px == (479.5, 370.5)
    assert np.isclose(f.fov_diagonal_mm, 400)
    # A point on the central ray lands on the principal point; one at the detector edge lands at the image edge.
    assert np.allclose(f.project([[0, 0, 700]]), [f.principal_point_px])
    edge = f.pixel_rays([[959.5, 370.5]])[0] * 1100
    assert np.isclose(edge[0], 480 * f.pixel_spacing_mm[1])


def _written(tmp_path, xray, name="x.dcm"):
    px = np.random.default_rng(0).integers(0, 4096, (xray.image_size[1], xray.image_size[0])).astype(np.uint16)
    ds = build_xa_dataset(px, xray, STATE, source_isocenter_mm=750.0, study_uid=generate_uid(),
                          series_uid=generate_uid(), instance_number=1)
    return write_atomic(ds, tmp_path / name), px


@pytest.mark.parametrize("xray", PROJECTIONS[:3])
def test_dicom_write_read_rebuild_k_identical(tmp_path, xray):
    xray = representable(xray)
    path, px = _written(tmp_path, xray)
    ds = pydicom.dcmread(path)
    assert np.array_equal(xray_from_dicom(ds, path).K, xray.K)
    assert np.array_equal(ds.pixel_array, px)
    priv = read_private_geometry(ds)
    assert priv["rz_deg"] == STATE["rz"] and priv["table_mm"] == [1.0, -2.0, 705.0]
    assert float(ds.PositionerPrimaryAngle) == STATE["ry"] and float(ds.PositionerSecondaryAngle) == STATE["rx"]


def test_compressed_transfer_syntax_reads(tmp_path):
    xray = representable(PROJECTIONS[1])
    path, px = _written(tmp_path, xray)
    ds = pydicom.dcmread(path)
    ds.compress(RLELossless)
    ds.save_as(tmp_path / "rle.dcm")
    back = pydicom.dcmread(tmp_path / "rle.dcm")
    assert back.file_meta.TransferSyntaxUID == RLELossless
    assert np.array_equal(xray_from_dicom(back).K, xray.K)
    assert np.array_equal(back.pixel_array, px)


def test_zero_pixel_spacing_names_tag_and_remedy(tmp_path):
    path, _ = _written(tmp_path, PROJECTIONS[0])
    ds = pydicom.dcmread(path)
    ds.ImagerPixelSpacing = ["0", "0"]
    ds.PixelSpacing = ["0.2", "0.2"]
    with pytest.raises(DicomGeometryError, match=r"ImagerPixelSpacing \(0018,1164\).*is 0\\0.*pixel_spacing_mm") as e:
        xray_from_dicom(ds, path)
    assert str(path) in str(e.value) and "patient plane" in str(e.value)
    # The value a user supplies is used only because the tag is unusable.
    x = xray_from_dicom(ds, path, pixel_spacing_mm=(0.3, 0.3))
    assert x.pixel_spacing_mm == (0.3, 0.3)


def test_missing_spacing_and_sid(tmp_path):
    path, _ = _written(tmp_path, PROJECTIONS[0])
    ds = pydicom.dcmread(path)
    del ds.ImagerPixelSpacing
    with pytest.raises(DicomGeometryError, match="ImagerPixelSpacing.*missing"):
        xray_from_dicom(ds, path)
    ds = pydicom.dcmread(path)
    del ds.DistanceSourceToDetector
    with pytest.raises(DicomGeometryError, match=r"DistanceSourceToDetector \(0018,1110\).*missing.*sid_mm"):
        xray_from_dicom(ds, path)
    assert xray_from_dicom(ds, path, sid_mm=1000.0).sid_mm == 1000.0


def test_non_projection_file_is_explained(tmp_path):
    ds = pydicom.Dataset()
    ds.Modality = "CT"
    ds.SOPClassUID = "1.2.840.10008.5.1.4.1.1.2"
    ds.Rows, ds.Columns = 512, 512
    ds.PixelSpacing = ["0.5", "0.5"]
    with pytest.raises(DicomGeometryError, match="CT file.*CT Image Storage.*a CT slice, not a projection"):
        xray_from_dicom(ds, tmp_path / "ct.dcm")


def test_principal_point_defaults_to_image_centre_without_private_block(tmp_path):
    path, _ = _written(tmp_path, PROJECTIONS[1])
    ds = pydicom.dcmread(path)
    for tag in [t for t in ds.keys() if t.group == 0x0071]:
        del ds[tag]
    x = xray_from_dicom(ds)
    assert x.principal_point_px == (479.5, 370.5)
