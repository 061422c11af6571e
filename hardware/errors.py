"""Typed errors of the device layer.

:class:`OutOfRange` is bad input (a plan or a caller asked for a state the C-arm model forbids) and is raised before
anything is sent. The rest are device faults: what the drivers could not recover by retrying what is safe to retry.
"""

from __future__ import annotations

from xray6d.errors import Xray6dError


class DeviceError(Xray6dError):
    """A device, its link or its image delivery failed in a way the driver could not recover from."""

    exit_code = 1  # a device that failed, not bad input


class OutOfRange(DeviceError, ValueError):
    """A commanded axis value outside the C-arm model's range; nothing was sent."""

    exit_code = 2  # a commanded value the C-arm model forbids: bad input, nothing moved

    def __init__(self, axis: str, value: float, lo: float, hi: float, model: str = "C-arm model"):
        self.axis, self.value, self.lo, self.hi = axis, value, lo, hi
        super().__init__(f"{axis}={value:g} is outside the {model} range [{lo:g}, {hi:g}]; nothing was sent")


class LinkError(DeviceError):
    """The link timed out, disconnected or kept answering garbage after the bounded retries."""


class DeviceRefused(DeviceError):
    """The device answered a command with an error that retrying would not fix (SCPI code and message)."""

    def __init__(self, code: int, message: str, command: str = ""):
        self.code, self.message, self.command = code, message, command
        on = f" to {command!r}" if command else ""
        super().__init__(f"device refused{on}: {code},\"{message}\"")


class MotionInProgress(DeviceError):
    """A motion command was asked for while axes are still moving; nothing was sent."""


class MotionTimeout(DeviceError):
    """Axes did not come to rest within the time the axis speeds allow (with margin); they were stopped."""


class ReadbackMismatch(DeviceError):
    """After motion the device reports a position that differs from the commanded one by more than the tolerance."""


class ExposureUncertain(DeviceError):
    """An exposure command failed and the device could not tell whether it fired; it was not repeated."""


class ImageNotReceived(DeviceError):
    """The X-ray image of an exposure did not arrive (by C-STORE or in the export folder) within the timeout."""


class CameraError(DeviceError):
    """The camera could not be opened or delivered no frame."""
