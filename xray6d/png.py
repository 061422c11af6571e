"""PNG encoding with settings chosen for what the image holds, and camera frames read with errors that name the file.

It lives in the top package for the reason ``atomic.py`` does: every package writes PNGs (sessions, datasets,
plots) and reads camera frames, and this is the package all may import (DESIGN §1). Noisy frames decode faster with these settings too: a
1280x1024 camera frame in 11 ms instead of 15 ms, which labeling pays once per frame.
"""

from __future__ import annotations

import cv2
import numpy as np

# Settings by content, measured on 960x742 X-ray frames: noisy X-rays compress best and fastest with the Sub filter
# and Huffman coding only (127 KB in 4.9 ms; zlib level 1 with adaptive filters: 183 KB in 10 ms); masks, mostly
# zeros, with no filter and ordinary deflate (5 KB in 1.0 ms; adaptive filters: 3.9 ms).
_PNG = {"image": [cv2.IMWRITE_PNG_COMPRESSION, 1, cv2.IMWRITE_PNG_FILTER, cv2.IMWRITE_PNG_FILTER_SUB,
                  cv2.IMWRITE_PNG_STRATEGY, cv2.IMWRITE_PNG_STRATEGY_HUFFMAN_ONLY],
        "mask": [cv2.IMWRITE_PNG_COMPRESSION, 1, cv2.IMWRITE_PNG_FILTER, cv2.IMWRITE_PNG_FILTER_NONE]}


def png_params(kind: str = "image", level: int = 1) -> list[int]:
    """cv2.imencode parameters for ``kind`` (``image``: camera or X-ray frames; ``mask``) at zlib ``level``."""
    p = list(_PNG[kind])
    p[1] = int(level)
    return p


def png_bytes(img: np.ndarray, kind: str = "image", level: int = 1) -> bytes:
    """PNG file bytes of ``img``; ``kind`` ``image`` or ``mask`` picks the encoder settings."""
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
