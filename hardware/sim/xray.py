"""X-ray frames: Beer-Lambert line integrals through meshes, detector blur and noise, 12-bit stored values.

Image formation, per pixel: the line integral ``p = table + sum_parts mu_eff * L`` (L from
:func:`xray6d.calibration.raster.rasterise`), detected intensity ``I = exp(-p)`` blurred by the detector PSF, then stored
``S = white_level - counts_per_attenuation * (-ln I) + noise`` (MONOCHROME2: attenuating things are dark). The noise
is Gaussian with the variance of the quantum noise propagated through the log, ``(c / sqrt(N0 I))^2``, plus the
read-out noise -- one draw per pixel, which keeps a 960x742 frame at a few milliseconds.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from xray6d.calibration.frames import Pose
from xray6d.calibration.xray import XrayProjection
from xray6d.hardware.sim.knobs import XrayKnobs
from xray6d.hardware.sim.noise import gaussian
from xray6d.calibration.raster import Tile, rasterise

MAX_STORED = 4095  # 12 bits stored


@dataclass(frozen=True)
class Body:
    """A closed mesh to render: vertices (V, 3) and faces (F, 3) in its own frame, and its effective attenuation
    (1/mm) over whatever it sits in."""

    vertices: np.ndarray
    faces: np.ndarray
    mu_eff_per_mm: float


def line_integral_tiles(bodies: list[tuple[Pose, Body]], xray: XrayProjection) -> list[tuple[Tile, float]]:
    """Rasterise each body placed by its ``T_src_from_body``; returns (path-length tile in mm, mu_eff) pairs."""
    K = xray.K
    out = []
    for T_src_from_body, body in bodies:
        if body.mu_eff_per_mm == 0:
            continue
        tile = rasterise(T_src_from_body @ body.vertices, body.faces, K, xray.image_size)
        if tile is not None:
            out.append((tile, body.mu_eff_per_mm))
    return out


def line_integral_image(bodies: list[tuple[Pose, Body]], xray: XrayProjection) -> np.ndarray:
    """The noiseless line integral ``sum mu_eff * L`` over the whole image, (height, width) float64, no table."""
    w, h = xray.image_size
    img = np.zeros((h, w))
    for tile, mu in line_integral_tiles(bodies, xray):
        tile.paste_into(img, mu)
    return img


def expose(tiles: list[tuple[Tile, float]], image_size: tuple[int, int], knobs: XrayKnobs,
           rng: np.random.Generator) -> np.ndarray:
    """Stored 12-bit detector values (height, width) uint16 for the given path-length tiles."""
    w, h = image_size
    c, n0 = knobs.counts_per_attenuation, knobs.photons_per_pixel
    qvar = (c * knobs.quantum_noise) ** 2 / n0  # variance of stored counts per unit 1/I
    evar = knobs.electronic_noise**2
    p_air = knobs.table_attenuation
    # Noise comes from the frame's own generator (hardware/sim/noise.py): a frame's pixels depend on its seed alone.
    # Outside the objects the line integral is the table's alone: a constant mean and noise level, drawn in one go.
    sd_air = float(np.sqrt(qvar * np.exp(p_air) + evar))
    frame = gaussian(rng, (h, w), sd_air)
    frame += np.float32(knobs.white_level - c * p_air + 0.5)  # +0.5: truncation below rounds

    if tiles:
        pad = int(np.ceil(4 * knobs.blur_sigma_px)) + 1
        x0 = max(min(t.x0 for t, _ in tiles) - pad, 0)
        y0 = max(min(t.y0 for t, _ in tiles) - pad, 0)
        x1 = min(max(t.x0 + t.data.shape[1] for t, _ in tiles) + pad, w)
        y1 = min(max(t.y0 + t.data.shape[0] for t, _ in tiles) + pad, h)
        # float32 from here: the path lengths are exact already, and the detector resolves ~1e-4 of a count.
        p = np.full((y1 - y0, x1 - x0), -p_air, dtype=np.float32)
        for tile, mu in tiles:
            Tile(tile.x0 - x0, tile.y0 - y0, tile.data).paste_into(p, -mu)
        intensity = cv2.exp(p)
        if knobs.blur_sigma_px > 0:
            intensity = cv2.GaussianBlur(intensity, (0, 0), knobs.blur_sigma_px, borderType=cv2.BORDER_REPLICATE)
        intensity = np.maximum(intensity, 1.0 / n0)  # at least one quantum: keeps the log finite behind metal
        noise = gaussian(rng, intensity.shape)
        sd = cv2.sqrt(np.float32(qvar) / intensity + np.float32(evar))
        frame[y0:y1, x0:x1] = np.float32(knobs.white_level + 0.5) + np.float32(c) * cv2.log(intensity) + sd * noise
    np.clip(frame, 0, MAX_STORED, out=frame)
    return frame.astype(np.uint16)


def render_xray(bodies: list[tuple[Pose, Body]], xray: XrayProjection, knobs: XrayKnobs,
                rng: np.random.Generator) -> np.ndarray:
    """Render one X-ray frame: (height, width) uint16 stored values."""
    return expose(line_integral_tiles(bodies, xray), xray.image_size, knobs, rng)
