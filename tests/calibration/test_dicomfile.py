"""DICOM as scanners write it: compressed syntaxes encoded by dcmtk and openjpeg, files without a preamble,
multi-frame runs with shared or per-frame geometry, signed and 14/16-bit data, and headers that are defective."""

import shutil
import subprocess

import numpy as np
import pydicom
import pytest
from pydicom.dataset import Dataset
from pydicom.sequence import Sequence
from pydicom.uid import JPEG2000Lossless, RLELossless, generate_uid

from xray6d.calibration.dicomfile import DicomReadError, normalised_pixels, read_dicom, xray_frames
from xray6d.errors import DicomGeometryError
from xray6d.calibration.xray import XrayProjection, xray_from_dicom
from xray6d.hardware.sim.dicom import build_xa_dataset, write_atomic

STATE = dict(rx=10.0, ry=-20.0, rz=5.0, tx=0.0, ty=0.0, tz=700.0)
XRAY = XrayProjection.from_fov(1000.0, 60.0, image_size=(160, 120), principal_offset_px=(3.0, -2.0))


def _pixels(seed=0, frames=None):
    """A smooth X-ray-like field with noise, 12-bit: compresses like a radiograph, exercises every bit."""
    rng = np.random.default_rng(seed)
    h, w = XRAY.image_size[1], XRAY.image_size[0]
    y, x = np.mgrid[0:h, 0:w]
    shape = (frames, h, w) if frames else (h, w)
    base = 1800 + 1500 * np.sin(x / 17.0 + seed) * np.cos(y / 23.0)
    return np.clip(base + rng.normal(0, 40, shape), 0, 4095).astype(np.uint16)


def _xa(tmp_path, name="x.dcm", pixels=None):
    px = _pixels() if pixels is None else pixels
    ds = build_xa_dataset(px, XRAY, STATE, source_isocenter_mm=750.0, study_uid=generate_uid(),
                          series_uid=generate_uid(), instance_number=1)
    return write_atomic(ds, tmp_path / name), px


def _dcmtk(tool, args, src, dst):
    if shutil.which(tool) is None:
        pytest.skip(f"{tool} (dcmtk) not installed; .ci/run installs it")
    subprocess.run([tool, *args, str(src), str(dst)], check=True, capture_output=True)
    return dst


LOSSLESS = {
    "jpeg-lossless-sv1": ("dcmcjpeg", ["+e1"], "1.2.840.10008.1.2.4.70"),
    "jpeg-ls-lossless": ("dcmcjpls", ["+el"], "1.2.840.10008.1.2.4.80"),
    "rle": ("dcmcrle", [], RLELossless),
}


@pytest.mark.parametrize("syntax", sorted(LOSSLESS))
def test_lossless_vendor_syntaxes_decode_to_the_uncompressed_pixels(tmp_path, syntax):
    src, px = _xa(tmp_path)
    tool, args, uid = LOSSLESS[syntax]
    dst = _dcmtk(tool, args, src, tmp_path / f"{syntax}.dcm")
    ds = read_dicom(dst)
    assert ds.file_meta.TransferSyntaxUID == uid
    assert np.array_equal(ds.pixel_array, px)
    assert np.array_equal(normalised_pixels(ds), normalised_pixels(read_dicom(src)))
    (frame,) = xray_frames(dst)
    assert np.array_equal(frame.xray.K, XRAY.K) or np.allclose(frame.xray.K, xray_from_dicom(read_dicom(src)).K)


def test_jpeg2000_lossless_through_openjpeg_equals_the_original(tmp_path):
    src, px = _xa(tmp_path)
    ds = read_dicom(src)
    ds.compress(JPEG2000Lossless, encoding_plugin="pylibjpeg")
    ds.save_as(tmp_path / "j2k.dcm")
    back = read_dicom(tmp_path / "j2k.dcm")
    assert back.file_meta.TransferSyntaxUID == JPEG2000Lossless
    assert np.array_equal(back.pixel_array, px)
    assert np.array_equal(normalised_pixels(back), normalised_pixels(read_dicom(src)))


def test_twelve_bit_extended_jpeg_is_read_within_its_loss(tmp_path):
    src, px = _xa(tmp_path)
    # +sr keeps the stored range; dcmtk's default rescales the image's min..max onto it, a different image.
    dst = _dcmtk("dcmcjpeg", ["+ee", "+q", "95", "+sr"], src, tmp_path / "jpeg12.dcm")
    ds = read_dicom(dst)
    assert ds.file_meta.TransferSyntaxUID == "1.2.840.10008.1.2.4.51"
    diff = np.abs(normalised_pixels(ds) - normalised_pixels(read_dicom(src)))
    assert diff.mean() < 0.01 and 0 < diff.max() < 0.2  # lossy, so not equal, but the same image


def test_signed_and_deeper_copies_of_one_signal_give_one_network_input(tmp_path):
    src, px = _xa(tmp_path)
    ref = normalised_pixels(read_dicom(src))
    signed = read_dicom(src)
    signed.set_pixel_data((px.astype(np.int32) - 2048).astype(np.int16), "MONOCHROME2", bits_stored=12)
    assert signed.PixelRepresentation == 1
    np.testing.assert_allclose(normalised_pixels(signed), ref, atol=1e-6)
    # The same detector signal at 14 and 16 bits (four and sixteen times the 12-bit values, plus the sub-steps).
    for bits in (14, 16):
        deeper = read_dicom(src)
        scale = (2**bits - 1) / 4095
        deeper.set_pixel_data(np.round(px * scale).astype(np.uint16), "MONOCHROME2", bits_stored=bits)
        np.testing.assert_allclose(normalised_pixels(deeper), ref, atol=0.6 / (2**bits - 1))
    inverted = read_dicom(src)
    inverted.PhotometricInterpretation = "MONOCHROME1"
    np.testing.assert_allclose(normalised_pixels(inverted), 1 - ref, atol=1e-6)


def test_stored_values_feed_the_label_image_and_the_network_alike(tmp_path):
    """The stored values come back as written (MONOCHROME1 as full scale less them), and the label image (their
    8-bit rendering) and the network's input (them over full scale) are the same picture."""
    from xray6d.calibration.dicomfile import stored_pixels
    from xray6d.dataset.images import xray_to_8bit

    src, px = _xa(tmp_path)
    ds = read_dicom(src)
    stored, bits = stored_pixels(ds)
    assert bits == 12 and stored.dtype == np.uint16 and np.array_equal(stored[0], px)
    ds.PhotometricInterpretation = "MONOCHROME1"
    assert np.array_equal(stored_pixels(ds)[0][0].astype(int), 4095 - px.astype(int))
    (frame,) = xray_frames(src)
    img8 = xray_to_8bit(frame.stored, frame.bits_stored)
    assert np.abs(img8.astype(int) - np.round(frame.pixels * 255).astype(int)).max() <= 1


def test_file_without_preamble_or_meta_is_read(tmp_path):
    src, px = _xa(tmp_path)
    ds = read_dicom(src)
    raw = tmp_path / "raw.dcm"
    ds.file_meta = pydicom.dataset.FileMetaDataset()
    ds.preamble = None
    ds.save_as(raw, implicit_vr=True, little_endian=True, enforce_file_format=False)
    assert raw.read_bytes()[128:132] != b"DICM"
    (frame,) = xray_frames(raw)
    assert np.array_equal(frame.pixels, normalised_pixels(read_dicom(src))[0])
    assert np.allclose(frame.xray.K, xray_from_dicom(read_dicom(src)).K)


def test_legacy_multi_frame_run_gives_every_frame_with_the_shared_geometry(tmp_path):
    src, _ = _xa(tmp_path)
    cine = _pixels(frames=3)
    ds = read_dicom(src)
    ds.set_pixel_data(cine, "MONOCHROME2", bits_stored=12)
    ds.NumberOfFrames = 3
    ds.FrameTime = "66.7"
    ds.FrameIncrementPointer = pydicom.tag.Tag("FrameTime")
    ds.save_as(tmp_path / "cine.dcm")
    frames = list(xray_frames(tmp_path / "cine.dcm"))
    assert [f.name for f in frames] == ["cine_0001", "cine_0002", "cine_0003"]
    for f, expected in zip(frames, cine):
        assert np.array_equal(f.pixels, expected.astype(np.float32) / 4095)
        assert np.allclose(f.xray.K, XRAY.K, rtol=1e-9)
    if shutil.which("dciodvfy"):
        res = subprocess.run(["dciodvfy", str(tmp_path / "cine.dcm")], capture_output=True, text=True)
        assert "Error" not in res.stdout + res.stderr, res.stdout + res.stderr


def test_enhanced_per_frame_geometry_wins_over_shared_and_top_level(tmp_path):
    src, _ = _xa(tmp_path)
    ds = read_dicom(src)
    ds.set_pixel_data(_pixels(frames=2), "MONOCHROME2", bits_stored=12)
    ds.NumberOfFrames = 2
    del ds.ImagerPixelSpacing  # only in the shared group, as Enhanced XA writes it
    shared = Dataset()
    props = Dataset()
    props.ImagerPixelSpacing = ["0.3", "0.25"]
    shared.FramePixelDataPropertiesSequence = Sequence([props])
    ds.SharedFunctionalGroupsSequence = Sequence([shared])
    per = []
    for sid in ("950", "1200"):
        item, geo = Dataset(), Dataset()
        geo.DistanceSourceToDetector = sid
        geo.DistanceSourceToIsocenter = 750.0
        item.XRayGeometrySequence = Sequence([geo])
        per.append(item)
    ds.PerFrameFunctionalGroupsSequence = Sequence(per)
    ds.save_as(tmp_path / "enh.dcm")
    f1, f2 = xray_frames(tmp_path / "enh.dcm")
    assert (f1.xray.sid_mm, f2.xray.sid_mm) == (950.0, 1200.0)
    assert f1.xray.pixel_spacing_mm == (0.3, 0.25)
    assert np.isclose(f2.xray.K[0, 0], 1200 / 0.25) and np.isclose(f2.xray.K[1, 1], 1200 / 0.3)


@pytest.mark.parametrize("content, words", [
    (b"", r"empty \(0 bytes\)"),
    (b"this is a text file, not DICOM\n" * 20, "not a DICOM file"),
    (b"\0" * 128 + b"DICM" + b"\x02\x00\x10\x00UI\xff\x7f", "not a readable DICOM file"),
])
def test_files_that_are_not_dicom_are_one_clear_error(tmp_path, content, words):
    p = tmp_path / "bad.dcm"
    p.write_bytes(content)
    with pytest.raises(DicomReadError, match=words) as e:
        list(xray_frames(p))
    assert str(p) in str(e.value) and "\n" not in str(e.value)


def test_truncated_pixel_data_names_the_syntax(tmp_path):
    src, _ = _xa(tmp_path)
    data = src.read_bytes()
    p = tmp_path / "cut.dcm"
    p.write_bytes(data[: len(data) - 5000])
    with pytest.raises(DicomReadError, match=r"PixelData.*(cannot be decoded|not a readable)"):
        list(xray_frames(p))


@pytest.mark.parametrize("field, value, tag", [
    ("sid", "nan", "DistanceSourceToDetector"), ("sid", "inf", "DistanceSourceToDetector"),
    ("sid", "1e308", "DistanceSourceToDetector"), ("sid", "-900", "DistanceSourceToDetector"),
    ("sid", "12", "DistanceSourceToDetector"),
    ("spacing", "nan", "ImagerPixelSpacing"), ("spacing", "1e-30", "ImagerPixelSpacing"),
    ("spacing", "inf", "ImagerPixelSpacing"), ("spacing", "40", "ImagerPixelSpacing"),
    ("pp", float("nan"), "principal point"), ("pp", 1e9, "principal point"), ("pp", -500.0, "principal point"),
])
def test_implausible_geometry_is_refused_on_read(tmp_path, field, value, tag):
    src, _ = _xa(tmp_path)
    ds = read_dicom(src, pixels=False)
    if field == "sid":
        ds.DistanceSourceToDetector = value
    elif field == "spacing":
        ds.ImagerPixelSpacing = [value, "0.2"]
    else:
        block = ds.private_block(0x0071, "XRAY6D GEOMETRY 1")
        block[0x01].value = [float(value), 60.0]
    with pytest.raises(DicomGeometryError, match=f"{tag}.*allowed") as e:
        xray_from_dicom(ds, src)
    assert "\n" not in str(e.value)


def test_overrides_fill_only_what_the_header_lacks_and_are_range_checked(tmp_path):
    src, _ = _xa(tmp_path)
    ds = read_dicom(src, pixels=False)
    del ds.DistanceSourceToDetector
    del ds.ImagerPixelSpacing
    ds.PixelSpacing = ["0.2", "0.2"]
    with pytest.raises(DicomGeometryError, match=r"--sid MM"):
        xray_from_dicom(ds, src)
    with pytest.raises(DicomGeometryError, match=r"patient plane.*--pixel-spacing ROW,COL"):
        xray_from_dicom(ds, src, sid_mm=1000)
    x = xray_from_dicom(ds, src, sid_mm=1000, pixel_spacing_mm=(0.2, 0.2))
    assert np.isclose(x.K[0, 0], 5000)
    with pytest.raises(DicomGeometryError, match=r"--sid: is 1e\+06 mm; allowed: 300 to 2500"):
        xray_from_dicom(ds, src, sid_mm=1e6, pixel_spacing_mm=(0.2, 0.2))


# ---------------------------------------------------------------------------- files other systems wrote (pydicom's)

def _shipped(name):
    from pathlib import Path

    import pydicom.data

    p = Path(pydicom.data.__file__).parent / "test_files" / name  # bundled with pydicom, never downloaded
    if not p.is_file():
        pytest.skip(f"{name} not shipped with this pydicom")
    return p


@pytest.mark.parametrize("copy", ["MR_small_RLE.dcm", "MR_small_jp2klossless.dcm", "MR_small_jpeg_ls_lossless.dcm",
                                  "MR_small_implicit.dcm", "MR_small_bigendian.dcm", "MR_small_expb.dcm"])
def test_one_vendor_image_in_six_syntaxes_reads_to_one_network_input(copy):
    """A signed 16-bit MR slice as other toolkits encoded it (RLE, J2K and JPEG-LS lossless, implicit, big
    endian): every copy gives exactly the pixels of the Explicit VR Little Endian original."""
    ref = normalised_pixels(read_dicom(_shipped("MR_small.dcm")))
    got = normalised_pixels(read_dicom(_shipped(copy)))
    assert got.shape == ref.shape == (1, 64, 64)
    assert np.array_equal(got, ref)


@pytest.mark.parametrize("name", ["JPEGLSNearLossless_16.dcm", "JPGExtended.dcm", "JPEG2000.dcm",
                                  "SC_rgb_rle_2frame.dcm", "SC_rgb_jpeg_dcmtk.dcm", "MR_small_padded.dcm",
                                  "liver_1frame.dcm", "SC_ybr_full_422_uncompressed.dcm"])
def test_vendor_files_decode_to_unit_range_frames(name):
    ds = read_dicom(_shipped(name))
    px = normalised_pixels(ds)
    assert px.dtype == np.float32 and px.ndim == 3 and px.shape[0] == int(ds.get("NumberOfFrames", 1) or 1)
    assert 0.0 <= px.min() and px.max() <= 1.0 and px.std() > 0


@pytest.mark.parametrize("name, words", [
    ("no_meta.dcm", "not a DICOM file"),  # a fragment, no image
    ("ExplVR_LitEndNoMeta.dcm", "holds no image"),  # an RT plan without preamble: read, but no pixels
    ("JPEG-lossy.dcm", r"cannot be decoded \(JPEG Extended"),  # a known non-conformant 12-bit JPEG stream
    ("MR_truncated.dcm", "PixelData"),
])
def test_vendor_files_that_are_no_image_give_one_line_naming_why(name, words):
    with pytest.raises(DicomReadError, match=words) as e:
        normalised_pixels(read_dicom(_shipped(name)), _shipped(name))
    assert "\n" not in str(e.value)


def test_a_vendor_ct_slice_is_refused_as_no_projection():
    with pytest.raises(DicomGeometryError, match="CT slice, not a projection"):
        list(xray_frames(_shipped("CT_small.dcm")))
