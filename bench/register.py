"""Registering an instrument's mesh to the X-ray (model/register.py) against the simulator's truth: from poses
perturbed as far as a network's are, or from a trained network's own poses, the registered ADD(-S) and the time
per frame.

Each level perturbs the labeled pose by a rotation of ``deg`` (rms over the three axes) and a turn about the
symmetry axis of any angle, a sideways shift of ``mm`` and a depth scale of ``±depth``. With ``--weights`` the
starts are the network's poses instead (``eval-pose --register off``'s), and the result is what ``eval-pose``
reports by default.

    .venv/bin/python bench/register.py --frames 60                      # screw frames drawn at screw_train's SID/FOV
    .venv/bin/python bench/register.py --data D --split test --frames 60  # e.g. the phantom test split
    .venv/bin/python bench/register.py --data D --weights best.pt       # from the network's poses
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from fiducials import _cpu_name  # noqa: E402  (bench/fiducials.py, beside this file)
from xray6d.hardware.sim.oracle import SimGeometry, make_sim_dataset  # noqa: E402
from xray6d.dataset.reader import read_dataset  # noqa: E402
from xray6d.model.data import read_image  # noqa: E402
from xray6d.model.metrics import add, add_s  # noqa: E402
from xray6d.model.register import Mesh, register  # noqa: E402

LEVELS = ((2.0, 1.0, 0.03), (5.0, 2.0, 0.1), (8.0, 3.0, 0.2))


def _starts(frames, level, rng):
    deg, mm, depth = level
    for fr in frames:
        T = fr.objects[0].T_src_from_obj
        S = T.copy()
        spin = Rotation.from_rotvec([0, 0, rng.uniform(0, 2 * np.pi)]).as_matrix()
        tilt = Rotation.from_rotvec(rng.normal(size=3) * np.deg2rad(deg) / np.sqrt(3)).as_matrix()
        S[:3, :3] = tilt @ T[:3, :3] @ spin
        S[:3, 3] = T[:3, 3] * np.exp(rng.uniform(-depth, depth)) + np.r_[rng.normal(size=2) * mm / np.sqrt(2), 0]
        yield S


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", help="a dataset.yaml whose class has a closed mesh; default: draw screw frames")
    ap.add_argument("--split", default="val", help="split of --data")
    ap.add_argument("--weights", help="start from this checkpoint's poses instead of perturbed truth")
    ap.add_argument("--frames", type=int, default=60, help="frames (the first of the split, or drawn)")
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        if a.data:
            ds = read_dataset(a.data)
            frames = ds.split(a.split)[: a.frames]
        else:
            geo = SimGeometry(sid_mm=(950.0, 1230.0), fov_mm=(156.0, 484.0))
            ds = read_dataset(make_sim_dataset(Path(tmp) / "screw", [ROOT / "fixtures/objects/screw.yaml"],
                                               a.frames, geo, seed=a.seed, val_fraction=0.0))
            frames = ds.split("train")
        o = ds.objects[0]
        mesh = Mesh.of(o)
        if mesh is None:
            raise SystemExit(f"{a.data}: class {o.name!r} has no closed mesh to register")
        metric = add_s if o.symmetric else add
        out = {"machine": _cpu_name(), "threads": os.cpu_count(), "frames": len(frames), "object": o.name,
               "metric": "ADD-S" if o.symmetric else "ADD", "threshold_mm": 0.1 * o.diameter_mm, "levels": []}
        rng = np.random.default_rng(a.seed)
        if a.weights:
            import torch

            from xray6d.model.checkpoint import build_model, load_checkpoint
            from xray6d.model.evaluate import evaluate

            torch.set_num_threads(2)
            ckpt = load_checkpoint(a.weights)
            rows, _ = evaluate(build_model(ckpt), ds, frames, int(ckpt["img"]), bop=False)
            by_frame = {r["frame"]: r["T_pred"] for r in rows}
            runs = [("network", [by_frame.get(fr.frame) for fr in frames])]
        else:
            runs = [(lv, list(_starts(frames, lv, rng))) for lv in LEVELS]
        for level, starts in runs:
            before, after, accepted, secs = [], [], 0, []
            for fr, T0 in zip(frames, starts):
                T = fr.objects[0].T_src_from_obj
                if T0 is None:  # nothing detected: a miss whatever registration does
                    before.append(np.inf)
                    after.append(np.inf)
                    continue
                image = read_image(fr.image_path, 1)
                t0 = time.perf_counter()
                r = register(image, fr.K, T0, mesh)
                secs.append(time.perf_counter() - t0)
                accepted += r.accepted
                before.append(metric(o.points_mm, T, T0))
                after.append(metric(o.points_mm, T, r.T_src_from_obj if r.accepted else T0))
            before, after = np.asarray(before), np.asarray(after)
            d = 0.1 * o.diameter_mm
            row = {"start": level if isinstance(level, str) else dict(zip(("deg", "mm", "depth"), level)),
                   "start_add_01d_pct": round(100 * float(np.mean(before < d)), 1),
                   "add_01d_pct": round(100 * float(np.mean(after < d)), 1),
                   "add_1mm_pct": round(100 * float(np.mean(after < 1.0)), 1),
                   "add_median_mm": round(float(np.median(after)), 3),
                   "accepted_pct": round(100 * accepted / len(frames), 1),
                   "s_per_frame_median": round(float(np.median(secs)), 2) if secs else None}
            out["levels"].append(row)
            print(f"start {row['start']}: {out['metric']} 0.1d {row['start_add_01d_pct']:5.1f} % -> "
                  f"{row['add_01d_pct']:5.1f} %  1 mm {row['add_1mm_pct']:5.1f} %  median {row['add_median_mm']:.3f}"
                  f" mm  accepted {row['accepted_pct']:.0f} %  {row['s_per_frame_median']} s/frame", file=sys.stderr)
    print(json.dumps(out))


if __name__ == "__main__":
    main()
