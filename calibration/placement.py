"""Where a rigid thing lies on the board: the six "side up" rests of an instrument (DESIGN §2, §7).

Plans place instruments by side; a real run, the simulator and ``label project`` all compute ``T_board_from_obj``
here, from the plan alone.
"""

from __future__ import annotations

import numpy as np

from xray6d.calibration.charuco import BoardSpec
from xray6d.calibration.frames import Pose, make_transform
from xray6d.calibration.instrument import InstrumentModel
from xray6d.calibration.rotations import rodrigues_to_matrix, rotation_about

#: The six "side up" orientations of an object resting on the board: which obj axis points up (-z of the board).
SIDES = {"+z": (np.pi, "x"), "-z": (0.0, "x"), "+x": (np.pi / 2, "y"), "-x": (-np.pi / 2, "y"),
         "+y": (-np.pi / 2, "x"), "-y": (np.pi / 2, "x")}


def resting_on_board(instrument: InstrumentModel, board: BoardSpec, side_up: str = "+z",
                     spin_deg: float = 0.0, offset_mm: tuple[float, float] = (0.0, 0.0)) -> Pose:
    """``T_board_from_obj`` for the instrument lying on the board's centre with obj axis ``side_up`` pointing up.

    ``spin_deg`` turns it about the vertical, ``offset_mm`` moves it along the board's x and y.
    """
    if side_up not in SIDES:
        raise ValueError(f"side_up {side_up!r} unknown; allowed: {', '.join(SIDES)}")
    angle, axis = SIDES[side_up]
    R = rotation_about("z", np.radians(spin_deg)) @ rotation_about(axis, angle)
    corners = instrument.corners @ R.T
    w, h = board.size_mm
    # Up is -z in the board frame; the lowest point of the rotated box touches the board (z = 0).
    t = [w / 2 + offset_mm[0], h / 2 + offset_mm[1], -corners[:, 2].max()]
    return Pose(make_transform(R, t), "board", "obj")


def rest_on_surface(T_board_from_obj: np.ndarray, z_mm: float, dz_dx: float, dz_dy: float) -> np.ndarray:
    """``T_board_from_obj`` (4, 4) of an object placed for a flat board, moved onto a board surface that at the
    object's (x, y) lies at board depth ``z_mm`` (the board's z points into it, so a bulge towards the camera is
    negative) with slopes ``dz_dx``, ``dz_dy``: lifted with the surface and tilted with it about the contact point."""
    T = np.asarray(T_board_from_obj, dtype=np.float64)
    x, y = T[0, 3], T[1, 3]
    # Normal pointing out of the board (towards -z) of the surface z = f(x, y): (f_x, f_y, -1), normalised.
    n = np.array([dz_dx, dz_dy, -1.0]) / np.sqrt(1.0 + dz_dx ** 2 + dz_dy ** 2)
    axis = np.cross([0.0, 0.0, -1.0], n)
    s = float(np.linalg.norm(axis))
    R = np.eye(3) if s < 1e-15 else rodrigues_to_matrix(axis / s * np.arcsin(min(s, 1.0)))
    about = make_transform(np.eye(3), [x, y, 0.0])
    return about @ make_transform(R, [0.0, 0.0, z_mm]) @ np.linalg.inv(about) @ T
