"""Random rig states for rendering simulated frames without a plan (placements: :mod:`xray6d.calibration.placement`)."""

from __future__ import annotations

import numpy as np

from xray6d.calibration.carm import CarmModel
from xray6d.hardware.state import RigState


def random_state(carm: CarmModel, rng: np.random.Generator, rotation_deg: float = 45.0,
                 table_offset_mm: float = 40.0) -> RigState:
    """A state in the paper's cube protocol ranges: rotations uniform in ±rotation_deg, SID and FOV uniform in the
    C-arm's ranges, table ±table_offset_mm about the isocentre height."""
    r = rng.uniform(-rotation_deg, rotation_deg, 3)
    t = rng.uniform(-table_offset_mm, table_offset_mm, 3)
    return RigState(rx=r[0], ry=r[1], rz=r[2],
                    sid=rng.uniform(carm.sid_mm.min, carm.sid_mm.max),
                    fov=rng.uniform(carm.fov_diagonal_mm.min, carm.fov_diagonal_mm.max),
                    tx=t[0], ty=t[1], tz=carm.table.iso_height_mm + t[2])
