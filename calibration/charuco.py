"""ChArUco board specifications (``fixtures/boards/*.yaml``) and their geometry in the ``board`` frame.

The ``board`` frame: origin at the board's outer top-left chessboard corner, x along the columns (right), y along the
rows (down), z into the board, in mm -- OpenCV's convention for ``CharucoBoard`` object points.
"""

from __future__ import annotations

from functools import cached_property
from pathlib import Path
from typing import Literal, Optional

import cv2
import numpy as np
from pydantic import Field, field_validator, model_validator

from xray6d.config import Strict, load_model

DICTIONARIES = {name: getattr(cv2.aruco, name) for name in dir(cv2.aruco) if name.startswith("DICT_")}
_DICT_SIZES = {"_50": 50, "_100": 100, "_250": 250, "_1000": 1000}


class BoardSpec(Strict):
    """A printed ChArUco board. Lengths in mm.

    ``squares_y`` must be odd: OpenCV changed the marker layout of boards with an even row count (the legacy
    pattern), and a board printed by one convention is then misread by the other.
    """

    name: str
    kind: Literal["charuco"] = "charuco"
    dictionary: str
    squares_x: int = Field(ge=3, le=64)
    squares_y: int = Field(ge=3, le=64)
    square_mm: float = Field(gt=0, le=500)
    marker_mm: float = Field(gt=0, le=500)
    #: The print's scale along the board's x and y (physical mm per mm of the file): a printer stretches each axis
    #: by 0.1-0.5 %, one more than the other. 1 in a board file; ``calibrate board`` measures them.
    scale_x: float = Field(1.0, gt=0.9, lt=1.1)
    scale_y: float = Field(1.0, gt=0.9, lt=1.1)
    #: where a measured board's scales come from (``calibrate board``: the session, views, 1-sigma, RMS)
    measured: Optional[dict] = None

    @field_validator("dictionary")
    @classmethod
    def _known_dictionary(cls, v: str) -> str:
        if v not in DICTIONARIES:
            raise ValueError(f"unknown ArUco dictionary {v!r}; allowed: {', '.join(sorted(DICTIONARIES))}")
        return v

    @field_validator("squares_y")
    @classmethod
    def _odd_rows(cls, v: int) -> int:
        if v % 2 == 0:
            raise ValueError(f"must be odd (got {v}): even row counts have two incompatible OpenCV marker layouts")
        return v

    @model_validator(mode="after")
    def _fits(self) -> "BoardSpec":
        if self.marker_mm >= self.square_mm:
            raise ValueError(f"marker_mm ({self.marker_mm}) must be smaller than square_mm ({self.square_mm})")
        n_markers = (self.squares_x * self.squares_y) // 2
        size = next((n for suffix, n in _DICT_SIZES.items() if self.dictionary.endswith(suffix)), None)
        if size is not None and n_markers > size:
            raise ValueError(f"a {self.squares_x}x{self.squares_y} board needs {n_markers} markers; "
                             f"{self.dictionary} has {size}")
        return self

    def __getstate__(self):
        # The cached OpenCV board cannot be pickled (process pools ship boards to workers); it is rebuilt on use.
        state = super().__getstate__()
        d = {k: v for k, v in state["__dict__"].items() if k not in ("cv_board", "corners_board")}
        return {**state, "__dict__": d}

    @property
    def size_mm(self) -> tuple[float, float]:
        """(width, height) of the chessboard area in mm, as printed (:attr:`scale_x`, :attr:`scale_y`)."""
        return self.squares_x * self.square_mm * self.scale_x, self.squares_y * self.square_mm * self.scale_y

    @cached_property
    def cv_board(self) -> cv2.aruco.CharucoBoard:
        dictionary = cv2.aruco.getPredefinedDictionary(DICTIONARIES[self.dictionary])
        return cv2.aruco.CharucoBoard((self.squares_x, self.squares_y), self.square_mm, self.marker_mm, dictionary)

    @cached_property
    def corners_board(self) -> np.ndarray:
        """Inner chessboard corners (N, 3) in the ``board`` frame (mm, z = 0, as printed: scaled by
        :attr:`scale_x` and :attr:`scale_y`), indexed by ChArUco corner id."""
        P = np.asarray(self.cv_board.getChessboardCorners(), dtype=np.float64).reshape(-1, 3)
        return P * np.array([self.scale_x, self.scale_y, 1.0])

    def render(self, px_per_mm: float) -> np.ndarray:
        """The board's file as it is sent to the printer: uint8 (H, W) with pixel ``(i, j)`` covering file mm
        ``[j, j+1) / px_per_mm`` in x (the print's own scale is not applied).

        File mm ``X`` maps to image column ``X * px_per_mm - 0.5`` (pixel centres at integers).
        """
        w_mm, h_mm = self.squares_x * self.square_mm, self.squares_y * self.square_mm
        size = (int(round(w_mm * px_per_mm)), int(round(h_mm * px_per_mm)))
        if abs(size[0] - w_mm * px_per_mm) > 1e-6 or abs(size[1] - h_mm * px_per_mm) > 1e-6:
            raise ValueError(f"px_per_mm={px_per_mm} does not give a whole number of pixels for {w_mm}x{h_mm} mm")
        return self.cv_board.generateImage(size, marginSize=0, borderBits=1)


def load_board(path: str | Path) -> BoardSpec:
    """Load and validate a board YAML; raises :class:`xray6d.errors.ConfigError` naming the field."""
    return load_model(BoardSpec, path)
