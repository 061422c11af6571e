"""The in-process simulated backend (``--backend sim``, the default): the device interfaces on a :class:`SimRig`.

No server, no sockets: the same safety checks and the same :class:`hardware.rig.Rig` as with real devices, with the
simulator's behaviour (motion times, positioning errors, encoder noise) from :mod:`hardware.sim.device`.
"""

from __future__ import annotations

import threading
import time

import numpy as np
from pydicom.dataset import Dataset

from hardware.devices import Camera, Carm, Table, XrayImages
from hardware.errors import DeviceRefused, ImageNotReceived
from hardware.rig import Rig
from hardware.sim.device import SimRefused, SimRig
from hardware.sim.lab import SimulatedLab


class SimCarm(Carm):
    def __init__(self, sim: SimRig, images: "SimImages"):
        super().__init__(sim.lab.carm)
        self.sim, self.images = sim, images
        self.identity = sim.identity

    def _move(self, target):
        try:
            self.sim.move_carm(**target)
        except SimRefused as exc:
            raise DeviceRefused(exc.code, str(exc), "move") from None

    def is_moving(self) -> bool:
        return self.sim.moving("carm")

    def position(self):
        return dict(zip(self.axes, self.sim.reported("carm")))

    def stop(self) -> None:
        self.sim.stop("carm")

    def expose(self) -> str:
        try:
            exp = self.sim.expose()
        except SimRefused as exc:
            raise DeviceRefused(exc.code, str(exc), "expose") from None
        self.images.deliver(exp.dataset)
        return exp.uid


class SimTable(Table):
    def __init__(self, sim: SimRig):
        super().__init__(sim.lab.carm)
        self.sim = sim
        self.identity = sim.identity.replace("CARM-SIM", "TABLE-SIM")

    def _move(self, target):
        try:
            self.sim.move_table(**target)
        except SimRefused as exc:
            raise DeviceRefused(exc.code, str(exc), "move") from None

    def is_moving(self) -> bool:
        return self.sim.moving("table")

    def position(self):
        return dict(zip(self.axes, self.sim.reported("table")))

    def stop(self) -> None:
        self.sim.stop("table")


class SimImages(XrayImages):
    """Images handed over in memory, keyed by SOP Instance UID, as a storage SCP would hold them."""

    def __init__(self):
        self._images: dict[str, Dataset] = {}
        self._cond = threading.Condition()

    def deliver(self, ds: Dataset) -> None:
        with self._cond:
            self._images[str(ds.SOPInstanceUID)] = ds
            self._cond.notify_all()

    def wait_for(self, uid: str, timeout_s: float) -> Dataset:
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while uid not in self._images:
                left = deadline - time.monotonic()
                if left <= 0:
                    raise ImageNotReceived(f"no image with SOP Instance UID {uid} within {timeout_s:g} s")
                self._cond.wait(left)
            return self._images.pop(uid)


class SimCamera(Camera):
    def __init__(self, sim: SimRig):
        self.sim = sim
        self.identity = sim.identity.replace("CARM-SIM", "CAMERA-SIM")

    def grab(self) -> np.ndarray:
        return self.sim.grab()


def sim_rig(lab: SimulatedLab, seed: int = 0, time_scale: float = 0.0, **rig_options) -> tuple[Rig, SimRig]:
    """A :class:`Rig` on the in-process simulator, and the simulator itself (scene control and ground truth).

    Settling is part of the simulated motion, so the rig does not wait again.
    """
    sim = SimRig(lab, seed=seed, time_scale=time_scale)
    images = SimImages()
    rig_options.setdefault("settle_s", 0.0)
    return Rig(SimCarm(sim, images), SimTable(sim), images, SimCamera(sim), **rig_options), sim
