"""Gaussian pixel noise from a frame's own generator, at the speed of OpenCV's global one.

``numpy.random.Generator.standard_normal`` costs ~15 ns a sample here (20 ms for a 1280x1024 optical frame, as much
as the rest of the render); ``cv2.randn`` is 5x faster but draws from OpenCV's process-wide generator, which a
frame would have to reseed (``cv2.setRNGSeed``) under every other user of OpenCV in the process. So: 16 raw bits
per sample from the frame's generator, mapped through the standard normal's quantiles at the 65536 bin centres.
The result is a normal deviate quantised to 1/65536 in probability and truncated at ±4.32 σ (a 1.5e-5 tail), unit
variance to 1e-5 — for detector and sensor noise indistinguishable from the exact one, at ~5 ns a sample.
"""

from __future__ import annotations

import numpy as np
from scipy.special import ndtri

_QUANTILES = ndtri((np.arange(65536) + 0.5) / 65536).astype(np.float32)


def gaussian(rng: np.random.Generator, shape: tuple[int, ...], sigma: float = 1.0) -> np.ndarray:
    """float32 noise of ``shape``, zero mean, standard deviation ``sigma``, drawn from ``rng`` alone."""
    n = int(np.prod(shape))
    raw = rng.bit_generator.random_raw((n + 3) // 4)  # four 16-bit draws per 64-bit word
    out = _QUANTILES[raw.view(np.uint16)[:n]].reshape(shape)
    if sigma != 1.0:
        out *= np.float32(sigma)
    return out
