#!/usr/bin/env python3
"""Camera calibration over the whole image: how far the calibrated model is from the true lens, pixel by pixel.

    .venv/bin/python bench/camera_cover.py --seeds 2            # about 5 minutes a seed on 2 cores

Per lab, plan and seed: the plate session is acquired on the simulator, ``calibrate camera`` measures it, and the
calibrated model is compared with the lab's true camera at every 8th pixel of the image: each true pixel's ray is
projected through the calibrated model, and the displacement is the distance to the pixel it came from (px, no
re-fit of any pose: the camera frame is the calibration's own). Reported: its maximum and 99th percentile over the
image, the share of the image displaced more than 0.5 px, the maximum inside the four corner regions (each 10 % of
the width by 10 % of the height), and what ``calibrate camera`` itself wrote in ``camera.yaml``'s ``coverage``
(the share of the image with points, the corners without, the predicted 1-sigma displacement).

Labs: ``default`` (the bundled 1280x1024 camera), ``wide`` (a 1920x1080 camera, 88 deg across, k1 = -0.3, on the
same mounting) and ``fisheye`` (1280x1024 through a 105 deg fisheye). Plans: ``hand``
(``bench/plans/calib_camera_hand.yaml``, the hand-laid plan that was bundled before, with only the lab changed, as a
lab would adapt it) and ``generated`` (``acquire camera-plan`` for that lab; the bundled
``fixtures/plans/calib_camera.yaml`` is that command's plan for the default lab file). The generated plan is made
from a nominal lab file, not the simulator's truth: focal length 2 % off, distortion 20 % off, mounting 1 deg off, as
a datasheet and a drawing give them (:func:`nominal_lab`). Models: ``calibrate camera --model``. Prints one line per
run and one JSON object last, with the median and worst over seeds.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np
import yaml

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from xray6d.acquire.run import acquire_session as acquire  # noqa: E402
from xray6d.calibration.camera import CameraModel  # noqa: E402
from xray6d.calibration.lab import load_lab  # noqa: E402
from xray6d.calibration.results import load_camera  # noqa: E402

FIXTURES = ROOT / "fixtures"
BIN = Path(sys.executable).parent

#: 1920x1080 with an 88 deg horizontal field and strong barrel distortion.
WIDE_CAMERA = {"K": [[1000.0, 0.0, 962.5], [0.0, 1000.0, 538.1], [0.0, 0.0, 1.0]],
               "dist": [-0.3, 0.12, 0.0005, -0.0004, -0.02], "image_size": [1920, 1080]}
#: 1280x1024 through a fisheye (cv2.fisheye's model), 105 deg across.
FISHEYE_CAMERA = {"K": [[700.0, 0.0, 641.3], [0.0, 700.0, 509.2], [0.0, 0.0, 1.0]],
                  "dist": [0.03, -0.012, 0.002, -0.0004], "image_size": [1280, 1024], "lens": "fisheye"}


def make_lab(folder: Path, name: str) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    lab = yaml.safe_load((FIXTURES / "lab" / "default.yaml").read_text())
    for key, sub in (("carm", "carm"), ("board", "boards"), ("knobs", "sim")):
        lab[key] = str((FIXTURES / "lab" / lab[key]).resolve())
    if name == "wide":
        lab["camera"] = WIDE_CAMERA
    if name == "fisheye":
        lab["camera"] = FISHEYE_CAMERA
    path = folder / f"{name}.yaml"
    path.write_text(yaml.safe_dump(lab))
    return path


def hand_plan(folder: Path, lab: Path, seed: int) -> Path:
    plan = yaml.safe_load((ROOT / "bench" / "plans" / "calib_camera_hand.yaml").read_text())
    plan["lab"] = str(lab)
    plan["object"] = str((FIXTURES / "plans" / plan["object"]).resolve())
    plan["seed"] = int(plan.get("seed", 0)) + 1000 * seed
    path = folder / "calib_camera.yaml"
    path.write_text(yaml.safe_dump(plan))
    return path


def nominal_lab(lab: Path, folder: Path) -> Path:
    """The lab file a lab has before calibrating, beside the simulator's truth ``lab``: its camera's focal length 2 %
    off and its distortion 20 % off (a datasheet's), its mounting 1 deg off (a drawing's). Plans are made from it;
    sessions are acquired in the true lab."""
    d = yaml.safe_load(lab.read_text())
    K = np.array(d["camera"]["K"], float)
    K[:2, :2] *= 1.02
    d["camera"] = {**d["camera"], "K": K.tolist(), "dist": [0.8 * v for v in d["camera"]["dist"]]}
    rot = list(d["T_det_from_cam"]["rotation_deg"])
    d["T_det_from_cam"] = {**d["T_det_from_cam"], "rotation_deg": [rot[0] + 1.0, *rot[1:]]}
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / f"nominal_{lab.name}"
    path.write_text(yaml.safe_dump(d))
    return path


def generated_plan(folder: Path, lab: Path, seed: int) -> Path:
    """``acquire camera-plan`` made from the lab's nominal file (:func:`nominal_lab`), run in the true ``lab``."""
    path = folder / "calib_camera_generated.yaml"
    subprocess.run([str(BIN / "acquire"), "camera-plan", "--lab", str(nominal_lab(lab, folder)), "--out", str(path),
                    "--seed", str(11 + 1000 * seed)], check=True, capture_output=True, text=True)
    plan = yaml.safe_load(path.read_text())
    plan["lab"] = str(lab)
    path.write_text(yaml.safe_dump(plan, sort_keys=False))
    return path


def displacement(cal: CameraModel, truth: CameraModel, step: int = 8) -> np.ndarray:
    """(H/step, W/step) px: where the calibrated model puts each true pixel's ray, less that pixel."""
    w, h = truth.image_size
    u, v = np.meshgrid(np.arange(0, w, step, dtype=np.float64), np.arange(0, h, step, dtype=np.float64))
    uv = np.stack([u.ravel(), v.ravel()], 1)
    xy = truth.undistort_points(uv)
    back = cal.project(np.c_[xy, np.ones(len(xy))])
    return np.linalg.norm(back - uv, axis=1).reshape(u.shape)


def corner_max(d: np.ndarray) -> float:
    h, w = d.shape
    ch, cw = max(1, h // 10), max(1, w // 10)
    return float(max(d[:ch, :cw].max(), d[:ch, -cw:].max(), d[-ch:, :cw].max(), d[-ch:, -cw:].max()))


def run(work: Path, lab_name: str, plan_kind: str, model: str, seed: int) -> dict:
    lab = make_lab(work / "lab", lab_name)
    truth = load_lab(lab).camera
    plan = (hand_plan if plan_kind == "hand" else generated_plan)(work, lab, seed)
    session = work / f"s-{lab_name}-{plan_kind}-{seed}"
    if not session.exists():
        acquire(plan, session)
    out = work / f"cam-{lab_name}-{plan_kind}-{model}-{seed}.yaml"
    r = subprocess.run([str(BIN / "calibrate"), "camera", str(session), "--out", str(out), "--model", model],
                       capture_output=True, text=True)
    if r.returncode != 0:
        return {"lab": lab_name, "plan": plan_kind, "model": model, "seed": seed,
                "error": (r.stdout + r.stderr).strip().splitlines()[-1]}
    cal = load_camera(out)
    d = displacement(cal, truth)
    cov = yaml.safe_load(out.read_text()).get("coverage", {})
    return {"lab": lab_name, "plan": plan_kind, "model": model, "seed": seed, "views": len(
        yaml.safe_load(out.read_text())["views_used"]), "max_px": float(d.max()),
            "p99_px": float(np.percentile(d, 99)), "over_0.5": float((d > 0.5).mean()), "corner_max_px": corner_max(d),
            "coverage": cov.get("image"), "corners_uncovered": cov.get("corners_uncovered"),
            "predicted_max_px": cov.get("sigma_px", {}).get("max")}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seeds", type=int, default=2)
    ap.add_argument("--labs", default="default,wide,fisheye")
    ap.add_argument("--plans", default="hand,generated")
    ap.add_argument("--models", default="standard,rational,fisheye")
    a = ap.parse_args()
    cpu = next((ln.split(":", 1)[1].strip() for ln in Path("/proc/cpuinfo").read_text().splitlines()
                if ln.startswith("model name")), "?")
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for lab in a.labs.split(","):
            for plan in a.plans.split(","):
                for seed in range(a.seeds):
                    work = Path(tmp) / f"{lab}-{plan}-{seed}"
                    for model in a.models.split(","):
                        row = run(work, lab, plan, model, seed)
                        rows.append(row)
                        print(json.dumps(row), flush=True)
    summary = {}
    for row in rows:
        if "error" in row:
            continue
        key = f"{row['lab']}/{row['plan']}/{row['model']}"
        summary.setdefault(key, []).append(row)
    out = {"cpu": cpu, "seeds": a.seeds, "runs": {}}
    for key, rs in summary.items():
        out["runs"][key] = {k: {"median": float(np.median([r[k] for r in rs])),
                                "worst": float(np.max([r[k] for r in rs]))}
                            for k in ("max_px", "p99_px", "over_0.5", "corner_max_px")}
        out["runs"][key]["coverage_median"] = float(np.median([r["coverage"] or 0 for r in rs]))
    out["refused"] = [f"{r['lab']}/{r['plan']}/{r['model']}/seed {r['seed']}: {r['error']}"
                      for r in rows if "error" in r]
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
