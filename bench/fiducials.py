"""Reading the cube's steel balls (model/fiducials.py) against the simulator's truth, from poses as far off as a
network's: how often the true pose among the 48 is chosen, the refined pose's ADD, and the time per frame.

Each frame's labeled pose is turned into one of the 48 poses its view allows (the body's 24 rotations and their
mirrors in depth, model.geometry.view_poses: what the whole-frame network learns), drawn at random, then
perturbed: a rotation of ``deg`` (rms over the three axes), a translation of ``mm`` and a depth scale drawn within
``±z``. Frames come from ``--data`` (its val split) or are drawn here at the cube protocol's SID and FOV. Where
fewer than four balls can be fitted, the body's mesh chooses among the poses three allow, as eval-pose and
predict-pose do (``--body off`` leaves it out).

    .venv/bin/python bench/fiducials.py --frames 120
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from xray6d.hardware.sim.oracle import SimGeometry, make_sim_dataset  # noqa: E402
from xray6d.dataset.reader import read_dataset  # noqa: E402
from xray6d.model.data import read_image  # noqa: E402
from xray6d.model.fiducials import resolve  # noqa: E402
from xray6d.model.geometry import view_poses  # noqa: E402
from xray6d.model.metrics import add  # noqa: E402
from xray6d.model.register import Mesh  # noqa: E402

LEVELS = ((0.0, 0.0, 0.0), (3.0, 2.0, 0.0), (6.0, 5.0, 0.1), (10.0, 10.0, 0.2), (15.0, 10.0, 0.3), (40.0, 5.0, 0.15))


def _cpu_name() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.machine()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", help="a dataset.yaml of a class with fiducials (its val split); default: draw frames")
    ap.add_argument("--frames", type=int, default=120, help="frames drawn when no --data is given")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--body", choices=("on", "off"), default="on",
                    help="the body's shadow where fewer than four balls can be fitted (default on, as eval-pose)")
    a = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        if a.data:
            ds = read_dataset(a.data)
            frames = ds.split("val")
        else:
            geo = SimGeometry(sid_mm=(950.0, 1230.0), fov_mm=(156.0, 484.0))
            ds = read_dataset(make_sim_dataset(Path(tmp) / "cube", [ROOT / "fixtures/objects/cube.yaml"], a.frames,
                                               geo, seed=a.seed, val_fraction=0.0))
            frames = ds.split("train")
        o = ds.objects[0]
        fid = o.fiducials
        if fid is None:
            raise SystemExit(f"{a.data}: class {o.name!r} has no fiducials")
        body = Mesh.of(o) if a.body == "on" else None
        images = [read_image(fr.image_path, 1) for fr in frames]
        out = {"machine": _cpu_name(), "threads": os.cpu_count(), "frames": len(frames),
               "threshold_mm": 0.1 * o.diameter_mm, "body": a.body, "levels": []}
        rng = np.random.default_rng(a.seed)
        for deg, mm, zs in LEVELS:
            right, adds, refined, outline, secs = 0, [], 0, 0, 0.0
            for fr, image in zip(frames, images):
                T = fr.objects[0].T_src_from_obj
                # Any of the 48 poses a whole-frame network may predict: a body rotation, or its mirror in depth.
                start = view_poses(T, o)[rng.integers(48)].copy()
                rot = Rotation.from_rotvec(rng.normal(size=3) * np.deg2rad(deg) / np.sqrt(3)).as_matrix()
                start[:3, :3] = rot @ start[:3, :3]
                start[:3, 3] = (start[:3, 3] + rng.normal(size=3) * mm / np.sqrt(3)) * (1 + rng.uniform(-zs, zs))
                t0 = time.perf_counter()
                r = resolve(image, fr.K, start, fid, refine=True, body=body)
                secs += time.perf_counter() - t0
                right += Rotation.from_matrix(T[:3, :3].T @ r.T_src_from_obj[:3, :3]).magnitude() < np.deg2rad(
                    deg * 3 + 5)
                refined += r.refined
                outline += r.outline
                adds.append(add(o.points_mm, T, r.T_src_from_obj))
            adds = np.asarray(adds)
            row = {"deg": deg, "mm": mm, "depth": zs, "right_member_pct": round(100 * right / len(frames), 1),
                   "refined_pct": round(100 * refined / len(frames), 1),
                   "outline_pct": round(100 * outline / len(frames), 1),
                   "add_01d_pct": round(100 * float(np.mean(adds < 0.1 * o.diameter_mm)), 1),
                   "add_1mm_pct": round(100 * float(np.mean(adds < 1.0)), 1),
                   "refined_add_median_mm": round(float(np.median(adds)), 3),
                   "ms_per_frame": round(1e3 * secs / len(frames), 1)}
            out["levels"].append(row)
            print(f"rot {deg:4.1f} deg  t {mm:4.1f} mm  depth ±{zs:.0%}: right pose {row['right_member_pct']:5.1f} %  "
                  f"refined {row['refined_pct']:5.1f} % (outline {row['outline_pct']:4.1f})  "
                  f"ADD 0.1d {row['add_01d_pct']:5.1f} %  1 mm "
                  f"{row['add_1mm_pct']:5.1f} %  median {row['refined_add_median_mm']:.3f} mm  "
                  f"{row['ms_per_frame']:.1f} ms", file=sys.stderr)
    print(json.dumps(out))


if __name__ == "__main__":
    main()
