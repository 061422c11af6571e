"""Simulated C-arm and table: commanded state in, true and reported state out (the poses are the C-arm model's).

The true state differs from the commanded one by the positioning error knobs, and the reported (encoder) state from
the true one by the encoder noise knobs. Only the true state decides what is rendered; the reported one goes to the
DICOM header, as on a real system.
"""

from __future__ import annotations

import numpy as np

from xray6d.calibration.carm import CarmModel
from xray6d.hardware.sim.knobs import SimKnobs
from xray6d.hardware.state import RigState, axis_ranges, check_in_range


def source_offset_mm(model: CarmModel, knobs: SimKnobs, state: RigState) -> np.ndarray:
    """(3,) mm: where the focal spot really is against where the C-arm model puts it, in the detector's axes (x along
    columns, y along rows, z along the central ray towards the detector), at a true state. Gravity's pull across the
    arm changes as it turns: ``flex_mm * (g - g_rest)`` with ``g`` gravity's unit vector in the detector's axes, plus
    ``flex_harmonic_mm * (sin 2ry, sin 2rx, 0)``. Zero at rest, smooth in the angles, blind to rz (a turn about the
    vertical does not change how gravity pulls); what published C-arm calibrations see is this size, a few mm."""
    c = knobs.carm
    if not any(c.flex_mm) and c.flex_harmonic_mm == 0:
        return np.zeros(3)
    R = model.R_iso_from_src(state.rx, state.ry, state.rz)
    g = R.T @ np.array([0.0, 0.0, -1.0])
    rx, ry = np.radians([state.rx, state.ry])
    return (np.asarray(c.flex_mm, float) * (g - np.array([0.0, 0.0, -1.0]))
            + c.flex_harmonic_mm * np.array([np.sin(2 * ry), np.sin(2 * rx), 0.0]))


def positioning_error(knobs: SimKnobs, axes: tuple[str, ...], rng: np.random.Generator) -> np.ndarray:
    """(len(axes),) where a move to a target ends up off it: angles by ``carm.angle_error_deg``, the table by
    ``table.position_error_mm``; SID and FOV exactly (one draw per axis, zero-scaled for those)."""
    sig = {"rx": knobs.carm.angle_error_deg, "ry": knobs.carm.angle_error_deg, "rz": knobs.carm.angle_error_deg,
           "sid": 0.0, "fov": 0.0, "tx": knobs.table.position_error_mm, "ty": knobs.table.position_error_mm,
           "tz": knobs.table.position_error_mm}
    return rng.normal(0.0, 1.0, len(axes)) * np.array([sig[a] for a in axes])


def encoder_noise(knobs: SimKnobs, axes: tuple[str, ...], rng: np.random.Generator) -> np.ndarray:
    """(len(axes),) what the encoders add to the true position; SID and FOV are read exactly, without a draw."""
    sig = {"rx": knobs.carm.encoder_noise_deg, "ry": knobs.carm.encoder_noise_deg, "rz": knobs.carm.encoder_noise_deg,
           "tx": knobs.table.encoder_noise_mm, "ty": knobs.table.encoder_noise_mm, "tz": knobs.table.encoder_noise_mm}
    noisy = [a for a in axes if a in sig]
    draws = dict(zip(noisy, rng.normal(0.0, 1.0, len(noisy)) * np.array([sig[a] for a in noisy])))
    return np.array([draws.get(a, 0.0) for a in axes])


def clip_to_limits(model: CarmModel, axes: tuple[str, ...], values) -> np.ndarray:
    """The positioning error may not carry an axis past its mechanical limit."""
    ranges = axis_ranges(model)
    return np.array([np.clip(v, ranges[a].min, ranges[a].max) for a, v in zip(axes, values)], dtype=float)


def realise(model: CarmModel, knobs: SimKnobs, commanded: RigState,
            rng: np.random.Generator) -> tuple[RigState, RigState]:
    """(true, reported) states after moving to ``commanded``: what :class:`xray6d.hardware.sim.device.SimRig` does over a
    move and a read-back, in one step. SID and FOV are exact, as the modality reports them."""
    check_in_range(model, commanded)
    angles, table = ("rx", "ry", "rz"), ("tx", "ty", "tz")
    c = commanded.to_dict()
    true = {**c}
    for axes in (angles, table):
        moved = np.array([c[a] for a in axes]) + positioning_error(knobs, axes, rng)
        true.update(zip(axes, map(float, clip_to_limits(model, axes, moved))))
    reported = {**true}
    for axes in (angles, table):
        reported.update(zip(axes, map(float, np.array([true[a] for a in axes]) + encoder_noise(knobs, axes, rng))))
    return RigState(**true), RigState(**reported)
