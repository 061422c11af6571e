"""The rig state every driver speaks: C-arm angles, SID, FOV and table position, with the C-arm model's limits.

Angles in degrees, lengths in mm, speeds in deg/s and mm/s (``fixtures/carm/*.yaml``). The C-arm owns
``rx, ry, rz, sid, fov``; the table owns ``tx, ty, tz``.
"""

from __future__ import annotations

from dataclasses import asdict

# The state type is the C-arm model's (its forward kinematics take it); the drivers speak it from here.
from xray6d.calibration.carm import AXES, CARM_AXES, TABLE_AXES, CarmModel, Range, RigState  # noqa: F401
from xray6d.hardware.errors import OutOfRange


def axis_ranges(model: CarmModel) -> dict[str, Range]:
    """Each axis's range and speed in the C-arm model (FOV has no speed: collimation is treated as instant)."""
    return {"rx": model.axes.rx, "ry": model.axes.ry, "rz": model.axes.rz, "sid": model.sid_mm,
            "fov": model.fov_diagonal_mm, "tx": model.table.tx, "ty": model.table.ty, "tz": model.table.tz}


def check_axes(model: CarmModel, axes: dict[str, float]) -> None:
    """Raise :class:`OutOfRange` naming the axis, the value and the allowed range for the first axis outside it."""
    ranges = axis_ranges(model)
    for axis, v in axes.items():
        r = ranges[axis]
        if not (r.min <= v <= r.max):  # also false for NaN
            raise OutOfRange(axis, v, r.min, r.max, model.name)


def check_in_range(model: CarmModel, state: RigState) -> None:
    """Raise :class:`OutOfRange` if any axis of ``state`` is outside the C-arm model."""
    check_axes(model, asdict(state))


def travel_time_s(model: CarmModel, start: dict[str, float], target: dict[str, float]) -> float:
    """Seconds for the axes in ``target`` to get there from ``start``, all moving at once at the model's speeds.

    Settling is not included (``model.settle_s``). Axes without a speed are taken as instant.
    """
    ranges = axis_ranges(model)
    t = 0.0
    for axis, v in target.items():
        speed = ranges[axis].speed
        if speed:
            t = max(t, abs(v - start[axis]) / speed)
    return t
