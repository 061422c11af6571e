#!/usr/bin/env python3
"""Calibration benchmark: ``calibrate camera`` and ``calibrate dome`` on simulated sessions, against truth.

    python bench/calibrate.py [--budget] [--seeds 3] [--default-seeds 10]

Acquires ``fixtures/plans/calib_camera.yaml`` and ``calib_dome.yaml`` on the simulator, calibrates, and compares
with ``truth/rig.json``: ``focal_rel_err`` (worst of fx, fy), ``pp_err_px``, ``rms_px`` (camera), ``dome_mm``,
``dome_deg`` (T_det_from_cam translation and rotation error); ``camera_s`` and ``dome_s`` the wall time of each
calibration (detection included). ``--budget`` repeats both with every noise knob at zero and then with one noise
source at a time (``--seeds`` runs each), and reports the mean errors per source. ``--default-seeds N`` runs the
default lab N times (the plans' draws and the noise seeded apart) and reports each error's median, 90th percentile
and worst over them (``default_seeds``): the targets hold at the 90th percentile, not at one lucky seed. Prints one
JSON object last.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import yaml

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from typer.testing import CliRunner  # noqa: E402

from xray6d.calibration.cli import app  # noqa: E402
from xray6d.calibration.rotations import rotation_angle_between  # noqa: E402
from xray6d.hardware.sim.knobs import load_knobs  # noqa: E402
from xray6d.acquire.run import acquire_session as acquire  # noqa: E402

FIXTURES = ROOT / "fixtures"

SOURCES = {  # one noise source at a time, on top of all-zero knobs
    "optical_noise": {"optical": {"noise_sigma": 2.0, "blur_sigma_px": 0.6, "vignetting": 0.25}},
    "carm_encoder": {"carm": {"encoder_noise_deg": 0.02, "angle_error_deg": 0.05}},
    "table_encoder": {"table": {"encoder_noise_mm": 0.05, "position_error_mm": 0.1}},
    "cbct_blur_noise": {"cbct": {"blur_sigma_mm": 0.4, "noise_hu": 20.0}},
    "cbct_voxel_0.3": {"cbct": {"voxel_mm": 0.3, "volume_mm": 115.2}},
}


def _plans(folder: Path, knobs: dict | None, seed: int, dome_plan: Path | None = None) -> dict[str, Path]:
    folder.mkdir(parents=True, exist_ok=True)
    lab = yaml.safe_load((FIXTURES / "lab" / "default.yaml").read_text())
    lab["carm"] = str(FIXTURES / "carm" / "generic_ceiling.yaml")
    lab["board"] = str(FIXTURES / "boards" / "charuco_11x9_25mm.yaml")
    if knobs is not None:
        (folder / "knobs.yaml").write_text(yaml.safe_dump(knobs))
        lab["knobs"] = str(folder / "knobs.yaml")
    else:
        lab["knobs"] = str(FIXTURES / "sim" / "default.yaml")
    (folder / "lab.yaml").write_text(yaml.safe_dump(lab))
    out = {}
    for name in ("calib_camera", "calib_dome"):
        src = dome_plan if name == "calib_dome" and dome_plan is not None else FIXTURES / "plans" / f"{name}.yaml"
        plan = yaml.safe_load(src.read_text())
        plan["lab"] = str(folder / "lab.yaml")
        plan["object"] = str((src.resolve().parent / plan["object"]).resolve())
        plan["seed"] = int(plan["seed"]) + 1000 * seed
        (folder / f"{name}.yaml").write_text(yaml.safe_dump(plan))
        out[name] = folder / f"{name}.yaml"
    return out


def run_once(folder: Path, knobs: dict | None, seed: int = 0, dome_plan: Path | None = None) -> dict:
    plans = _plans(folder, knobs, seed, dome_plan)
    cam_s, dome_s = acquire(plans["calib_camera"], folder / "cam"), acquire(plans["calib_dome"], folder / "dome")
    runner = CliRunner()
    t0 = time.perf_counter()
    r = runner.invoke(app, ["camera", str(cam_s), "--out", str(folder / "camera.yaml")])
    t_cam = time.perf_counter() - t0
    if r.exit_code != 0:
        raise RuntimeError(r.output)
    t0 = time.perf_counter()
    r = runner.invoke(app, ["dome", str(dome_s), "--camera", str(folder / "camera.yaml"), "--out",
                            str(folder / "dome.yaml")])
    t_dome = time.perf_counter() - t0
    if r.exit_code != 0:
        raise RuntimeError(r.output)
    truth = json.loads((dome_s / "truth" / "rig.json").read_text())
    cam = yaml.safe_load((folder / "camera.yaml").read_text())
    dome = yaml.safe_load((folder / "dome.yaml").read_text())
    K, Kt = np.array(cam["K"]), np.array(truth["camera"]["K"])
    T, Tt = np.array(dome["T_det_from_cam"]), np.array(truth["T_det_from_cam"])
    return {"camera_s": round(t_cam, 2), "dome_s": round(t_dome, 2),
            "focal_rel_err": float(max(abs(K[0, 0] / Kt[0, 0] - 1), abs(K[1, 1] / Kt[1, 1] - 1))),
            "pp_err_px": float(np.hypot(*(K[:2, 2] - Kt[:2, 2]))), "rms_px": float(cam["rms_px"]),
            "dome_mm": float(np.linalg.norm(T[:3, 3] - Tt[:3, 3])),
            "dome_deg": float(np.degrees(rotation_angle_between(Tt[:3, :3], T[:3, :3]))),
            "dome_residual_mm": float(dome["residual_mm"])}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--budget", action="store_true", help="zero noise, then one noise source at a time")
    ap.add_argument("--seeds", type=int, default=2, help="runs per budget line")
    ap.add_argument("--default-seeds", type=int, default=1, help="runs of the default lab, seeded apart")
    ap.add_argument("--dome-plan", type=Path, default=None,
                    help="a dome plan to acquire instead of the bundled calib_dome.yaml (50 views), e.g. "
                         "fixtures/plans/calib_dome_quick.yaml (18); its object path relative to it")
    args = ap.parse_args()
    cpu = next((ln.split(":", 1)[1].strip() for ln in Path("/proc/cpuinfo").read_text().splitlines()
                if ln.startswith("model name")), "unknown")
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        result = run_once(tmp / "default", None, 0, args.dome_plan)
        result["machine"] = cpu
        print(json.dumps({"default": result}), flush=True)
        if args.default_seeds > 1:
            runs = [result] + [run_once(tmp / f"default-{s}", None, s, args.dome_plan)
                               for s in range(1, args.default_seeds)]
            for s, r in enumerate(runs):
                print(json.dumps({f"default seed {s}": {k: round(r[k], 6) for k in ("focal_rel_err", "pp_err_px",
                                                                                   "dome_mm", "dome_deg")}}),
                      flush=True)
            result["default_seeds"] = {}
            for k in ("focal_rel_err", "pp_err_px", "rms_px", "dome_mm", "dome_deg"):
                v = np.array([r[k] for r in runs])
                result["default_seeds"][k] = {"median": float(np.median(v)), "p90": float(np.percentile(v, 90)),
                                              "max": float(v.max()), "seeds": len(runs)}
            print(json.dumps({"default_seeds": result["default_seeds"]}), flush=True)
        if args.budget:
            zero = load_knobs(FIXTURES / "sim" / "default.yaml").noiseless().model_dump()
            budget = {}
            for name, change in {"zero": {}, **SOURCES}.items():
                knobs = json.loads(json.dumps(zero))
                for group, vals in change.items():
                    knobs[group].update(vals)
                runs = [run_once(tmp / f"{name}-{s}", knobs, s, args.dome_plan) for s in range(args.seeds)]
                budget[name] = {k: float(np.mean([r[k] for r in runs])) for k in
                                ("focal_rel_err", "pp_err_px", "rms_px", "dome_mm", "dome_deg")}
                print(json.dumps({name: budget[name]}), flush=True)
            result["budget"] = budget
    print(json.dumps(result))


if __name__ == "__main__":
    main()
