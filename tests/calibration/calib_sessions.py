"""What the calibration and labeling tests share: the fixtures folder and the board as the simulated lab printed
it. Sessions come from :func:`xray6d.acquire.run.acquire_session`, noiseless labs from
:func:`xray6d.hardware.sim.knobs.noiseless_plan`, truth calibrations from
:func:`xray6d.labeling.oracle.truth_calibration`."""

from __future__ import annotations

from pathlib import Path

from xray6d.acquire.run import acquire_session as acquire
from xray6d.hardware.sim.knobs import noiseless_plan
from xray6d.labeling.oracle import truth_calibration

__all__ = ["FIXTURES", "PRINTED", "acquire", "noiseless_plan", "truth_calibration"]

ROOT = Path(__file__).resolve().parents[2]
FIXTURES = ROOT / "fixtures"
# The simulated lab's board as printed (0.2 % large) and measured: what a lab passes to label project --board.
PRINTED = FIXTURES / "boards" / "charuco_11x9_25mm_as_printed.yaml"
