"""The rigs ``acquire run`` drives, and how each gets an instrument onto the board.

- ``sim``: the in-process simulator (the default; no server, no sockets).
- ``scpi``: the line-protocol drivers (``--carm``, ``--table`` URLs), X-ray images by C-STORE into a storage SCP this
  process runs (or from an export folder), the camera over the protocol (the simulator) or by ``cv2.VideoCapture``.

Placing the instrument is the operator's job in a real lab; the simulators do it themselves (``SIM:PLACE`` over the
wire). The scene control also fetches the ground truth where the backend has one.
"""

from __future__ import annotations

import json
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from xray6d.acquire.plan import Plan
from xray6d.calibration.frames import Pose
from xray6d.calibration.rotations import euler_to_matrix, matrix_to_euler
from xray6d.hardware.camera import VideoCaptureCamera
from xray6d.hardware.images import ExportFolder, StorageSCP
from xray6d.hardware.rig import Rig
from xray6d.hardware.scpi import ScpiCamera, ScpiCarm, ScpiLink, ScpiTable


class Scene:
    """Scene control: put the plan's instrument on the board; truth where there is one."""

    has_truth = False

    def place(self, plan: Plan, placement: int) -> None:
        raise NotImplementedError

    def before_frame(self, frame_id: str, attempt: int) -> None:
        """Called before each attempt at a frame."""

    def truth(self, uid: str) -> dict | None:
        return None

    def rig_truth(self) -> dict | None:
        return None

    def cbct_truth(self) -> dict | None:
        """The truth of the last CBCT sweep, where the backend has one."""
        return None


class SimScene(Scene):
    """The in-process simulator: places directly, and reseeds per frame so that a frame renders the same whether the
    run went straight through or was killed and resumed."""

    has_truth = True

    def __init__(self, sim, seed: int):  # sim: hardware.sim.device.SimRig, imported only by open_sim
        self.sim, self.seed = sim, seed

    def place(self, plan: Plan, placement: int) -> None:
        self.sim.clear()
        self.sim.place(plan.instrument, plan.board_poses[placement])
        self.sim.set_phantom(plan.spec.phantom)

    def before_frame(self, frame_id: str, attempt: int) -> None:
        self.sim.reseed([self.seed, attempt, *frame_id.encode()])

    def truth(self, uid: str) -> dict | None:
        return next((e.truth for e in reversed(self.sim.exposures) if e.uid == uid), None)

    def rig_truth(self) -> dict:
        return self.sim.lab.rig_truth()

    def cbct_truth(self) -> dict | None:
        return self.sim.last_cbct_truth


class WireSimScene(Scene):
    """``carm-sim serve`` on the other end of the link: ``SIM:PLACE``, ``SIM:PHANT``, ``SIM:TRUTH?``."""

    has_truth = True

    def __init__(self, link: ScpiLink):
        self.link = link

    def place(self, plan: Plan, placement: int) -> None:
        T: Pose = plan.board_poses[placement]
        with warnings.catch_warnings():
            # A side-up pose sits at gimbal lock (ry = 90); any of its Euler triples is exact, so which one is fine.
            warnings.simplefilter("ignore", UserWarning)
            euler = np.degrees(matrix_to_euler(T.matrix[:3, :3], "xyz"))
        if not np.allclose(euler_to_matrix(np.radians(euler), "xyz"), T.matrix[:3, :3], atol=1e-12):
            raise ValueError(f"placement {placement}: rotation does not survive the Euler round trip")
        self.link.call("SIM:CLEAR")
        self.link.call("SIM:PLACE", str(plan.object_path), *map(float, T.matrix[:3, 3]), *map(float, euler))
        self.link.call("SIM:PHANT", 1.0 if plan.spec.phantom else 0.0)

    def truth(self, uid: str) -> dict:
        return json.loads(self.link.call("SIM:TRUTH?", uid, block=True))

    def rig_truth(self) -> dict:
        return json.loads(self.link.call("SIM:RIG?", block=True))

    def cbct_truth(self) -> dict:
        return json.loads(self.link.call("SIM:CBCT?", block=True))


class OperatorScene(Scene):
    """A real lab: ask the operator (through ``prompt``, which the CLI supplies) to place the instrument."""

    def __init__(self, prompt: Callable[[str], None]):
        self.prompt = prompt

    def place(self, plan: Plan, placement: int) -> None:
        pl = plan.spec.placements[placement]
        how = (f"with side {pl.side_up} up, turned {pl.spin_deg:g} deg, offset {list(pl.offset_mm)} mm from the board "
               f"centre" if pl.side_up else f"at T_board_from_obj {pl.T_board_from_obj.model_dump()}")
        self.prompt(f"Place {plan.instrument.name} on the board {how}, then press Enter")


@dataclass
class Backend:
    rig: Rig
    scene: Scene
    info: dict = field(default_factory=dict)  # what session.json records about the run's devices

    def close(self) -> None:
        self.rig.close()


def open_sim(plan: Plan, seed: int | None = None, time_scale: float = 0.0) -> Backend:
    """The in-process simulator of the plan's lab. The one place a run imports ``hardware.sim``: a real run never
    loads the simulator."""
    from xray6d.hardware.sim.backend import sim_rig
    from xray6d.hardware.sim.lab import SimulatedLab

    lab = SimulatedLab.from_file(plan.lab_path)
    seed = plan.spec.seed if seed is None else seed
    rig, sim = sim_rig(lab, seed=seed, time_scale=time_scale)
    return Backend(rig, SimScene(sim, seed), {"backend": "sim", "lab": str(plan.lab_path), "seed": seed,
                                             "time_scale": time_scale, "devices": rig.identities()})


def open_scpi(plan: Plan, carm_url: str, table_url: str | None = None, camera: str = "scpi",
              scp_host: str = "127.0.0.1", scp_port: int = 11112, ae_title: str = "XRAY6D",
              export_folder: Path | None = None, timeout_s: float = 1.0,
              prompt: Callable[[str], None] | None = None) -> Backend:
    """The line-protocol rig. ``camera``: ``scpi`` (frames over the C-arm link, as the simulator serves them), a
    device index, or a ``cv2.VideoCapture`` URL."""
    # One link per port, shared by the drivers on it: a second handle on one UART would interleave their bytes.
    links: dict[str, ScpiLink] = {}

    def link(url: str) -> ScpiLink:
        if url not in links:
            links[url] = ScpiLink(url, timeout_s=timeout_s)
        return links[url]

    carm_link = link(carm_url)
    table_link = link(table_url or carm_url)
    images = ExportFolder(export_folder) if export_folder is not None else StorageSCP(scp_host, scp_port, ae_title)
    carm, table = ScpiCarm(carm_link, plan.carm), ScpiTable(table_link, plan.carm)
    if camera == "scpi":
        cam = ScpiCamera(carm_link, timeout_s=max(timeout_s, 5.0))
    else:
        cam = VideoCaptureCamera(int(camera) if camera.isdigit() else camera, flush=4)
    rig = Rig(carm, table, images, cam, settle_s=None if not carm.identity.startswith("XRAY6D,CARM-SIM") else 0.0)
    if carm.identity.startswith("XRAY6D,CARM-SIM"):
        scene: Scene = WireSimScene(carm_link)
    elif prompt is not None:
        scene = OperatorScene(prompt)
    else:
        raise ValueError("a real C-arm needs an operator prompt to place the instrument")
    where = (f"export folder {export_folder}" if export_folder is not None
             else f"C-STORE to {ae_title}@{images.address[0]}:{images.address[1]}")
    options = {"carm": carm_url, "table": table_url, "camera": camera, "scp_host": scp_host, "scp_port": scp_port,
               "export_folder": None if export_folder is None else str(export_folder)}
    return Backend(rig, scene, {"backend": "scpi", "carm": carm_url, "table": table_url or carm_url,
                                "camera": camera, "images": where, "options": options,
                                "devices": rig.identities()})
