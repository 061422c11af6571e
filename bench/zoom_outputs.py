"""What the zoom-in stage itself predicts on a dataset split, its window placed on the truth: the box keypoints'
distance to the nearest of its targets and to the true pose's, the fiducial points' distance to the balls as a set,
and the pose :func:`xray6d.model.geometry.fiducial_pose` makes of them, against the truth and against the best
member of the 48 the keypoints allow (what a perfect choice would give).

    .venv/bin/python bench/zoom_outputs.py --weights RUN/best.pt --data DATA/dataset.yaml --frames 120

Prints one JSON object: medians and 90th percentiles (of absolute values), in the window's pixels for the points.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from xray6d.calibration.pose_error import rotation_error_deg  # noqa: E402
from xray6d.calibration.xray import project  # noqa: E402
from xray6d.dataset.reader import read_dataset  # noqa: E402
from xray6d.model.checkpoint import load_checkpoint  # noqa: E402
from xray6d.model.data import read_image, stage_keypoints  # noqa: E402
from xray6d.model.geometry import fiducial_pose, pair_points, solve_pnp, view_poses  # noqa: E402
from xray6d.model.metrics import add  # noqa: E402
from xray6d.model.zoom import ZoomStage  # noqa: E402


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--weights", type=Path, required=True, help="a zoom-in run's best.pt or last.pt")
    ap.add_argument("--data", type=Path, required=True, help="the dataset.yaml it was trained on")
    ap.add_argument("--split", default="val")
    ap.add_argument("--frames", type=int, default=120, help="the split's first frames")
    a = ap.parse_args(argv)
    ckpt, ds = load_checkpoint(a.weights), read_dataset(a.data)
    stage = ZoomStage.from_checkpoint(ckpt, fast=True)
    if stage is None:
        raise SystemExit(f"{a.weights}: no zoom-in stage in this checkpoint")
    rows = []
    for fr in ds.split(a.split)[:a.frames]:
        img = read_image(fr.image_path, ds.channels)
        for o in fr.objects:
            obj = ds.objects[o.class_id]
            z = stage(img, o.keypoints_px, o.class_id)
            K = z.A @ fr.K
            targets = stage_keypoints(K, o.T_src_from_obj, obj, "zoom")  # the true pose's first, then the 48
            kp = np.linalg.norm(targets - z.keypoints_px[None], axis=2).mean(1)
            T0 = solve_pnp(obj.keypoints_mm, z.keypoints_px, K)
            row = {"kp_true_px": kp[0], "kp_nearest_px": kp.min(), "confidence": z.confidence}
            if T0 is None:
                rows.append(row)
                continue
            T, balls = T0, None
            if z.fiducials_px is not None and obj.fiducials is not None:
                row["fiducials_px"] = pair_points(z.fiducials_px,
                                                  project(K, o.T_src_from_obj, obj.fiducials.centres_mm))[1]
                T, _ = fiducial_pose(T0, K, obj, z.keypoints_px, z.fiducials_px)
            R = o.T_src_from_obj[:3, :3]
            row.update(rot_deg=rotation_error_deg(R, T[:3, :3]),
                       rot_best_member_deg=min(rotation_error_deg(R, P[:3, :3])
                                               for P in view_poses(T0, obj, mirror=True, fiducials=False)),
                       add_mm=add(obj.points_mm, o.T_src_from_obj, T),
                       depth_mm=T[2, 3] - o.T_src_from_obj[2, 3])
            rows.append(row)
    out = {"weights": str(a.weights), "frames": len(rows)}
    for k in sorted({k for r in rows for k in r}):
        v = np.abs(np.array([r[k] for r in rows if k in r], dtype=float))
        out[k] = {"median": round(float(np.median(v)), 3), "p90": round(float(np.percentile(v, 90)), 3)}
    if any("rot_deg" in r for r in rows):
        d = ds.objects[0].diameter_mm
        out["rot_under_10deg"] = round(float(np.mean([r["rot_deg"] < 10 for r in rows if "rot_deg" in r])), 3)
        out["add_under_0.1d"] = round(float(np.mean([r["add_mm"] < 0.1 * d for r in rows if "add_mm" in r])), 3)
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
