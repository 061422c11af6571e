"""Simulated C-arm and table: commanded state in, true and reported state out, and the rig's poses.

The true state differs from the commanded one by the positioning error knobs, and the reported (encoder) state from
the true one by the encoder noise knobs. Only the true state decides what is rendered; the reported one goes to the
DICOM header, as on a real system.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from calibration.carm import CarmModel
from calibration.frames import Pose
from hardware.sim.knobs import SimKnobs
from hardware.state import RigState, check_in_range


def realise(model: CarmModel, knobs: SimKnobs, commanded: RigState,
            rng: np.random.Generator) -> tuple[RigState, RigState]:
    """(true, reported) states after moving to ``commanded``. SID and FOV are exact, as the modality reports them."""
    check_in_range(model, commanded)
    ca, ta = knobs.carm, knobs.table
    e_ang = rng.normal(0.0, 1.0, 3) * ca.angle_error_deg
    e_tab = rng.normal(0.0, 1.0, 3) * ta.position_error_mm
    true = replace(commanded, rx=commanded.rx + e_ang[0], ry=commanded.ry + e_ang[1], rz=commanded.rz + e_ang[2],
                   tx=commanded.tx + e_tab[0], ty=commanded.ty + e_tab[1], tz=commanded.tz + e_tab[2])
    n_ang = rng.normal(0.0, 1.0, 3) * ca.encoder_noise_deg
    n_tab = rng.normal(0.0, 1.0, 3) * ta.encoder_noise_mm
    reported = replace(true, rx=true.rx + n_ang[0], ry=true.ry + n_ang[1], rz=true.rz + n_ang[2],
                       tx=true.tx + n_tab[0], ty=true.ty + n_tab[1], tz=true.tz + n_tab[2])
    return true, reported


def T_src_from_table(model: CarmModel, state: RigState) -> Pose:
    """Where the table is, seen from the focal spot, for a (true) rig state."""
    T_iso_from_src = model.T_iso_from_src(state.rx, state.ry, state.rz)
    return T_iso_from_src.inverse() @ model.T_iso_from_table(state.tx, state.ty, state.tz)
