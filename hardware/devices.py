"""Device interfaces: the C-arm, the table, X-ray image delivery and the detector camera.

Every backend (the in-process simulator, the SCPI drivers, a future vendor driver) implements these, and the safety
rules live here so that no backend can skip them: a motion command outside the C-arm model's ranges raises
:class:`OutOfRange` and one given while axes move raises :class:`MotionInProgress`, both before anything is sent.
Angles in degrees, lengths in mm.
"""

from __future__ import annotations

from abc import ABC, abstractmethod

import numpy as np
from pydicom.dataset import Dataset

from xray6d.calibration.carm import CarmModel
from xray6d.hardware.errors import DeviceRefused, MotionInProgress
from xray6d.hardware.state import CARM_AXES, TABLE_AXES, check_axes


class _Axes(ABC):
    """A group of axes that move together to an absolute position."""

    axes: tuple[str, ...] = ()
    identity: str = "unknown"

    def __init__(self, model: CarmModel):
        self.model = model

    def move(self, **target: float) -> None:
        """Start an absolute move of every axis of the group; returns once the device has accepted it."""
        if set(target) != set(self.axes):
            raise TypeError(f"move needs exactly the axes {', '.join(self.axes)}; got {', '.join(sorted(target))}")
        values = {a: float(target[a]) for a in self.axes}
        check_axes(self.model, values)
        if self.is_moving():
            raise MotionInProgress(f"{type(self).__name__}: axes still moving; no motion command was sent")
        self._move(values)

    @abstractmethod
    def _move(self, target: dict[str, float]) -> None:
        """Send the (already checked) absolute move."""

    @abstractmethod
    def is_moving(self) -> bool:
        """True while any axis of the group travels or settles."""

    @abstractmethod
    def position(self) -> dict[str, float]:
        """The read-back (encoder) position of every axis of the group."""

    @abstractmethod
    def stop(self) -> None:
        """Stop every axis of the group now. Must be safe to call at any time, also while nothing moves."""

    def close(self) -> None:
        """Release the link; the default has none."""


class Carm(_Axes):
    """C-arm: rotations ``rx, ry, rz`` (deg), ``sid`` and FOV diagonal ``fov`` (mm), and the exposure switch."""

    axes = CARM_AXES

    @abstractmethod
    def expose(self) -> str:
        """Fire one exposure at the current state and return its SOP Instance UID, by which the image is matched."""

    def cbct(self) -> list[str]:
        """Run a cone-beam CT sweep from the current state; the SOP Instance UIDs of the reconstructed slices, which
        arrive like exposures. C-arms without a 3D option refuse."""
        raise DeviceRefused(-113, "this C-arm offers no cone-beam CT", "cbct")


class Table(_Axes):
    """Patient table: ``tx, ty, tz`` (mm)."""

    axes = TABLE_AXES


class XrayImages(ABC):
    """Where the X-ray images of exposures arrive (a storage SCP, an export folder, the simulator itself)."""

    @abstractmethod
    def wait_for(self, uid: str, timeout_s: float) -> Dataset:
        """The dataset with SOP Instance UID ``uid``; raise :class:`ImageNotReceived` after ``timeout_s``."""

    def close(self) -> None:
        """Stop receiving."""


class Camera(ABC):
    """The optical camera on the detector."""

    identity: str = "unknown"

    @abstractmethod
    def grab(self) -> np.ndarray:
        """One current frame: (h, w) uint8 grayscale or (h, w, 3) uint8 BGR."""

    def close(self) -> None:
        """Release the camera."""
