"""The in-process simulated backend (``--backend sim``, the default): the device interfaces on a :class:`SimRig`.

No server, no sockets: the same safety checks and the same :class:`xray6d.hardware.rig.Rig` as with real devices, with the
simulator's behaviour (motion times, positioning errors, encoder noise) from :mod:`xray6d.hardware.sim.device`.
"""

from __future__ import annotations

import numpy as np
from pydicom.dataset import Dataset

from xray6d.hardware.devices import Camera, Carm, Table, XrayImages
from xray6d.hardware.errors import DeviceRefused
from xray6d.hardware.images import Inbox
from xray6d.hardware.rig import Rig
from xray6d.hardware.sim.device import SimRefused, SimRig
from xray6d.hardware.sim.lab import SimulatedLab


class _SimAxes:
    """Shared by the simulated C-arm and table: ``group`` names the axes of :class:`SimRig` they drive."""

    group = ""
    sim: SimRig

    def _move(self, target):
        try:
            (self.sim.move_carm if self.group == "carm" else self.sim.move_table)(**target)
        except SimRefused as exc:
            raise DeviceRefused(exc.code, str(exc), "move") from None

    def is_moving(self) -> bool:
        return self.sim.moving(self.group)

    def position(self):
        return dict(zip(self.axes, self.sim.reported(self.group), strict=True))

    def stop(self) -> None:
        self.sim.stop(self.group)


class SimCarm(_SimAxes, Carm):
    group = "carm"

    def __init__(self, sim: SimRig, images: "SimImages"):
        Carm.__init__(self, sim.lab.carm)
        self.sim, self.images = sim, images
        self.identity = sim.identity

    def expose(self) -> str:
        try:
            exp = self.sim.expose()
        except SimRefused as exc:
            raise DeviceRefused(exc.code, str(exc), "expose") from None
        self.images.deliver(exp.dataset)
        return exp.uid

    def cbct(self) -> list[str]:
        try:
            series = self.sim.cbct()
        except SimRefused as exc:
            raise DeviceRefused(exc.code, str(exc), "cbct") from None
        for ds in series:
            self.images.deliver(ds)
        return [str(ds.SOPInstanceUID) for ds in series]


class SimTable(_SimAxes, Table):
    group = "table"

    def __init__(self, sim: SimRig):
        Table.__init__(self, sim.lab.carm)
        self.sim = sim
        self.identity = sim.identity.replace("CARM-SIM", "TABLE-SIM")


class SimImages(XrayImages):
    """Images handed over in memory, keyed by SOP Instance UID, as a storage SCP would hold them."""

    def __init__(self):
        self._inbox = Inbox()

    def deliver(self, ds: Dataset) -> None:
        self._inbox.put(str(ds.SOPInstanceUID), ds)

    def wait_for(self, uid: str, timeout_s: float) -> Dataset:
        return self._inbox.take(uid, timeout_s, "simulator")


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
