"""What the calibration and labeling tests share: the fixtures folder. Sessions come from :func:`xray6d.acquire.run.acquire_session`, noiseless labs from
:func:`xray6d.hardware.sim.knobs.noiseless_plan`, truth calibrations from
:func:`xray6d.labeling.oracle.truth_calibration` (camera, dome and the board's print, from the simulator's
truth)."""

from __future__ import annotations

from pathlib import Path

from xray6d.acquire.run import acquire_session as acquire
from xray6d.hardware.sim.knobs import noiseless_plan
from xray6d.labeling.oracle import truth_calibration

__all__ = ["FIXTURES", "acquire", "noiseless_plan", "truth_calibration"]

ROOT = Path(__file__).resolve().parents[2]
FIXTURES = ROOT / "fixtures"
