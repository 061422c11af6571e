"""The summary `make demo` prints reports eval-pose's percentages as they are."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import yaml

ROOT = Path(__file__).resolve().parents[1]


def test_demo_summary_prints_eval_percentages_unscaled(tmp_path):
    for name in ("calib-camera", "calib-dome", "cube"):
        s = tmp_path / "sessions" / name
        s.mkdir(parents=True)
        (s / "frames.jsonl").write_text(json.dumps({"status": "ok"}) + "\n" + json.dumps({"status": "failed"}) + "\n")
    K = [[1000.0, 0, 640], [0, 1000.0, 512], [0, 0, 1]]
    (tmp_path / "sessions" / "calib-dome" / "truth").mkdir()
    (tmp_path / "sessions" / "calib-dome" / "truth" / "rig.json").write_text(
        json.dumps({"camera": {"K": K}, "T_det_from_cam": np.eye(4).tolist()}))
    (tmp_path / "calib").mkdir()
    (tmp_path / "calib" / "camera.yaml").write_text(yaml.safe_dump({"K": K, "rms_px": 0.01}))
    (tmp_path / "calib" / "dome.yaml").write_text(yaml.safe_dump({"T_det_from_cam": np.eye(4).tolist()}))
    (tmp_path / "data").mkdir()
    (tmp_path / "data" / "report.json").write_text(json.dumps(
        {"counts": {"labeled": 42, "rejected": 6},
         "truth_error": {"add_mm_median": 0.02, "add_mm_max": 0.05, "kp_px_median": 0.1}}))
    (tmp_path / "model" / "eval").mkdir(parents=True)
    (tmp_path / "model" / "eval" / "metrics.json").write_text(json.dumps({"summary": {"cube": {
        "frames": 13, "detected": 4, "metric": "ADD", "add_0.1d": 23.077, "add_1mm": 15.385, "proj_5px": 30.769,
        "add_mm_mean": 188.4}}}))
    out = subprocess.run([sys.executable, str(ROOT / "bench" / "demo_summary.py"), str(tmp_path)], cwd=ROOT,
                         capture_output=True, text=True, check=True).stdout
    assert "acquired  cube          1/2 frames ok" in out
    assert "13 frames, 4 detected, ADD 0.1d 23.1 %, 1 mm 15.4 %, 2D 5 px 30.8 %, mean ADD 188.4 mm" in out
