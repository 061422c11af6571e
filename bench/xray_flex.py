#!/usr/bin/env python3
"""Labels on a C-arm that flexes, with and without ``calibrate xray`` (issue 31 §5).

    .venv/bin/python bench/xray_flex.py --seeds 2 --frames 60     # about 6 minutes per lab and seed on 2 cores

Per lab and seed, everything as a lab does it: the bundled calibration plans (camera, dome, board and the X-ray's
``calib_xray``) are acquired in the lab with their draws seeded apart, ``calibrate camera``, ``dome``, ``board`` and
``xray`` measure it, and a ``cube_sides`` session (``--frames``, every axis uniform over its range) is labeled twice
with those calibrations: with the header's geometry (no ``xray.yaml``) and with ``xray.yaml``. Each is judged
against ``truth/``: ADD (mm) and the keypoints (px, each label's keypoints through its own K against the true ones
through the true K), and, with ``xray.yaml``, the share of frames whose true error lies within the label's 1 and 2
sigma per pose component. ``calibrate xray``'s own measurement is judged too: its lateral source offset per view
against the simulator's (mm).

Labs: ``realistic`` (the bundled fixtures/lab/realistic.yaml: a fixed, non-square pitch panel on a C-arm whose
focal spot sags up to ~2.5 mm against the detector) and ``default`` (the bundled lab, a rigid C-arm: xray.yaml must
not make it worse). Prints one line per lab and seed and one JSON object last.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import tempfile
from pathlib import Path

import numpy as np
import yaml

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from label import uniform_plan  # noqa: E402  (bench/label.py)
from label_sigma import _calibrate  # noqa: E402  (bench/label_sigma.py)

from xray6d.acquire.run import acquire_session as acquire  # noqa: E402
from xray6d.labeling.project import label_session  # noqa: E402
from xray6d.labeling.uncertainty import COMPONENTS  # noqa: E402

FIXTURES = ROOT / "fixtures"
PLANS = ("calib_camera", "calib_dome", "calib_board", "calib_xray")


def _plan(name: str, folder: Path, lab: Path, seed: int) -> Path:
    plan = yaml.safe_load((FIXTURES / "plans" / f"{name}.yaml").read_text())
    plan["lab"] = str(lab)
    plan["object"] = str((FIXTURES / "plans" / plan["object"]).resolve())
    plan["seed"] = int(plan.get("seed", 0)) + 1000 * seed
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / f"{name}.yaml"
    path.write_text(yaml.safe_dump(plan))
    return path


def offset_errors(session: Path, xray_yaml: Path) -> np.ndarray:
    """(V,) mm: each measured view's lateral source offset against the one the simulator's truth K implies."""
    from xray6d.calibration.dicomfile import read_xray_frame

    data = yaml.safe_load(xray_yaml.read_text())
    recs = {json.loads(line)["frame"]: json.loads(line) for line in (session / "frames.jsonl").read_text().splitlines()}
    out = []
    for v in data["views"]:
        header = read_xray_frame(session / recs[v["view"]]["files"]["xray"]).xray
        Kt = np.array(json.loads((session / "truth" / f"{v['view']}.json").read_text())["K_xray"])
        ps_row, ps_col = header.pixel_spacing_mm
        true = np.array([(Kt[0, 2] - header.K[0, 2]) * ps_col, (Kt[1, 2] - header.K[1, 2]) * ps_row])
        out.append(float(np.linalg.norm(np.array(v["offset_mm"][:2]) - true)))
    return np.array(out)


def _judge(out: Path) -> dict:
    rep = json.loads((out / "report.json").read_text())
    t = rep["truth_error"]
    frames = [f for f in rep["frames"] if "truth" in f]
    res = {"labeled": rep["counts"]["labeled"], "rejected": rep["counts"]["rejected"],
           "add_mm_median": t["add_mm_median"], "add_mm_p99": t["add_mm_p99"], "kp_px_median": t["kp_px_median"],
           "kp_px_p99": float(np.percentile([f["truth"]["kp_px"] for f in frames], 99))}
    reasons: dict[str, int] = {}
    for r in rep["rejected"]:
        key = r["reason"].split(" (")[0][:60]
        reasons[key] = reasons.get(key, 0) + 1
    res["rejected_why"] = reasons
    z = np.array([f["truth"]["z"] for f in frames if "z" in f["truth"]])
    if len(z):
        # each component's error (deg, mm): its z-score times its 1-sigma
        err = np.abs(z) * np.array([f["sigma"]["r_deg"] + f["sigma"]["t_mm"] for f in frames if "z" in f["truth"]])
        res["error_median"] = dict(zip(COMPONENTS, np.round(np.median(err, 0), 4).tolist()))
        res["within_1_sigma"] = dict(zip(COMPONENTS, np.round(np.mean(np.abs(z) <= 1, 0), 3).tolist()))
        res["within_2_sigma"] = dict(zip(COMPONENTS, np.round(np.mean(np.abs(z) <= 2, 0), 3).tolist()))
        by = [f["sigma"]["by_source"].get("xray") for f in rep["frames"] if "sigma" in f]
        if any(b is not None for b in by):
            res["sigma_xray_add_mm_median"] = float(np.median([b for b in by if b is not None]))
    return res


def run_seed(work: Path, lab_name: str, seed: int, frames: int, jobs: int) -> dict:
    lab = FIXTURES / "lab" / f"{lab_name}.yaml"
    sessions = {n: acquire(_plan(n, work / "plans", lab, seed), work / n) for n in PLANS}
    calib = work / "calib"
    _calibrate("camera", sessions["calib_camera"], "--out", calib / "camera.yaml")
    _calibrate("dome", sessions["calib_dome"], "--camera", calib / "camera.yaml", "--out", calib / "dome.yaml")
    _calibrate("board", sessions["calib_board"], "--camera", calib / "camera.yaml", "--out", calib / "board.yaml")
    _calibrate("xray", sessions["calib_xray"], "--out", work / "xray.yaml")
    cube = acquire(uniform_plan("cube_sides", work / "plans", frames, 11 + 1000 * seed, lab=lab), work / "cube")
    header = _judge(label_session(cube, calib, work / "ds-header", jobs=jobs).out)
    shutil.copy(work / "xray.yaml", calib / "xray.yaml")
    measured = _judge(label_session(cube, calib, work / "ds-xray", jobs=jobs).out)
    err = offset_errors(sessions["calib_xray"], work / "xray.yaml")
    data = yaml.safe_load((work / "xray.yaml").read_text())
    return {"header": header, "xray_yaml": measured,
            "offset_error_mm": {"median": float(np.median(err)), "p90": float(np.percentile(err, 90)),
                                "max": float(err.max()), "views": len(err)},
            "offset_mm_max": data["summary"]["offset_mm_max"]}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--labs", default="realistic,default", help="comma-separated: realistic, default")
    ap.add_argument("--seeds", type=int, default=2)
    ap.add_argument("--frames", type=int, default=60, help="cube_sides frames per seed")
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--keep", type=Path, default=None, help="keep the work folders here")
    args = ap.parse_args()
    results: dict[str, list] = {}
    for lab in args.labs.split(","):
        for seed in range(args.seeds):
            with tempfile.TemporaryDirectory() as tmp:
                work = (args.keep / f"{lab}-{seed}") if args.keep else Path(tmp)
                r = run_seed(work, lab, seed, args.frames, args.jobs)
            results.setdefault(lab, []).append(r)
            h, m, o = r["header"], r["xray_yaml"], r["offset_error_mm"]
            print(f"{lab} seed {seed}: header ADD {h['add_mm_median']:.3f}/{h['add_mm_p99']:.3f} mm, kp "
                  f"{h['kp_px_median']:.2f}/{h['kp_px_p99']:.2f} px | xray.yaml ADD {m['add_mm_median']:.3f}/"
                  f"{m['add_mm_p99']:.3f} mm, kp {m['kp_px_median']:.2f}/{m['kp_px_p99']:.2f} px "
                  f"({m['labeled']} labeled, {m['rejected']} left out) | offset up to {r['offset_mm_max']:.2f} mm, "
                  f"measured to {o['median']:.3f} median, {o['p90']:.3f} p90 mm", flush=True)
    print(json.dumps(results, indent=1))


if __name__ == "__main__":
    main()
