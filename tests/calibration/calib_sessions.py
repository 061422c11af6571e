"""Simulated calibration sessions for the calibration tests: the bundled plans at default noise, or every noise
knob at zero (a lab copy that names noiseless knobs)."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import yaml

from xray6d.acquire.backends import open_sim
from xray6d.acquire.plan import load_plan
from xray6d.acquire.run import run_plan
from xray6d.acquire.session import SessionWriter
from xray6d.hardware.sim.knobs import load_knobs

ROOT = Path(__file__).resolve().parents[2]
FIXTURES = ROOT / "fixtures"
# The simulated lab's board as printed (0.2 % large) and measured: what a lab passes to label project --board.
PRINTED = FIXTURES / "boards" / "charuco_11x9_25mm_as_printed.yaml"


def noiseless_plan(name: str, folder: Path) -> Path:
    """A copy of ``fixtures/plans/<name>.yaml`` whose lab names knobs with every noise source at zero."""
    folder.mkdir(parents=True, exist_ok=True)
    knobs = load_knobs(FIXTURES / "sim" / "default.yaml").noiseless()
    (folder / "knobs.yaml").write_text(yaml.safe_dump(knobs.model_dump()))
    lab = yaml.safe_load((FIXTURES / "lab" / "default.yaml").read_text())
    lab["carm"] = str(FIXTURES / "carm" / "generic_ceiling.yaml")
    lab["board"] = str(FIXTURES / "boards" / "charuco_11x9_25mm.yaml")
    lab["knobs"] = str(folder / "knobs.yaml")
    (folder / "lab.yaml").write_text(yaml.safe_dump(lab))
    plan = yaml.safe_load((FIXTURES / "plans" / f"{name}.yaml").read_text())
    plan["lab"] = str(folder / "lab.yaml")
    plan["object"] = str((FIXTURES / "plans" / plan["object"]).resolve())
    (folder / f"{name}.yaml").write_text(yaml.safe_dump(plan))
    return folder / f"{name}.yaml"


def acquire(plan_path: Path, out: Path, limit: int | None = None) -> Path:
    plan = load_plan(plan_path)
    writer = SessionWriter.create(out, plan.resolved(), plan.digest, len(plan.frames))
    backend = open_sim(plan)
    try:
        run_plan(plan, writer, backend, limit=limit)
    finally:
        backend.close()
        writer.close()
    return out


def truth_calibration(session: Path, folder: Path, camera_from: Path | None = None,
                      dome_from: Path | None = None) -> Path:
    """camera.yaml and dome.yaml written from a simulated session's ``truth/rig.json``, or copied from the folders
    ``camera_from`` / ``dome_from`` (to swap one calibration for truth at a time)."""
    rig = json.loads((session / "truth" / "rig.json").read_text())
    folder.mkdir(parents=True, exist_ok=True)
    cam = {"K": rig["camera"]["K"], "dist": rig["camera"]["dist"], "image_size": rig["camera"]["image_size"],
           "rms_px": 0.0}
    (folder / "camera.yaml").write_text(yaml.safe_dump(cam))
    (folder / "dome.yaml").write_text(yaml.safe_dump({"T_det_from_cam": rig["T_det_from_cam"], "residual_mm": 0.0,
                                                       "rms_px": 0.0}))
    if camera_from is not None:
        shutil.copy(camera_from / "camera.yaml", folder / "camera.yaml")
    if dome_from is not None:
        shutil.copy(dome_from / "dome.yaml", folder / "dome.yaml")
    return folder
