"""The simulated lab: a C-arm, a table with a printed board, a detector camera, instruments, optional anatomy.

:class:`SimulatedLab` turns a commanded rig state and the instruments' placements on the board into what the real
devices would deliver -- an optical frame and an X-ray frame with its projection model and the reported state -- and
the ground truth that no production code reads (DESIGN §5).
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from xray6d.calibration.camera import CameraModel
from xray6d.calibration.carm import CarmModel
from xray6d.calibration.charuco import BoardSpec
from xray6d.calibration.frames import Pose
from xray6d.calibration.instrument import InstrumentModel
from xray6d.calibration.lab import load_lab
from xray6d.calibration.targets import CirclePlate, Dome, Target
from xray6d.calibration.xray import XrayProjection
from xray6d.hardware.sim.dicom import representable
from xray6d.hardware.sim.kinematics import realise, source_offset_mm
from xray6d.hardware.state import RigState
from xray6d.hardware.sim.board import BoardSurface
from xray6d.hardware.sim.knobs import SimKnobs, load_knobs
from xray6d.hardware.sim.optical import OpticalRenderer
from xray6d.hardware.sim.phantom import spine_phantom
from xray6d.hardware.sim.xray import Body, render_xray


@dataclass(frozen=True)
class Placement:
    """An instrument or a calibration target, and where it lies on the board."""

    instrument: InstrumentModel | Target
    T_board_from_obj: Pose


def dome_bodies(dome: Dome) -> list[Body]:
    """The dome for the X-ray renderer: the foam cap, and the cylinders as inclusions replacing foam."""
    cap, cylinders = dome.meshes()
    s = dome.spec
    return [Body(cap.vertices, cap.faces, s.foam_mu_per_mm)] + [
        Body(c.vertices, c.faces, s.plastic_mu_per_mm - s.foam_mu_per_mm) for c in cylinders]


@dataclass(frozen=True)
class SimFrame:
    optical: np.ndarray  # (h, w) uint8
    xray_pixels: np.ndarray  # (rows, cols) uint16, 12 bits stored
    xray: XrayProjection  # the projection model the DICOM header states (DICOM-representable)
    commanded: RigState
    true: RigState
    reported: RigState
    T_src_from_board: Pose
    T_cam_from_board: Pose
    T_src_from_obj: tuple[Pose, ...]  # one per placement
    #: the projection the exposure really made: ``xray`` unless the C-arm flexes (``carm.flex_mm``)
    xray_true: XrayProjection

    def truth(self) -> dict:
        """The per-frame truth record of DESIGN §5 (``truth/<frame>.json``)."""
        return truth_record(self.xray_true, self.commanded, self.true, self.reported,
                            self.T_src_from_board, self.T_cam_from_board, self.T_src_from_obj)


def truth_record(xray: XrayProjection, commanded: RigState, true: RigState, reported: RigState,
                 T_src_from_board: Pose, T_cam_from_board: Pose, T_src_from_obj, **extra) -> dict:
    """The one assembly of a frame's truth record (``truth/<frame>.json``, docs/formats.md): poses (4x4, mm),
    K, the commanded, true and reported states; ``extra`` adds what the caller knows (UID, objects, phantom)."""
    return {
        **extra,
        "T_src_from_obj": [T.matrix.tolist() for T in T_src_from_obj],
        "K_xray": xray.K.tolist(),
        "T_src_from_board": T_src_from_board.matrix.tolist(),
        "T_cam_from_board": T_cam_from_board.matrix.tolist(),
        "state_true": true.to_dict(),
        "state_commanded": commanded.to_dict(),
        "state_reported": reported.to_dict(),
    }


class SimulatedLab:
    """The virtual rig of one lab fixture (``fixtures/lab/*.yaml``) with its simulator knobs."""

    def __init__(self, carm: CarmModel, board: BoardSpec, camera: CameraModel, T_det_from_cam: Pose,
                 T_table_from_board: Pose, knobs: SimKnobs, name: str = "sim-lab"):
        self.name = name
        self.carm = carm
        self.board = board
        self.camera = camera
        self.T_det_from_cam = T_det_from_cam
        self.T_table_from_board = T_table_from_board
        self.knobs = knobs
        self.surface = BoardSurface(board, knobs.board)
        self.optical = OpticalRenderer(camera, board, knobs.optical, self.surface)

    @classmethod
    def from_file(cls, path: str | Path, knobs: SimKnobs | None = None) -> "SimulatedLab":
        """Load a lab fixture; ``knobs`` overrides the knobs file it names."""
        lab = load_lab(path)
        if knobs is None:
            knobs = load_knobs(lab.knobs_path) if lab.knobs_path else SimKnobs()
        return cls(lab.carm, lab.board, lab.camera, lab.T_det_from_cam, lab.T_table_from_board, knobs, lab.name)

    def rig_truth(self) -> dict:
        """``truth/rig.json`` (DESIGN §5)."""
        return {
            "lab": self.name,
            "camera": self.camera.to_dict(),
            "T_det_from_cam": self.T_det_from_cam.matrix.tolist(),
            "T_table_from_board": self.T_table_from_board.matrix.tolist(),
            "source_isocenter_mm": self.carm.source_isocenter_mm,
            "carm": self.carm.name,
            "board": self.board.name,
            "board_print_scale": list(self.surface.print_scale_xy),  # physical mm per mm of the file, x and y
        }

    def representable_state(self, true: RigState) -> tuple[RigState, XrayProjection]:
        """The projection model at a true state, rounded to what the DICOM header can hold, and the state with SID
        and FOV rounded the same way, so that header, truth and rendering agree to the last bit."""
        xray = representable(self.carm.xray_projection(true.sid, true.fov))
        return replace(true, sid=xray.sid_mm, fov=xray.fov_diagonal_mm), xray

    def true_projection(self, true: RigState, xray: XrayProjection) -> XrayProjection:
        """The projection an exposure really makes at a true state whose header states ``xray``: the focal spot
        off by :func:`source_offset_mm` against the detector (``XrayProjection.source_offset_mm``)."""
        d = source_offset_mm(self.carm, self.knobs, true)
        return replace(xray, source_offset_mm=tuple(d)) if d.any() else xray

    def poses(self, true: RigState, xray: XrayProjection) -> tuple[Pose, Pose]:
        """(``T_src_from_board``, ``T_cam_from_board``) at a DICOM-representable true state
        (:meth:`representable_state`). The detector, and the camera on it, go where the C-arm model puts them; ``src``
        is where the focal spot really is (:meth:`true_projection`)."""
        T_det_from_board = xray.T_src_from_det.inverse() @ self.carm.T_src_from_table(true) @ self.T_table_from_board
        return (self.true_projection(true, xray).T_src_from_det @ T_det_from_board,
                self.T_det_from_cam.inverse() @ T_det_from_board)

    def physical(self, pl: Placement) -> Pose:
        """Where a placement really lies on the printed, bulging board (``hardware/sim/board.py``)."""
        return self.surface.rest(pl.T_board_from_obj)

    def optical_at(self, true: RigState, xray: XrayProjection, placements: list[Placement],
                   rng: np.random.Generator) -> np.ndarray:
        """The detector camera's frame, (h, w) uint8, at a DICOM-representable true state and its projection
        (:meth:`representable_state`)."""
        _, T_cam_from_board = self.poses(true, xray)
        bodies, targets = [], []
        for pl in placements:
            T_cam_from_obj = T_cam_from_board @ self.physical(pl)
            if isinstance(pl.instrument, (CirclePlate, Dome)):
                targets.append((T_cam_from_obj, pl.instrument))
                continue
            for part in pl.instrument.parts:
                if part.displaces is None:  # inclusions are hidden inside their parent
                    body = Body(part.mesh.vertices, part.mesh.faces, part.mu_effective_per_mm)
                    bodies.append((T_cam_from_obj, body, pl.instrument.optical.gray, pl.instrument.optical.opacity))
        return self.optical.render(T_cam_from_board, bodies, rng, targets)

    def xray_at(self, true: RigState, xray: XrayProjection, placements: list[Placement], rng: np.random.Generator,
                phantom: Pose | None = None) -> tuple[np.ndarray, tuple[Pose, ...]]:
        """The exposure's stored pixels, (rows, cols) uint16, and ``T_src_from_obj`` per placement.

        ``phantom``: ``T_board_from_phantom`` to add the spine phantom, or None.
        """
        T_src_from_board, _ = self.poses(true, xray)
        bodies: list[tuple[Pose, Body]] = []
        per_placement = []
        for pl in placements:
            T_src_from_obj = T_src_from_board @ self.physical(pl)
            per_placement.append(T_src_from_obj)
            if isinstance(pl.instrument, CirclePlate):
                continue  # an optical target: printed paper on a stand, nothing an X-ray shows
            if isinstance(pl.instrument, Dome):
                bodies.extend((T_src_from_obj, b) for b in dome_bodies(pl.instrument))
                continue
            bodies.extend((T_src_from_obj, Body(p.mesh.vertices, p.mesh.faces, p.mu_effective_per_mm))
                          for p in pl.instrument.parts)
        if phantom is not None:
            T_src_from_phantom = T_src_from_board @ phantom
            bodies.extend((T_src_from_phantom, b) for b in spine_phantom())
        return render_xray(bodies, self.true_projection(true, xray), self.knobs.xray, rng), tuple(per_placement)

    def frame(self, commanded: RigState, placements: list[Placement], rng: np.random.Generator,
              phantom: Pose | None = None) -> SimFrame:
        """Move to ``commanded``, then take one optical frame and one X-ray exposure.

        ``phantom``: ``T_board_from_phantom`` to add the spine phantom to the X-ray, or None.
        """
        true, reported = realise(self.carm, self.knobs, commanded, rng)
        true, xray = self.representable_state(true)
        reported = replace(reported, sid=true.sid, fov=true.fov)
        T_src_from_board, T_cam_from_board = self.poses(true, xray)
        optical = self.optical_at(true, xray, placements, rng)
        pixels, T_src_from_obj = self.xray_at(true, xray, placements, rng, phantom)
        return SimFrame(optical, pixels, xray, commanded, true, reported, T_src_from_board, T_cam_from_board,
                        T_src_from_obj, self.true_projection(true, xray))
