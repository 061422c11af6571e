"""PNG encoding with settings chosen for what the image holds.

It lives in ``calibration`` for the reason ``atomic.py`` does: every package writes PNGs (sessions, datasets,
plots), and this is the package all may import (DESIGN §1). Noisy frames decode faster with these settings too: a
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
