"""The 8-bit rendering of an X-ray frame, and the box overlays drawn on it for QA."""

from __future__ import annotations

import cv2
import numpy as np


def xray_to_8bit(pixels: np.ndarray, bits_stored: int = 12) -> np.ndarray:
    """Stored detector values (h, w) to the 8-bit PNG rendering: a linear map of the full stored range, rounded
    half to even and saturated (OpenCV's saturate_cast, 6x faster than the numpy expression)."""
    if pixels.dtype.kind == "i" and pixels.min() < 0:
        pixels = np.clip(pixels, 0, None)  # convertScaleAbs would fold negative values up
    return cv2.convertScaleAbs(pixels, alpha=255.0 / (2**bits_stored - 1))


#: The 12 edges of the keypoint box, as indices into the 9 keypoints (0: the centre, 1-8: the corners in the
#: order of :func:`xray6d.calibration.instrument.box_keypoints`).
BOX_EDGES = ((1, 2), (1, 3), (1, 5), (2, 4), (2, 6), (3, 4), (3, 7), (4, 8), (5, 6), (5, 7), (6, 8), (7, 8))


def draw_box(image_bgr: np.ndarray, keypoints_px: np.ndarray, colour: tuple[int, int, int],
             label: str | None = None) -> np.ndarray:
    """Draw the projected box (9, 2 px: centre, then the 8 corners) on ``image_bgr`` (h, w, 3) uint8 in place, to
    1/16 px, with a ring at the centre and ``label`` beside it; the QA overlays of labels and of predictions alike.
    Returns the image."""
    pts = np.round(np.asarray(keypoints_px, dtype=np.float64) * 16).astype(np.int32)
    for a, b in BOX_EDGES:
        cv2.line(image_bgr, tuple(pts[a]), tuple(pts[b]), colour, 1, cv2.LINE_AA, shift=4)
    cv2.circle(image_bgr, tuple(pts[0]), 3 * 16, colour, 1, cv2.LINE_AA, shift=4)
    if label:
        cv2.putText(image_bgr, label, tuple(int(v) for v in np.asarray(keypoints_px[0]) + 6),
                    cv2.FONT_HERSHEY_SIMPLEX, 0.5, colour, 1, cv2.LINE_AA)
    return image_bgr
