"""Simulated calibration sessions for the calibration tests: the bundled plans at default noise, or every noise
knob at zero (a lab copy that names noiseless knobs)."""

from __future__ import annotations

from pathlib import Path

import yaml

from acquire.backends import open_sim
from acquire.plan import load_plan
from acquire.run import run_plan
from acquire.session import SessionWriter
from hardware.sim.knobs import load_knobs

ROOT = Path(__file__).resolve().parents[2]
FIXTURES = ROOT / "fixtures"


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
