"""The detector camera of a real lab: ``cv2.VideoCapture`` on a device index or a URL (RTSP, HTTP, a file).

A live camera hands out frames from a queue that fills while nobody reads; :meth:`VideoCaptureCamera.grab` throws
away ``flush`` buffered frames first so that the frame it returns was taken after the rig came to rest, not before
the move.
"""

from __future__ import annotations

import cv2
import numpy as np

from xray6d.hardware.devices import Camera
from xray6d.hardware.errors import CameraError


class VideoCaptureCamera(Camera):
    """Args:
        source: a device index (``0``) or anything ``cv2.VideoCapture`` opens (``rtsp://…``, a video file, an
            image sequence pattern such as ``frames/%04d.png``).
        flush: buffered frames to discard before each grab (0 for files and image sequences).
        gray: convert colour frames to (h, w) uint8 grayscale, as the board detector uses.
        size: ask the device for this (w, h); checked after opening.
    """

    def __init__(self, source: int | str, *, flush: int = 0, gray: bool = True, size: tuple[int, int] | None = None):
        self.source, self.flush, self.gray = source, int(flush), gray
        self._cap = cv2.VideoCapture(source)
        if not self._cap.isOpened():
            raise CameraError(f"camera {source!r}: cannot be opened by cv2.VideoCapture")
        if size is not None:
            self._cap.set(cv2.CAP_PROP_FRAME_WIDTH, size[0])
            self._cap.set(cv2.CAP_PROP_FRAME_HEIGHT, size[1])
            got = (int(self._cap.get(cv2.CAP_PROP_FRAME_WIDTH)), int(self._cap.get(cv2.CAP_PROP_FRAME_HEIGHT)))
            if got != tuple(size):
                self._cap.release()
                raise CameraError(f"camera {source!r}: asked for {size[0]}x{size[1]}, the device gives "
                                  f"{got[0]}x{got[1]}")
        self.identity = f"cv2.VideoCapture({source!r}) backend {self._cap.getBackendName()}"

    def grab(self) -> np.ndarray:
        for _ in range(self.flush):
            self._cap.grab()
        ok, frame = self._cap.read()
        if not ok or frame is None:
            raise CameraError(f"camera {self.source!r}: no frame (end of stream or device gone)")
        if self.gray and frame.ndim == 3:
            frame = cv2.cvtColor(frame, cv2.COLOR_BGR2GRAY)
        return frame

    def close(self) -> None:
        self._cap.release()
