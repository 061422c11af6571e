"""The printed board as it lies in a real lab: printed at a slightly wrong scale, and not quite flat.

Printers are off by 0.1-0.5 % in scale, and a paper board on a table top bulges by up to about 0.5 mm. Both move
labels: the scale error makes the board's pose from PnP wrong in depth by as much (0.2 % of 450 mm is 0.9 mm), and the
bulge lifts and tilts the instrument resting on it away from where the plan puts it. ``BoardKnobs`` sets them; this
module gives the printed pattern's scale and the surface height over the board.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from xray6d.calibration.charuco import BoardSpec
from xray6d.calibration.frames import Pose
from xray6d.calibration.placement import rest_on_surface
from xray6d.hardware.sim.knobs import BoardKnobs


@dataclass
class BoardSurface:
    """Height ``h(x, y)`` (mm, towards the camera, i.e. along the board's -z) of the physical board over its
    printed frame, a smooth random bulge with ``max |h| = flatness_mm`` over the board; and the print scale
    (physical mm per nominal mm of the board file)."""

    board: BoardSpec
    knobs: BoardKnobs
    _modes: np.ndarray = field(init=False, repr=False)

    def __post_init__(self):
        rng = np.random.default_rng(self.knobs.flatness_seed)
        lam = self.knobs.flatness_wavelength_mm
        # A few long-wave modes: wave vectors of length ~2 pi / lambda in random directions, random phases.
        k = rng.normal(size=(6, 2))
        k *= (2 * np.pi / lam) / np.linalg.norm(k, axis=1, keepdims=True) * rng.uniform(0.6, 1.4, (6, 1))
        self._modes = np.c_[k, rng.uniform(0, 2 * np.pi, 6), rng.normal(size=6)]
        self._scale = 1.0
        if self.knobs.flatness_mm > 0:
            w, h = self.physical_size_mm
            xx, yy = np.meshgrid(np.linspace(0, w, 56), np.linspace(0, h, 46))
            self._scale = self.knobs.flatness_mm / np.abs(self._raw(xx, yy)).max()

    @property
    def print_scale(self) -> float:
        """Along the board's x (physical mm per nominal mm)."""
        return float(self.knobs.print_scale)

    @property
    def print_scale_xy(self) -> tuple[float, float]:
        """Along the board's x and y: a printer may stretch one axis more than the other."""
        sy = self.knobs.print_scale_y
        return float(self.knobs.print_scale), float(self.knobs.print_scale if sy is None else sy)

    @property
    def flat(self) -> bool:
        return self.knobs.flatness_mm == 0

    @property
    def physical_size_mm(self) -> tuple[float, float]:
        w, h = self.board.size_mm
        sx, sy = self.print_scale_xy
        return w * sx, h * sy

    def _raw(self, x, y):
        x, y = np.asarray(x, np.float64), np.asarray(y, np.float64)
        out = np.zeros(np.broadcast(x, y).shape)
        for kx, ky, ph, a in self._modes:
            out += a * np.cos(kx * x + ky * y + ph)
        return out

    def height(self, x, y) -> np.ndarray:
        """h (mm) at board points (x, y) mm (any matching shapes); 0 for a flat board."""
        if self.flat:
            return np.zeros(np.broadcast(np.asarray(x), np.asarray(y)).shape)
        return self._scale * self._raw(x, y)

    def height_lookup(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """:meth:`height` for whole images of points (float32), interpolated in a table of 4 samples per mm: the
        renderer asks for ~1.3 M points three times a frame, where the six cosines would cost ~0.3 s."""
        if "_table" not in self.__dict__:
            w, h = self.physical_size_mm
            xs, ys = np.arange(0, w + 2, 0.25) - 1, np.arange(0, h + 2, 0.25) - 1  # 1 mm beyond each edge
            self._table = self.height(xs[None, :], ys[:, None]).astype(np.float32)
        return cv2.remap(self._table, np.float32(4) * (x + np.float32(1)), np.float32(4) * (y + np.float32(1)),
                         cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)

    def gradient(self, x: float, y: float) -> tuple[float, float]:
        if self.flat:
            return 0.0, 0.0
        gx = sum(-a * kx * np.sin(kx * x + ky * y + ph) for kx, ky, ph, a in self._modes) * self._scale
        gy = sum(-a * ky * np.sin(kx * x + ky * y + ph) for kx, ky, ph, a in self._modes) * self._scale
        return float(gx), float(gy)

    def rest(self, T_board_from_obj: Pose) -> Pose:
        """Where an object placed at ``T_board_from_obj`` (the plan's pose, in the board file's nominal mm on a flat
        board) really lies: placed by the print, so moved with its scale, then lifted by the surface height under its
        origin and tilted with the surface there."""
        T = T_board_from_obj.matrix.copy()
        T[:2, 3] *= self.print_scale_xy
        if self.flat:
            return Pose(T, "board", "obj")
        x, y = T[0, 3], T[1, 3]
        gx, gy = self.gradient(x, y)
        # the surface is z = -h(x, y) in the board frame
        return Pose(rest_on_surface(T, -float(self.height(x, y)), -gx, -gy), "board", "obj")
