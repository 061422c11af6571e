#!/usr/bin/env python3
"""Labeling benchmark: ``label project`` on simulated sessions with calibrations from ``calibrate``, against truth.

    python bench/label.py [--frames 120] [--screw-frames 60] [--budget] [--jobs 2]

Acquires the calibration plans and calibrates (``calibrate camera``, ``calibrate dome``), acquires a cube session
with the ``cube_sides.yaml`` distribution (six sides, rx, ry, rz uniform in +-45 deg, SID, FOV and table over the
plan's ranges; ``--frames`` in all) and a screw session with the ``screw_train.yaml`` distribution, and labels both.
``frames_per_s``: frames labeled per second of ``label project`` wall time (masks, DICOM copies, BOP and report
included). ``truth_error``: the label error against ``truth/`` (DESIGN §8). Labeling is run as a lab would: with
the board's print measured by ``calibrate board`` (the simulated print is 0.2 % large; only the lab's board file
goes in) and the board's shape estimated from the session. ``--budget`` labels the cube session again with
each calibration swapped for truth in turn, with the occluded-corner cut off, with the board file as designed, with
the board taken as flat, and a noise-free session (flat board printed to scale) with exact calibration, so that each
term of the error can be read off. Prints one JSON object last.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import yaml

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from xray6d.labeling.board import Gates  # noqa: E402
from xray6d.labeling.project import label_session  # noqa: E402
from xray6d.acquire.run import acquire_session as acquire  # noqa: E402
from xray6d.hardware.sim.knobs import noiseless_plan  # noqa: E402
from xray6d.labeling.oracle import truth_calibration  # noqa: E402

FIXTURES = ROOT / "fixtures"


def uniform_plan(name: str, folder: Path, frames: int, seed: int, lab: Path | None = None) -> Path:
    """``fixtures/plans/<name>.yaml`` with every stepped axis drawn uniformly over its range and ``frames`` frames
    spread over its placements."""
    plan = yaml.safe_load((FIXTURES / "plans" / f"{name}.yaml").read_text())
    plan["lab"] = str(lab or (FIXTURES / "plans" / plan["lab"]).resolve())
    plan["object"] = str((FIXTURES / "plans" / plan["object"]).resolve())
    for axis, spec in plan["grid"].items():
        if isinstance(spec, dict) and "start" in spec:
            plan["grid"][axis] = {"uniform": [spec["start"], spec["stop"]]}
    plan["grid"]["samples"] = max(1, frames // len(plan["placements"]))
    plan["seed"] = seed
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / f"{name}-bench.yaml"
    path.write_text(yaml.safe_dump(plan))
    return path


def calibrate(folder: Path) -> Path:
    from typer.testing import CliRunner

    from xray6d.calibration.cli import app

    cam_s = acquire(FIXTURES / "plans" / "calib_camera.yaml", folder / "calib_camera")
    dome_s = acquire(FIXTURES / "plans" / "calib_dome.yaml", folder / "calib_dome")
    board_s = acquire(FIXTURES / "plans" / "calib_board.yaml", folder / "calib_board")
    out = folder / "calib"
    for args in (["camera", cam_s, "--out", out / "camera.yaml"],
                 ["dome", dome_s, "--camera", out / "camera.yaml", "--out", out / "dome.yaml"],
                 ["board", board_s, "--camera", out / "camera.yaml", "--out", out / "board.yaml"]):
        r = CliRunner().invoke(app, [str(a) for a in args])
        if r.exit_code != 0:
            raise RuntimeError(r.output)
    return out


def label(session: Path, calib: Path, out: Path, jobs: int, gates: Gates = Gates(), board: Path | None = None,
          board_shape: bool = True) -> dict:
    t0 = time.perf_counter()
    res = label_session(session, calib, out, jobs=jobs, gates=gates, board=board, board_shape=board_shape)
    dt = time.perf_counter() - t0
    rep = json.loads((res.out / "report.json").read_text())
    reasons: dict[str, int] = {}
    for r in rep["rejected"]:
        key = r["reason"].split(" (")[0].split(" to ")[0][:60]
        reasons[key] = reasons.get(key, 0) + 1
    return {"labeled": rep["counts"]["labeled"], "rejected": rep["counts"]["rejected"], "rejected_why": reasons,
            "seconds": round(dt, 2), "frames_per_s": round(len(res.records) / dt, 1),
            "truth_error": {k: round(v, 5) if isinstance(v, float) else v for k, v in rep["truth_error"].items()}}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--frames", type=int, default=120, help="cube frames (over six sides)")
    ap.add_argument("--screw-frames", type=int, default=60)
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--budget", action="store_true", help="swap each calibration for truth in turn, and more")
    ap.add_argument("--keep", help="keep the sessions and datasets in this folder")
    args = ap.parse_args()
    tmp_ctx = tempfile.TemporaryDirectory()
    tmp = Path(args.keep) if args.keep else Path(tmp_ctx.name)
    tmp.mkdir(parents=True, exist_ok=True)
    calib = calibrate(tmp)
    cube = acquire(uniform_plan("cube_sides", tmp / "plans", args.frames, 11), tmp / "cube")
    screw = acquire(uniform_plan("screw_train", tmp / "plans", args.screw_frames, 12), tmp / "screw")
    result = {"machine_cpus": __import__("os").cpu_count(), "jobs": args.jobs}
    result["cube"] = label(cube, calib, tmp / "ds-cube", args.jobs)
    print(json.dumps({"cube": result["cube"]}), flush=True)
    result["screw"] = label(screw, calib, tmp / "ds-screw", args.jobs)
    print(json.dumps({"screw": result["screw"]}), flush=True)
    result["frames_per_s"] = result["cube"]["frames_per_s"]
    result["truth_error"] = result["cube"]["truth_error"]
    if args.budget:
        budget = {}
        cases = {
            "charuco_only (camera, dome and board from truth)": (truth_calibration(cube, tmp / "c-t"), Gates()),
            "camera_calibration (dome and board from truth)": (truth_calibration(cube, tmp / "c-c",
                                                                                 camera_from=calib), Gates()),
            "dome_calibration (camera and board from truth)": (truth_calibration(cube, tmp / "c-d", dome_from=calib),
                                                               Gates()),
            "no_occlusion_cut (truth calibration)": (truth_calibration(cube, tmp / "c-o"),
                                                     Gates(occluder_margin_px=-1e9)),
        }
        for name, (c, g) in cases.items():
            budget[name] = label(cube, c, tmp / f"ds-{len(budget)}", args.jobs, g)["truth_error"]
            print(json.dumps({name: budget[name]}), flush=True)
        c = truth_calibration(cube, tmp / "c-b")
        unmeasured = truth_calibration(cube, tmp / "c-u")
        (unmeasured / "board.yaml").unlink()  # the lab's board file as it is
        for name, (cal, kw) in {
                "board_file_as_designed (print 0.2 % large; truth calibration)": (unmeasured, {}),
                "board_taken_flat (bulge up to 0.5 mm; truth calibration)": (c, {"board_shape": False})}.items():
            budget[name] = label(cube, cal, tmp / f"ds-{len(budget)}", args.jobs, **kw)["truth_error"]
            print(json.dumps({name: budget[name]}), flush=True)
        quiet = acquire(uniform_plan("cube_sides", tmp / "nlp", args.frames, 11,
                                     lab=noiseless_plan("calib_camera", tmp / "nl").parent / "lab.yaml"),
                        tmp / "cube-quiet")
        name = "noise_free_session (truth calibration)"
        budget[name] = label(quiet, truth_calibration(quiet, tmp / "c-q"), tmp / "ds-q", args.jobs)["truth_error"]
        print(json.dumps({name: budget[name]}), flush=True)
        result["budget"] = budget
    print(json.dumps(result))
    tmp_ctx.cleanup()


if __name__ == "__main__":
    main()
