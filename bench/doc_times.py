#!/usr/bin/env python3
"""How long the documented commands take, at the sizes the pages give: what README.md and docs/quickstart.md quote.

    .venv/bin/python bench/doc_times.py            # make demo's chain, step by step (about 2 minutes)
    .venv/bin/python bench/doc_times.py --sides    # also the first 300 frames of cube_sides (6000 projected)

Runs each command as a user types it (the installed console scripts, in a scratch folder), times it, and prints one
line per command and one JSON object on its last line, with the machine's CPU. ``demo_chain_s`` is the sum of the
chain `make demo` runs after the install (calibrations, acquisition, labeling, both trainings, eval, predict);
the README and the quickstart quote it. The pages' figures come from here, with the CPU named; a figure measured
on another machine is not compared with these.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent

# The chain of `make demo` (Makefile), in its order, with its options.
CHAIN = [
    ("acquire calib_camera", ["acquire", "run", "--plan", "calib_camera.yaml", "--out", "sessions/calib-camera"]),
    ("calibrate camera", ["calibrate", "camera", "sessions/calib-camera", "--out", "calib/camera.yaml"]),
    ("acquire calib_dome", ["acquire", "run", "--plan", "calib_dome.yaml", "--out", "sessions/calib-dome"]),
    ("calibrate dome", ["calibrate", "dome", "sessions/calib-dome", "--camera", "calib/camera.yaml", "--out",
                        "calib/dome.yaml"]),
    ("acquire calib_board", ["acquire", "run", "--plan", "calib_board.yaml", "--out", "sessions/calib-board"]),
    ("calibrate board", ["calibrate", "board", "sessions/calib-board", "--camera", "calib/camera.yaml", "--out",
                         "calib/board.yaml"]),
    ("acquire demo_cube", ["acquire", "run", "--plan", "demo_cube.yaml", "--out", "sessions/cube"]),
    ("label project", ["label", "project", "sessions/cube", "--calib", "calib", "--out", "data"]),
    ("train-pose whole frame", ["train-pose", "--data", "data", "--cfg", "n", "--img", "256", "--epochs", "3",
                                "--batch", "8", "--workers", "0", "--project", "runs", "--name", "demo"]),
    ("train-pose point stage", ["train-pose", "--data", "data", "--points", "256", "--first", "runs/demo/best.pt",
                                "--epochs", "3", "--batch", "8", "--workers", "0", "--project", "runs", "--name",
                                "demo-points"]),
    ("eval-pose", ["eval-pose", "--weights", "runs/demo-points/best.pt", "--data", "data", "--split", "val", "--out",
                   "eval"]),
    ("predict-pose", ["predict-pose", "data/dicom", "--weights", "runs/demo-points/best.pt", "--out", "predict"]),
]


def cpu_name() -> str:
    for line in Path("/proc/cpuinfo").read_text().splitlines():
        if line.startswith("model name"):
            return line.split(":", 1)[1].strip()
    return "unknown"


def timed(argv: list[str], cwd: Path) -> float:
    t0 = time.monotonic()
    r = subprocess.run([str(BIN / argv[0]), *argv[1:]], cwd=cwd, capture_output=True, text=True)
    if r.returncode != 0:
        sys.exit(f"{' '.join(argv)} failed ({r.returncode}):\n{r.stdout}\n{r.stderr}")
    return time.monotonic() - t0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--sides", action="store_true", help="also time 300 frames of cube_sides.yaml")
    a = ap.parse_args()
    out: dict = {"machine": cpu_name(), "cores": os.cpu_count()}
    with tempfile.TemporaryDirectory() as d:
        work = Path(d)
        total = 0.0
        for name, argv in CHAIN:
            s = timed(argv, work)
            total += s
            out[name.replace(" ", "_") + "_s"] = round(s, 1)
            print(f"{name:24s} {s:7.1f} s", flush=True)
        out["demo_chain_s"] = round(total, 1)
        print(f"{'make demo chain':24s} {total:7.1f} s", flush=True)
        if a.sides:
            s = timed(["acquire", "run", "--plan", "cube_sides.yaml", "--out", "sessions/sides", "--frames", "300"],
                      work)
            out["cube_sides_300_frames_s"] = round(s, 1)
            out["cube_sides_6000_projected_s"] = round(s * 20, 0)
            print(f"{'cube_sides, 300 frames':24s} {s:7.1f} s (6000 frames: {s * 20 / 60:.0f} min projected)")
    print(json.dumps(out))


if __name__ == "__main__":
    main()
