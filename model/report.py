"""``report.html`` of ``eval-pose``: the paper's table (the network alone beside the refined pose where a refinement
ran), the error histograms and the worst frames with the predicted and the true box, in one self-contained page
(:mod:`xray6d.html`). The worst frames' overlays are written to ``worst/`` beside it.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from xray6d import html as H
from xray6d.atomic import write_bytes_atomic
from xray6d.calibration.xray import project
from xray6d.dataset.images import draw_box
from xray6d.png import png_bytes

WORST = 12
TABLE = (("add_0.1d", "ADD(-S) 0.1d [%]"), ("add_0.05d", "0.05d [%]"), ("add_0.02d", "0.02d [%]"),
         ("add_1mm", "1 mm [%]"), ("proj_5px", "2D proj. 5 px [%]"), ("trans_mm_mean", "transl. mean [mm]"),
         ("rot_deg_mean", "angle mean [deg]"), ("add_0.1d_view", "0.1d modulo the view [%]"),
         ("rot_view_deg_median", "angle modulo the view, median [deg]"))


def _overlay(image: np.ndarray, K: np.ndarray, keypoints_mm: np.ndarray, T_gt: np.ndarray,
             T_pred: np.ndarray | None) -> np.ndarray:
    import cv2

    vis = cv2.cvtColor(np.clip(image * 255, 0, 255).astype(np.uint8), cv2.COLOR_GRAY2BGR) if image.ndim == 2 \
        else cv2.cvtColor(np.clip(image * 255, 0, 255).astype(np.uint8), cv2.COLOR_RGB2BGR)
    draw_box(vis, project(K, T_gt, keypoints_mm), (0, 0, 255), "truth")
    if T_pred is not None:
        draw_box(vis, project(K, T_pred, keypoints_mm), (255, 128, 0), "predicted")
    return vis


def write_eval_html(out: Path, ds, frames: list, rows: list[dict], meta: dict) -> Path:
    """``out/report.html`` and ``out/worst/<frame>.png`` for an evaluation: ``ds`` the dataset, ``frames`` the
    split's labels, ``rows`` :func:`xray6d.model.evaluate.evaluate`'s per-frame rows, ``meta`` what metrics.json
    holds (weights, split, engine, threshold, summary)."""
    from xray6d.model.data import read_image

    summary = meta["summary"]
    header = ["class", "figure"]
    body = []
    for name, s in summary.items():
        cols = [("network alone", s["network"]), ("refined", s)] if "network" in s else [("network alone", s)]
        header = ["class", "figure", *[c for c, _ in cols]]
        body.append((name, f"frames ({s['metric']}, d = {s['diameter_mm']:g} mm)", *[x["frames"] for _, x in cols]))
        body.append((name, "detected", *[x["detected"] for _, x in cols]))
        for key, label in TABLE:
            body.append((name, label, *[x.get(key, float("nan")) for _, x in cols]))
    table = H.table(header, body)

    by_name = {fr.frame: fr for fr in frames}
    objects = ds.objects
    worst = sorted((r for r in rows if r["frame"] in by_name), key=lambda r: -r["add_mm"])[:WORST]
    tiles = []
    for r in worst:
        fr = by_name[r["frame"]]
        info = next(o for o in objects if o.name == r["class"])
        img = _overlay(read_image(fr.image_path, ds.channels), fr.K, info.keypoints_mm, r["T_gt"], r["T_pred"])
        rel = f"worst/{r['frame']}.png"
        write_bytes_atomic(out / rel, png_bytes(img))
        add = "not detected" if not r["detected"] else f"ADD {r['add_mm']:.2f} mm, {r['rot_deg']:.1f} deg"
        tiles.append((rel, f"{r['frame']} ({r['class']}): {add}, conf {r['confidence']:.3f}",
                      [("image", os.path.relpath(fr.image_path, out)), ("frames.csv", "frames.csv")]))
    errors = out / "errors.png"
    sections = [("The paper's table", table + "<p class=\"note\">" + H.esc(
                    f"Detected: score above {meta.get('conf')}, as predict-pose reports; engine {meta['engine']}; "
                    f"refinements: fiducials {meta['fiducials']}, registration {meta['register']}.") + "</p>"),
                ("Errors of the detected frames", H.plot(errors.read_bytes() if errors.is_file() else None,
                                                         "error histograms")),
                ("Worst frames (red: the truth; blue: the prediction)", H.tiles(tiles))]
    page = H.page(f"eval-pose: {Path(meta['weights']).name} on {meta['split']} of {Path(meta['data']).name}",
                  sections, note=f"weights {meta['weights']}; data {meta['data']}")
    return H.write_page(out / "report.html", page)
