"""The rig: C-arm, table, image delivery and camera driven together, with the checks a run depends on.

:meth:`Rig.move_to` refuses an out-of-range state before either device moves, waits for both to come to rest within
the time the axis speeds allow, settles, and compares the read-backs with the commanded state. Ctrl-C while axes
move stops them before the interrupt goes on. :meth:`Rig.capture` takes the optical frame and the X-ray exposure at
the same, resting state.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Callable

import numpy as np
from pydicom.dataset import Dataset

from xray6d.hardware.devices import Camera, Carm, Table, XrayImages
from xray6d.hardware.errors import ImageNotReceived, MotionTimeout, ReadbackMismatch
from xray6d.hardware.state import CARM_AXES, TABLE_AXES, RigState, check_in_range, travel_time_s


@dataclass(frozen=True)
class Tolerance:
    """Largest accepted difference between read-back and commanded position after a move.

    The defaults are ten times the simulator's positioning and encoder errors combined, and well inside what moves a
    label: 0.5° of C-arm angle moves a point 30 mm from the isocentre by 0.26 mm.
    """

    angle_deg: float = 0.5
    length_mm: float = 1.0

    def of(self, axis: str) -> float:
        return self.angle_deg if axis in ("rx", "ry", "rz") else self.length_mm


@dataclass(frozen=True)
class Capture:
    optical: np.ndarray  # (h, w) uint8 (or (h, w, 3) BGR from a colour camera)
    dataset: Dataset  # the X-ray frame as the modality delivered it
    uid: str  # its SOP Instance UID


class Rig:
    """Drive a C-arm, a table, the X-ray image delivery and the detector camera as one.

    Args:
        settle_s: wait after both devices report rest, for vibration to die down (the C-arm model's ``settle_s`` for
            real hardware; 0 for a simulator that already includes settling in its motion).
        timeout_margin: motion may take this many times the speed-limited travel time, plus ``timeout_floor_s``.
        image_timeout_s: how long an exposure's image may take to arrive.
        cbct_timeout_s: how long a CBCT sweep's whole series may take to arrive, from the sweep's command: a real
            sweep and its reconstruction come before the first slice, and a few hundred slices follow.
        poll_s: interval of the motion status polls.
    """

    def __init__(self, carm: Carm, table: Table, images: XrayImages, camera: Camera, *, settle_s: float | None = None,
                 tolerance: Tolerance = Tolerance(), timeout_margin: float = 2.0, timeout_floor_s: float = 10.0,
                 image_timeout_s: float = 10.0, cbct_timeout_s: float = 120.0, poll_s: float = 0.01,
                 sleep: Callable[[float], None] = time.sleep):
        self.carm, self.table, self.images, self.camera = carm, table, images, camera
        self.model = carm.model
        self.settle_s = self.model.settle_s if settle_s is None else settle_s
        self.tolerance = tolerance
        self.timeout_margin, self.timeout_floor_s = timeout_margin, timeout_floor_s
        self.image_timeout_s, self.cbct_timeout_s = image_timeout_s, cbct_timeout_s
        self.poll_s = poll_s
        self._sleep = sleep
        # The last target each group was sent and reached. A group whose target has not changed is not commanded
        # again: re-commanding a table to where it is still re-positions it (by its repeatability, ~0.1 mm), which
        # would move the calibration dome between its CBCT and the optical views.
        self._at: dict[str, tuple[float, ...] | None] = {"carm": None, "table": None}

    def identities(self) -> dict[str, str]:
        return {"carm": self.carm.identity, "table": self.table.identity, "camera": self.camera.identity}

    def position(self) -> RigState:
        """The read-back state of both devices."""
        return RigState(**self.carm.position(), **self.table.position())

    def move_to(self, state: RigState) -> RigState:
        """Move both devices to ``state`` and return the read-back state once they rest there.

        Raises :class:`OutOfRange` (nothing moved), :class:`MotionTimeout` (both stopped) or
        :class:`ReadbackMismatch`.
        """
        check_in_range(self.model, state)
        start = self.position()
        target = state.to_dict()
        expected = travel_time_s(self.model, start.to_dict(), target) + self.model.settle_s
        deadline = time.monotonic() + expected * self.timeout_margin + self.timeout_floor_s
        goal = {"carm": tuple(target[a] for a in CARM_AXES), "table": tuple(target[a] for a in TABLE_AXES)}
        try:
            for group, dev, axes in (("carm", self.carm, CARM_AXES), ("table", self.table, TABLE_AXES)):
                if self._at[group] != goal[group]:
                    self._at[group] = None  # unknown until the move is confirmed below
                    dev.move(**{a: target[a] for a in axes})
            while self.carm.is_moving() or self.table.is_moving():
                if time.monotonic() > deadline:
                    self.stop()
                    raise MotionTimeout(f"axes still moving {expected * self.timeout_margin + self.timeout_floor_s:.1f}"
                                        f" s after a move expected to take {expected:.1f} s; stopped")
                self._sleep(self.poll_s)
        except KeyboardInterrupt:
            self.stop()
            raise
        if self.settle_s > 0:
            self._sleep(self.settle_s)
        reported = self.position()
        off = {a: getattr(reported, a) - target[a] for a in target}
        bad = {a: d for a, d in off.items() if not abs(d) <= self.tolerance.of(a)}
        if bad:
            self._at = {"carm": None, "table": None}
            detail = ", ".join(f"{a} {target[a]:g} -> {getattr(reported, a):g}" for a in bad)
            raise ReadbackMismatch(f"read-back differs from the commanded state beyond tolerance: {detail}")
        self._at = goal
        return reported

    def capture(self) -> Capture:
        """The optical frame and the X-ray exposure at the current (resting) state."""
        optical = self.camera.grab()
        uid = self.carm.expose()
        return Capture(optical, self.images.wait_for(uid, self.image_timeout_s), uid)

    def scan_cbct(self) -> list[Dataset]:
        """A cone-beam CT sweep at the current (resting) state: the slices as the modality delivered them."""
        uids = self.carm.cbct()
        # One deadline for the series, not one exposure's per slice: a slice whose C-STORE was retried (the
        # modality's network timeout is about an exposure's) is late by that much, and is still on its way.
        deadline = time.monotonic() + self.cbct_timeout_s
        out = []
        for i, uid in enumerate(uids):
            try:
                out.append(self.images.wait_for(uid, max(deadline - time.monotonic(), 0.0)))
            except ImageNotReceived as exc:
                raise ImageNotReceived(f"CBCT series: {len(uids) - i} of its {len(uids)} slices not received within "
                                       f"{self.cbct_timeout_s:g} s of the sweep ({exc})") from exc
        return out

    def stop(self) -> None:
        """Stop both devices; a failure to stop one does not keep the other moving."""
        self._at = {"carm": None, "table": None}
        errors = []
        for dev in (self.carm, self.table):
            try:
                dev.stop()
            except Exception as exc:  # noqa: BLE001 - the other device must still be stopped
                errors.append(exc)
        if errors:
            raise errors[0]

    def close(self) -> None:
        for part in (self.camera, self.images, self.table, self.carm):
            part.close()
