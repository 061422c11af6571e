"""Reading DICOM files as scanners write them: any file, any transfer syntax, one frame or many.

What a folder of vendor exports holds besides the simulator's Explicit VR Little Endian single frames:

- files without the 128-byte preamble and file meta (older exports, some PACS dumps) — read, the transfer syntax
  taken from how the data set is encoded;
- compressed pixel data: RLE (pydicom itself), JPEG Lossless Process 14 SV1, JPEG baseline and 12-bit extended,
  JPEG-LS (pylibjpeg-libjpeg) and JPEG 2000 (pylibjpeg-openjpeg), all declared dependencies;
- multi-frame objects: an XA cine run is one file of many frames, its geometry either once at the top level
  (legacy XA) or per frame in functional groups (Enhanced XA; :func:`xray6d.calibration.xray.frame_element`).

Pixel values are normalised to [0, 1] by one rule, the stored range: unsigned data maps 0 .. 2^BitsStored - 1 and
signed data -2^(BitsStored-1) .. 2^(BitsStored-1) - 1 onto 0 .. 1, MONOCHROME1 inverted. The same detector signal
written 12-bit unsigned, as a signed copy or through a lossless codec gives the same network input.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

import numpy as np

from xray6d.errors import ConfigError, DicomGeometryError
from xray6d.calibration.xray import XrayProjection, xray_from_dicom


class DicomReadError(ConfigError):
    """A file that is not DICOM, or whose pixel data cannot be decoded."""


def read_dicom(path: str | Path, *, pixels: bool = True):
    """The data set of ``path``; ``pixels=False`` stops before the pixel data (header only).

    Raises :class:`DicomReadError` for an empty file, a file that is not DICOM, or one truncated inside its header.
    """
    import pydicom
    from pydicom.errors import InvalidDicomError
    from pydicom.uid import ExplicitVRBigEndian, ExplicitVRLittleEndian, ImplicitVRLittleEndian

    path = Path(path)
    try:
        size = path.stat().st_size
    except OSError as exc:
        raise DicomReadError(path, "file", f"cannot be read: {exc.strerror}") from None
    if size == 0:
        raise DicomReadError(path, "file", "is empty (0 bytes), not a DICOM file")
    try:
        ds = pydicom.dcmread(path, stop_before_pixels=not pixels)
    except InvalidDicomError:
        # No preamble: an old or raw export. Accept it only if it parses as a data set holding an image.
        try:
            ds = pydicom.dcmread(path, stop_before_pixels=not pixels, force=True)
            ok = "SOPClassUID" in ds or "Rows" in ds
        except Exception:  # noqa: BLE001 - a forced parse of arbitrary bytes fails in many ways
            ok = False
        if not ok:
            raise DicomReadError(path, "file", "is not a DICOM file (no 'DICM' preamble and no readable data set)"
                                 ) from None
        if "TransferSyntaxUID" not in ds.file_meta:
            implicit, little = ds.original_encoding
            ds.file_meta.TransferSyntaxUID = (ImplicitVRLittleEndian if implicit else
                                              ExplicitVRLittleEndian if little else ExplicitVRBigEndian)
    except Exception as exc:  # noqa: BLE001 - pydicom raises many types for a truncated or garbled header
        raise DicomReadError(path, "file", f"is not a readable DICOM file ({type(exc).__name__})") from None
    if "SOPClassUID" not in ds and "Rows" not in ds:
        raise DicomReadError(path, "file", "is not a readable DICOM file (a file meta header and no data set)")
    return ds


def frame_count(ds) -> int:
    """Frames in the pixel data (NumberOfFrames, 1 when absent)."""
    try:
        n = int(ds.get("NumberOfFrames", 1) or 1)
    except (TypeError, ValueError):
        n = 1
    return max(n, 1)


def stored_pixels(ds, path: str | Path | None = None) -> tuple[np.ndarray, int]:
    """All frames of ``ds`` as unsigned MONOCHROME2 values in 0 .. 2^bits - 1, and ``bits`` (BitsStored).

    The one normalisation rule of the module docstring, in the stored integers: signed data is offset by
    2^(bits-1), values outside the stored range are saturated, MONOCHROME1 is inverted, colour is reduced to
    luminance (float32 then). Shape (frames, rows, cols). Everything that turns a frame into pixels -- the label
    images, the network's input -- starts here, so one file gives one image whatever its encoding.

    Raises :class:`DicomReadError` naming the transfer syntax when the pixel data is missing or cannot be decoded.
    """
    if "PixelData" not in ds and "FloatPixelData" not in ds:
        raise DicomReadError(path, "PixelData (7FE0,0010)", "missing: the file holds no image")
    syntax = ds.file_meta.get("TransferSyntaxUID", None)
    try:
        arr = ds.pixel_array
    except Exception as exc:  # noqa: BLE001 - decoders raise many types
        name = getattr(syntax, "name", str(syntax))
        msg = str(exc).splitlines()[0][:200] if str(exc) else type(exc).__name__
        raise DicomReadError(path, "PixelData (7FE0,0010)", f"cannot be decoded ({name}): {msg}") from None
    n = frame_count(ds)
    samples = int(ds.get("SamplesPerPixel", 1) or 1)
    if samples == 3:
        arr = arr.reshape((n,) + arr.shape[-3:]) if arr.ndim >= 3 else arr
        # pydicom converts YBR to RGB for JPEG baseline by default, so luminance weights apply to RGB here.
        arr = (arr[..., 0] * 0.299 + arr[..., 1] * 0.587 + arr[..., 2] * 0.114).astype(np.float32)
    if arr.ndim == 2:
        arr = arr[None]
    bits = _bits_stored(ds)
    top = 2**bits - 1
    if arr.dtype.kind == "i" or int(ds.get("PixelRepresentation", 0) or 0) == 1:
        out = np.clip(arr.astype(np.int64) + 2 ** (bits - 1), 0, top)
    elif arr.dtype.kind == "f":
        out = np.clip(arr, 0, top)
    else:
        # Unsigned, as nearly every frame is: no wider copy (1.4 ms a 960x742 frame against 0.06); values above
        # the stored range, from a decoder that leaves the high bits set, saturate.
        out = arr if arr.max() <= top else np.minimum(arr, top)
    if str(ds.get("PhotometricInterpretation", "MONOCHROME2")) == "MONOCHROME1":
        out = top - out
    dtype = np.float32 if out.dtype.kind == "f" else np.uint16 if bits <= 16 else np.uint32
    return np.ascontiguousarray(out, dtype=dtype), bits


def _bits_stored(ds) -> int:
    return int(ds.get("BitsStored", ds.get("BitsAllocated", 16)) or 16)


def normalised_pixels(ds, path: str | Path | None = None) -> np.ndarray:
    """All frames of ``ds`` as float32 in [0, 1]: (frames, rows, cols), :func:`stored_pixels` over 2^bits - 1."""
    stored, bits = stored_pixels(ds, path)
    return _normalise(stored, bits)


def _normalise(stored: np.ndarray, bits: int) -> np.ndarray:
    out = stored.astype(np.float32)
    out /= float(2**bits - 1)
    return out


@dataclass(frozen=True)
class XrayFrame:
    """One frame of an X-ray file: ``name`` is the file's stem, with ``_NNNN`` (1-based) for multi-frame files.

    ``stored`` (rows, cols): the frame's values by :func:`stored_pixels`' rule (None when read header-only);
    ``dataset``: the file's pydicom Dataset (for a de-identified copy), shared by all frames of the file.
    """

    path: Path
    frame: int  # 0-based
    frames: int
    name: str
    xray: XrayProjection
    stored: np.ndarray | None
    bits_stored: int
    dataset: object = None

    @property
    def pixels(self) -> np.ndarray | None:
        """(rows, cols) float32 in [0, 1]: the network's input."""
        return None if self.stored is None else _normalise(self.stored, self.bits_stored)


def xray_frames(path: str | Path, *, pixels: bool = True, sid_mm: float | None = None,
                pixel_spacing_mm: tuple[float, float] | None = None) -> Iterator[XrayFrame]:
    """Every frame of the X-ray file ``path`` with its projection model (per frame where the file says so).

    ``sid_mm`` and ``pixel_spacing_mm`` are used only where the header lacks the value (see
    :func:`xray6d.calibration.xray.xray_from_dicom`). Raises :class:`DicomReadError` or :class:`DicomGeometryError`
    before yielding anything, so a bad file gives no partial output.
    """
    path = Path(path)
    ds = read_dicom(path, pixels=pixels)
    n = frame_count(ds)
    geometry = [xray_from_dicom(ds, path, frame=i, sid_mm=sid_mm, pixel_spacing_mm=pixel_spacing_mm)
                for i in range(n)]
    data, bits = stored_pixels(ds, path) if pixels else (None, _bits_stored(ds))
    if data is not None and (data.shape[0] != n or data.shape[1:] != (geometry[0].image_size[1],
                                                                      geometry[0].image_size[0])):
        raise DicomGeometryError(path, "NumberOfFrames/Rows/Columns",
                                 f"say {n} x {geometry[0].image_size[1]} x {geometry[0].image_size[0]} but the pixel "
                                 f"data decodes to {' x '.join(map(str, data.shape))}")
    for i, xray in enumerate(geometry):
        yield XrayFrame(path, i, n, path.stem if n == 1 else f"{path.stem}_{i + 1:04d}", xray,
                        None if data is None else data[i], bits, ds)


def read_xray_frame(path: str | Path, **geometry) -> XrayFrame:
    """The one frame of a single-frame X-ray file (an acquired session's frame), as :func:`xray_frames` reads it.

    Raises :class:`DicomReadError` for a file of several frames, besides :func:`xray_frames`' errors.
    """
    frames = list(xray_frames(path, **geometry))
    if len(frames) != 1:
        raise DicomReadError(path, "NumberOfFrames (0028,0008)", f"is {len(frames)}; a session frame holds one")
    return frames[0]
