#!/usr/bin/env python3
"""The board's print scale from ``calibrate board``, against the simulator's truth, over labs unlike each other.

    .venv/bin/python bench/board.py --seeds 10      # about 5 minutes on 2 cores

Per seed: a lab whose print is stretched by a random amount along each axis (0.996-1.005, drawn apart), bulging by
0.2-1.0 mm with its own shape, with the default noise; ``acquire run --plan calib_board.yaml``, then ``calibrate
board`` with the camera from ``calibrate camera`` of the default lab (so the camera's own error is in). Prints per
seed the error of each scale, in %, and its predicted 1-sigma, then one JSON object: the median, the 90th
percentile and the worst error over seeds and axes, and the share of errors within 2 sigma.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
from pathlib import Path

import numpy as np
import yaml

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from xray6d.acquire.run import acquire_session as acquire  # noqa: E402
from xray6d.hardware.sim.knobs import load_knobs, plan_with_knobs  # noqa: E402


def _calibrate(*args) -> None:
    from typer.testing import CliRunner

    from xray6d.calibration.cli import app

    r = CliRunner().invoke(app, [str(a) for a in args])
    if r.exit_code != 0:
        raise RuntimeError(r.output)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seeds", type=int, default=10)
    a = ap.parse_args()
    cpu = next((ln.split(":", 1)[1].strip() for ln in Path("/proc/cpuinfo").read_text().splitlines()
                if ln.startswith("model name")), "unknown")
    base = load_knobs(ROOT / "fixtures" / "sim" / "default.yaml")
    errors, within = [], []
    with tempfile.TemporaryDirectory() as d:
        work = Path(d)
        cam_s = acquire(ROOT / "fixtures" / "plans" / "calib_camera.yaml", work / "calib-camera")
        _calibrate("camera", cam_s, "--out", work / "camera.yaml")
        for seed in range(a.seeds):
            rng = np.random.default_rng(100 + seed)
            sx, sy = rng.uniform(0.996, 1.005, 2)
            board = base.board.model_copy(update={"print_scale": float(sx), "print_scale_y": float(sy),
                                                  "flatness_mm": float(rng.uniform(0.2, 1.0)),
                                                  "flatness_seed": seed})
            plan = plan_with_knobs("calib_board", work / f"lab{seed}", base.model_copy(update={"board": board}))
            s = acquire(plan, work / f"board{seed}")
            out = work / f"board{seed}.yaml"
            _calibrate("board", s, "--camera", work / "camera.yaml", "--out", out)
            b = yaml.safe_load(out.read_text())
            e = [100 * (b["scale_x"] - sx), 100 * (b["scale_y"] - sy)]
            std = [100 * v for v in b["measured"]["std"]]
            errors += [abs(v) for v in e]
            within += [abs(v) <= 2 * s_ for v, s_ in zip(e, std)]
            print(f"seed {seed}: print {sx:.5f} x {sy:.5f}, error {e[0]:+.4f} % +- {std[0]:.4f}, "
                  f"{e[1]:+.4f} % +- {std[1]:.4f}", flush=True)
    err = np.array(errors)
    print(json.dumps({"machine": cpu, "cores": os.cpu_count(), "seeds": a.seeds,
                      "scale_error_pct_median": round(float(np.median(err)), 5),
                      "scale_error_pct_p90": round(float(np.percentile(err, 90)), 5),
                      "scale_error_pct_max": round(float(err.max()), 5),
                      "within_2_sigma": round(float(np.mean(within)), 3)}))


if __name__ == "__main__":
    main()
