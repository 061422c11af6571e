#!/usr/bin/env python3
"""The bulged board's tilt (issue 31 §2): labels on boards bulging 0.8 mm at 300 mm wavelength, against truth.

    .venv/bin/python bench/bulge.py [--seeds 1-9] [--flatness 0.8] [--wavelength 300]   # ~25 s a seed on 2 cores

Per bulge seed: the default lab with the board bent by ``--flatness`` mm (``board.flatness_seed`` the seed), a
``demo_cube.yaml`` session (48 frames), labeled by ``label project`` with the lab's calibrations from truth, so
that what is left is the board's shape. Printed per seed: the label's rotation and ADD against ``truth/`` (median
over the session), the views the board's shape was estimated from, the surface's tilt under the cube and how far
the estimated slope there is from it. One JSON object last, with the median and the 90th percentile over seeds.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from xray6d.acquire.run import acquire_session as acquire  # noqa: E402
from xray6d.calibration.charuco import load_board  # noqa: E402
from xray6d.hardware.sim.board import BoardSurface  # noqa: E402
from xray6d.hardware.sim.knobs import load_knobs, plan_with_knobs  # noqa: E402
from xray6d.labeling.oracle import truth_calibration  # noqa: E402
from xray6d.labeling.project import label_session  # noqa: E402
from xray6d.labeling.shape import BoardShape  # noqa: E402


def seeds(text: str) -> list[int]:
    a, _, b = text.partition("-")
    return list(range(int(a), int(b or a) + 1))


def one(seed: int, flatness: float, wavelength: float, work: Path) -> dict:
    knobs = load_knobs(ROOT / "fixtures" / "sim" / "default.yaml")
    knobs = knobs.model_copy(update={"board": knobs.board.model_copy(update={
        "flatness_mm": flatness, "flatness_wavelength_mm": wavelength, "flatness_seed": seed})})
    session = acquire(plan_with_knobs("demo_cube", work / "lab", knobs), work / "session")
    calib = truth_calibration(session, work / "calib")
    res = label_session(session, calib, work / "ds", jobs=2)
    rep = json.loads((res.out / "report.json").read_text())
    shape = BoardShape.from_dict(rep["board_shape"][str(session.resolve())])
    # The surface's slope under the cube, in the estimate's gauge: its heights are relative to their best-fit
    # plane (weighted as the estimate weights them), so the true surface is taken relative to the same plane.
    board = load_board(ROOT / "fixtures" / "boards" / "charuco_11x9_25mm.yaml")  # the lab's, as the simulator has it
    surf = BoardSurface(board, knobs.board)
    xy, w = np.asarray(shape.corner_xy), np.asarray(shape.corner_w)
    seen = w > 0
    A = np.c_[np.ones(len(xy)), xy]
    sw = np.sqrt(w[seen])
    plane = np.linalg.lstsq(A[seen] * sw[:, None], -surf.height(xy[seen, 0], xy[seen, 1]) * sw, rcond=None)[0]
    truth = next(json.loads(p.read_text()) for p in sorted((session / "truth").glob("*.json")))
    x, y = np.asarray(truth["T_board_from_obj"][0])[:2, 3]
    gx, gy = surf.gradient(x, y)
    true_slope = np.array([-gx - plane[1], -gy - plane[2]])
    slope_err = float(np.degrees(np.linalg.norm(np.array(shape.slope(x, y)) - true_slope)))
    t = rep["truth_error"]
    return {"seed": seed, "labeled": rep["counts"]["labeled"], "shape_views": shape.views,
            "tilt_deg": round(float(np.degrees(np.hypot(gx, gy))), 3), "slope_err_deg": round(slope_err, 4),
            "rot_deg_median": round(t["rot_deg_median"], 4), "add_mm_median": round(t["add_mm_median"], 4),
            "add_mm_p99": round(t["add_mm_p99"], 4)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", type=seeds, default=seeds("1-9"), help="bulge seeds, N or A-B")
    ap.add_argument("--flatness", type=float, default=0.8, help="the bulge's largest height, mm")
    ap.add_argument("--wavelength", type=float, default=300.0, help="its length scale, mm")
    ap.add_argument("--keep", help="keep the sessions and datasets in this folder")
    a = ap.parse_args()
    tmp_ctx = tempfile.TemporaryDirectory()
    tmp = Path(a.keep) if a.keep else Path(tmp_ctx.name)
    rows = []
    for s in a.seeds:
        rows.append(one(s, a.flatness, a.wavelength, tmp / f"seed{s}"))
        print(json.dumps(rows[-1]), flush=True)
    rot = np.array([r["rot_deg_median"] for r in rows])
    print(json.dumps({"flatness_mm": a.flatness, "wavelength_mm": a.wavelength, "seeds": len(rows),
                      "rot_deg_median_over_seeds": round(float(np.median(rot)), 4),
                      "rot_deg_p90_over_seeds": round(float(np.percentile(rot, 90)), 4),
                      "rot_deg_worst": round(float(rot.max()), 4), "rows": rows}))


if __name__ == "__main__":
    main()
