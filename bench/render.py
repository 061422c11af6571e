#!/usr/bin/env python3
"""Render benchmark: median time per 960x742 X-ray frame (cube, screw), per 1280x1024 optical frame, peak memory.

    python bench/render.py [--frames 60]

Poses are drawn from the paper's cube protocol; X-ray time covers rasterising every part, Beer-Lambert, blur and
noise to the 12-bit stored image (DICOM writing is timed apart). Prints one JSON object on its last line.
"""

from __future__ import annotations

import argparse
import json
import resource
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from xray6d.calibration.instrument import load_instrument  # noqa: E402
from xray6d.hardware.sim.dicom import build_xa_dataset, representable  # noqa: E402
from xray6d.hardware.sim.kinematics import realise  # noqa: E402
from xray6d.hardware.sim.lab import SimulatedLab  # noqa: E402
from xray6d.calibration.placement import SIDES, resting_on_board  # noqa: E402
from xray6d.hardware.sim.scenes import random_state  # noqa: E402
from xray6d.hardware.sim.xray import Body, render_xray  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--frames", type=int, default=60)
    args = ap.parse_args()
    lab = SimulatedLab.from_file(ROOT / "fixtures" / "lab" / "default.yaml")
    rng = np.random.default_rng(0)
    out = {}
    for name in ("cube", "screw"):
        obj = load_instrument(ROOT / "fixtures" / "objects" / f"{name}.yaml")
        bodies = [Body(p.mesh.vertices, p.mesh.faces, p.mu_effective_per_mm) for p in obj.parts]
        times = []
        for i in range(args.frames):
            st, _ = realise(lab.carm, lab.knobs, random_state(lab.carm, rng), rng)
            T_board_from_obj = resting_on_board(obj, lab.board, list(SIDES)[i % 6], rng.uniform(-180, 180))
            T = lab.carm.T_src_from_table(st) @ lab.T_table_from_board @ T_board_from_obj
            xray = representable(lab.carm.xray_projection(st.sid, st.fov))
            t0 = time.perf_counter()
            render_xray([(T, b) for b in bodies], xray, lab.knobs.xray, rng)
            times.append(time.perf_counter() - t0)
        out[f"xray_{name}_ms"] = round(float(np.median(times[3:])) * 1e3, 3)

    obj = load_instrument(ROOT / "fixtures" / "objects" / "cube.yaml")
    times, dicom_times = [], []
    for i in range(args.frames):
        st, _ = realise(lab.carm, lab.knobs, random_state(lab.carm, rng, rotation_deg=30.0), rng)
        T_src_from_board = lab.carm.T_src_from_table(st) @ lab.T_table_from_board
        xray = representable(lab.carm.xray_projection(st.sid, st.fov))
        T_cam_from_board = lab.T_det_from_cam.inverse() @ xray.T_src_from_det.inverse() @ T_src_from_board
        T_cam_from_obj = T_cam_from_board @ resting_on_board(obj, lab.board)
        part = obj.parts[0]
        bodies = [(T_cam_from_obj, Body(part.mesh.vertices, part.mesh.faces, 1.0), 215, 0.75)]
        t0 = time.perf_counter()
        lab.optical.render(T_cam_from_board, bodies, rng)
        times.append(time.perf_counter() - t0)
        pixels = render_xray([], xray, lab.knobs.xray, rng)
        t0 = time.perf_counter()
        build_xa_dataset(pixels, xray, st.to_dict(), source_isocenter_mm=750.0, study_uid="1.2.3",
                         series_uid="1.2.3.4", instance_number=1)
        dicom_times.append(time.perf_counter() - t0)
    out["optical_ms"] = round(float(np.median(times[3:])) * 1e3, 3)
    out["dicom_build_ms"] = round(float(np.median(dicom_times[3:])) * 1e3, 3)
    out["peak_mb"] = round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1)
    out["frames"] = args.frames
    print(json.dumps(out))


if __name__ == "__main__":
    main()
