"""PNG encoding with settings chosen for what the image holds, and camera frames read with errors that name the file.

It lives in the top package for the reason ``atomic.py`` does: every package writes PNGs (sessions, datasets,
plots) and reads camera frames, and this is the package all may import (DESIGN §1). The settings are chosen for
decoding as much as for encoding: labeling decodes every camera frame, training every X-ray.
"""

from __future__ import annotations

import cv2
import numpy as np

# Settings by content, measured on the simulator's frames (`bench/RESULTS.md`, "label project speed"): zlib level 1
# with run-length matches only, after the filter that suits the image. Camera frames (1280x1024) with the Up filter:
# 682 KB, encoded in 18.9 ms and decoded in 8.9 ms, where Sub with Huffman coding alone took 18.3 / 10.7 ms for the
# same size, and labeling decodes every frame. ``image``, X-rays (960x742, 8-bit) and anything else (overlays,
# plots), with the Sub filter: an X-ray in 122 KB, encoded in 6.2 ms and decoded in 4.4 ms (Huffman alone: 127 KB,
# 7.1 / 4.4 ms; adaptive filters with ordinary deflate: 183 KB in 10 ms). Masks, mostly zeros, with no filter: 1 KB
# in 1.1 ms (ordinary deflate: 3.7 KB, the same time).
_RLE = [cv2.IMWRITE_PNG_COMPRESSION, 1, cv2.IMWRITE_PNG_STRATEGY, cv2.IMWRITE_PNG_STRATEGY_RLE]
_PNG = {"camera": _RLE + [cv2.IMWRITE_PNG_FILTER, cv2.IMWRITE_PNG_FILTER_UP],
        "image": _RLE + [cv2.IMWRITE_PNG_FILTER, cv2.IMWRITE_PNG_FILTER_SUB],
        "mask": _RLE + [cv2.IMWRITE_PNG_FILTER, cv2.IMWRITE_PNG_FILTER_NONE]}


def png_params(kind: str = "image", level: int = 1) -> list[int]:
    """cv2.imencode parameters for ``kind`` (``camera``, ``image`` or ``mask``) at zlib ``level``."""
    p = list(_PNG[kind])
    p[1] = int(level)
    return p


def png_bytes(img: np.ndarray, kind: str = "image", level: int = 1) -> bytes:
    """PNG file bytes of ``img``; ``kind`` (``camera``, ``image`` or ``mask``) picks the encoder
    settings."""
    ok, buf = cv2.imencode(".png", img, png_params(kind, level))
    if not ok:
        raise ValueError("PNG encoding failed")
    return buf.tobytes()


def png_trouble(path) -> str | None:
    """Why the PNG file ``path`` cannot be decoded, or None where it looks whole: missing, not a PNG, or cut short
    (no IEND chunk at its end, as a copy that failed or a killed write leaves). Checked before decoding because
    libpng reports a truncated file as a bare ``libpng error: Read Error`` on stderr, without its name."""
    try:
        with open(path, "rb") as fh:
            head = fh.read(8)
            fh.seek(0, 2)
            if fh.tell() < 20:
                return "is empty or cut short (not a whole PNG file)"
            fh.seek(-12, 2)
            tail = fh.read(12)
    except FileNotFoundError:
        return "not found"
    except OSError as exc:
        return f"cannot be read ({exc.strerror})"
    if head != b"\x89PNG\r\n\x1a\n":
        return "is not a PNG file"
    if tail[4:8] != b"IEND":
        return "is a truncated PNG (no IEND chunk at its end)"
    return None


def read_gray(path) -> tuple[np.ndarray | None, str | None]:
    """(image (h, w) uint8, None), or (None, why not, naming the file): a camera frame read as gray. A PNG is
    checked first (:func:`png_trouble`); other formats go to OpenCV as they are."""
    from pathlib import Path

    path = Path(path)
    if path.suffix.lower() == ".png":
        why = png_trouble(path)
        if why is not None:
            return None, f"{path}: {why}"
    img = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    if img is None:
        return None, f"{path}: cannot be read as an image"
    return img, None
