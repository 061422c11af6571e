#!/usr/bin/env python3
"""The summary `make demo` prints at the end: what was acquired, how well the rig was calibrated and the frames
labeled (against the simulator's truth), what the short training reached, and where to look.

    python bench/demo_summary.py demo-output
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import yaml

from xray6d.calibration.rotations import rotation_angle_between


def _frames(session: Path) -> tuple[int, int]:
    lines = [json.loads(ln) for ln in (session / "frames.jsonl").read_text().splitlines() if ln.strip()]
    return sum(r["status"] == "ok" for r in lines), len(lines)


def main(root: str = "demo-output") -> None:
    root = Path(root)
    print("\n==== xray6d demo: the whole chain on the simulated lab ====")
    for name in ("calib-camera", "calib-dome", "calib-board", "cube"):
        if not (root / "sessions" / name).is_dir():
            continue
        ok, n = _frames(root / "sessions" / name)
        extra = " + a CBCT series (ct/)" if (root / "sessions" / name / "ct").is_dir() else ""
        print(f"acquired  {name:13s} {ok}/{n} frames ok{extra}   ({root / 'sessions' / name})")
    truth = json.loads((root / "sessions" / "calib-dome" / "truth" / "rig.json").read_text())
    cam = yaml.safe_load((root / "calib" / "camera.yaml").read_text())
    dome = yaml.safe_load((root / "calib" / "dome.yaml").read_text())
    K, Kt = np.array(cam["K"]), np.array(truth["camera"]["K"])
    T, Tt = np.array(dome["T_det_from_cam"]), np.array(truth["T_det_from_cam"])
    print(f"calibrate camera: focal {100 * abs(K[0, 0] / Kt[0, 0] - 1):.4f} % off truth, principal point "
          f"{np.hypot(*(K[:2, 2] - Kt[:2, 2])):.3f} px, RMS {cam['rms_px']:.4f} px  ({root / 'calib' / 'camera.yaml'})")
    print(f"calibrate dome:   T_det_from_cam {np.linalg.norm(T[:3, 3] - Tt[:3, 3]):.3f} mm and "
          f"{np.degrees(rotation_angle_between(Tt[:3, :3], T[:3, :3])):.4f} deg off truth  "
          f"({root / 'calib' / 'dome.yaml'})")
    if (root / "calib" / "board.yaml").is_file():
        board = yaml.safe_load((root / "calib" / "board.yaml").read_text())
        sx, sy = truth.get("board_print_scale", [1.0, 1.0])
        print(f"calibrate board:  print scale {board['scale_x']:.5f} x {board['scale_y']:.5f}, "
              f"{100 * abs(board['scale_x'] - sx):.4f} % and {100 * abs(board['scale_y'] - sy):.4f} % off truth  "
              f"({root / 'calib' / 'board.yaml'})")
    rep = json.loads((root / "data" / "report.json").read_text())
    c, t = rep["counts"], rep["truth_error"]
    print(f"label project:    {c['labeled']} frames labeled, {c['rejected']} left out (see report.json); against "
          f"truth ADD median {t['add_mm_median']:.3f} mm, max {t['add_mm_max']:.3f} mm, keypoints median "
          f"{t['kp_px_median']:.2f} px  ({root / 'data'})")
    print(f"                  QA page: {root / 'data' / 'report.html'}; YOLOv5-6D: "
          f"{root / 'data' / 'yolov5_6d.yaml'}; BOP: {root / 'data' / 'bop'}")
    summary = json.loads((root / "model" / "eval" / "metrics.json").read_text())["summary"]
    for name, m in summary.items():
        # eval-pose's summary holds percentages already.
        print(f"eval-pose (val):  {name}: {m['frames']} frames, {m['detected']} detected, {m['metric']} 0.1d "
              f"{m['add_0.1d']:.1f} %, 1 mm {m['add_1mm']:.1f} %, 2D 5 px {m['proj_5px']:.1f} %, mean ADD "
              f"{m['add_mm_mean']:.1f} mm")
    print(f"                  QA page: {root / 'model' / 'eval' / 'report.html'}; predictions and overlays: "
          f"{root / 'model' / 'predict'} (the same frames detected as eval-pose's)")
    print("A few epochs on 48 frames only show the pipeline; bench/RESULTS.md says what training reaches.")


if __name__ == "__main__":
    main(*sys.argv[1:])
