"""``report.json`` and ``overlays/`` of a labeled dataset (DESIGN §8).

The report lists every session frame with its quality (ChArUco corners found, dropped near the instrument and used,
board reprojection RMS, deviation from the pose the C-arm read-back predicts) and verdict, the frames left out with
the reason, and -- only where a simulated session has ``truth/`` -- the label error against truth under
``truth_error``. The overlays draw the projected box on the X-ray, as the paper's figures do, for the worst frames
(by truth error where known, else by board RMS), and a contact sheet of them.
"""

from __future__ import annotations

import json
import os
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import cv2
import numpy as np

from xray6d.atomic import write_bytes_atomic
from xray6d.calibration.pose_error import add, proj_2d, rotation_error_deg
from xray6d.calibration.xray import project
from xray6d.config import yaml_load
from xray6d.labeling.uncertainty import COMPONENTS, pose_delta
from xray6d.png import png_bytes
from xray6d.dataset.images import draw_box

WORST = 16


def pose_errors(T_label: np.ndarray, T_true: np.ndarray, K: np.ndarray, points_mm: np.ndarray,
                keypoints_mm: np.ndarray, K_label: np.ndarray | None = None) -> dict:
    """Errors of a label against truth: ADD (mean distance of the model points, mm), mean keypoint distance (px),
    rotation (deg) and translation (mm, at the obj origin). ``K`` (3, 3) is the true projection; ``K_label`` the
    label's where it differs (a C-arm that flexes), so that the keypoints compare where each puts them."""
    kp = proj_2d(keypoints_mm, K, T_true, T_label) if K_label is None else float(np.linalg.norm(
        project(K, T_true, keypoints_mm) - project(K_label, T_label, keypoints_mm), axis=1).mean())
    return {"add_mm": add(points_mm, T_true, T_label), "kp_px": kp,
            "rot_deg": rotation_error_deg(T_true[:3, :3], T_label[:3, :3]),
            "trans_mm": float(np.linalg.norm(T_label[:3, 3] - T_true[:3, 3]))}


def truth_errors(records: list[dict], readers, geos) -> tuple[dict | None, dict[str, dict], dict[str, np.ndarray]]:
    """(summary, per-frame errors, per-frame true ``T_src_from_obj``) against the sessions' ``truth/``;
    (None, {}, {}) when no session has truth."""
    by_folder = {str(r.folder): (r, g) for r, g in zip(readers, geos)}
    per, true_T = {}, {}
    for rec in records:
        if rec["status"] != "ok":
            continue
        reader, geo = by_folder.get(rec.get("session"), (None, None))
        if reader is None:
            continue
        tpath = reader.folder / "truth" / f"{rec['session_frame']}.json"
        if not tpath.is_file():
            continue
        truth = json.loads(tpath.read_text())
        true_T[rec["frame"]] = np.array(truth["T_src_from_obj"][0])
        per[rec["frame"]] = pose_errors(np.array(rec["T_src_from_obj"][0]), true_T[rec["frame"]],
                                        np.array(truth["K_xray"]), geo.instrument.vertices,
                                        geo.instrument.keypoints, np.array(rec["K"]) if "K" in rec else None)
        if "sigma" in rec:
            d = pose_delta(np.array(rec["T_src_from_obj"][0]), true_T[rec["frame"]])
            sd = np.sqrt(np.clip(np.diag(np.array(rec["sigma"]["cov"])), 1e-300, None))
            per[rec["frame"]]["z"] = (d / sd).tolist()
    if not per:
        return None, {}, {}
    add = np.array([e["add_mm"] for e in per.values()])
    summary = {"frames": len(per), "add_mm_median": float(np.median(add)), "add_mm_p99": float(np.percentile(add, 99)),
               "add_mm_max": float(add.max()),
               "kp_px_median": float(np.median([e["kp_px"] for e in per.values()])),
               "rot_deg_median": float(np.median([e["rot_deg"] for e in per.values()])),
               "trans_mm_median": float(np.median([e["trans_mm"] for e in per.values()])),
               "frames_over_1mm": int((add > 1.0).sum())}
    Z = np.array([e["z"] for e in per.values() if "z" in e])
    if len(Z):
        # How often the truth lies within the label's own error bar; a calibration's error is shared by every
        # frame of a dataset, so one dataset is one draw of it (bench/label_sigma.py pools many).
        summary["within_1_sigma"] = {c: round(float((abs(Z[:, k]) <= 1).mean()), 4) for k, c in enumerate(COMPONENTS)}
        summary["within_2_sigma"] = {c: round(float((abs(Z[:, k]) <= 2).mean()), 4) for k, c in enumerate(COMPONENTS)}
    return summary, per, true_T


def overlay(root: Path, rec: dict, keypoints_mm: np.ndarray, T_true: np.ndarray | None = None) -> np.ndarray:
    """The X-ray of a labeled frame (BGR) with its projected box (green) and, where given, the truth's (red)."""
    img = cv2.cvtColor(cv2.imread(str(root / "images" / f"{rec['frame']}.png"), cv2.IMREAD_GRAYSCALE),
                       cv2.COLOR_GRAY2BGR)
    K = np.array(rec["K"])
    for T, colour in ((T_true, (0, 0, 255)), (np.array(rec["T_src_from_obj"][0]), (0, 255, 0))):
        if T is None:
            continue
        draw_box(img, project(K, T, keypoints_mm), colour)
    return img


def contact_sheet(tiles: list[tuple[str, np.ndarray]], cols: int = 4, width: int = 320) -> np.ndarray:
    """Tiles (name, BGR image) scaled to ``width`` px and laid out in a grid with their names."""
    cells = []
    for name, img in tiles:
        h = int(round(img.shape[0] * width / img.shape[1]))
        cell = cv2.resize(img, (width, h), interpolation=cv2.INTER_AREA)
        cv2.putText(cell, name, (4, 14), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (255, 255, 0), 1, cv2.LINE_AA)
        cells.append(cell)
    h = max(c.shape[0] for c in cells)
    cells = [cv2.copyMakeBorder(c, 0, h - c.shape[0], 0, 0, cv2.BORDER_CONSTANT) for c in cells]
    while len(cells) % cols:
        cells.append(np.zeros_like(cells[0]))
    return np.vstack([np.hstack(cells[i:i + cols]) for i in range(0, len(cells), cols)])


def write_report(root: Path, result, readers, geos, splits: dict[str, list[str]],
                 calibration: dict[str, str] | None = None) -> dict:
    """Write ``report.json``, ``overlays/`` and ``report.html`` under ``root``; returns the report.
    ``calibration``: the paths of the ``camera.yaml`` and ``dome.yaml`` used, whose figures the page shows."""
    summary, per, true_T = truth_errors(result.records, readers, geos)
    ok = [r for r in result.records if r["status"] == "ok"]
    rejected = [{"frame": r["frame"], "reason": r.get("reason", "")} for r in result.records if r["status"] != "ok"]
    frames = []
    for r in result.records:
        entry = {"frame": r["frame"], "verdict": "labeled" if r["status"] == "ok" else "rejected"}
        entry.update(r.get("board", {}))
        if "sigma" in r:
            entry["sigma"] = {k: v for k, v in r["sigma"].items() if k not in ("cov", "std_by_source")}
        if r["frame"] in per:
            entry["truth"] = {k: (round(v, 6) if k != "z" else [round(x, 4) for x in v])
                              for k, v in per[r["frame"]].items()}
        frames.append(entry)
    rms = [r["board"]["rms_px"] for r in ok if "rms_px" in r.get("board", {})]
    sig = [r["sigma"] for r in ok if "sigma" in r]
    report = {
        "sessions": [str(g.folder) for g in geos],
        "object": geos[0].instrument.name,
        "counts": {"session_frames": sum(len(rd.frames) for rd in readers), "labeled": len(ok),
                   "rejected": len(rejected), "acquisition_failed": len(result.skipped),
                   **{f"split_{k}": len(v) for k, v in splits.items()}},
        "quality": {"board_rms_px_median": float(np.median(rms)) if rms else None,
                    "corners_used_median": float(np.median([r["board"]["corners_used"] for r in ok])) if ok else None,
                    # the labels' predicted error (1-sigma), and each source's part of it
                    **({"sigma_add_mm_median": float(np.median([g["add_mm"] for g in sig])),
                        "sigma_add_mm_p90": float(np.percentile([g["add_mm"] for g in sig], 90)),
                        "sigma_kp_px_median": float(np.median([g["kp_px"] for g in sig])),
                        "sigma_add_mm_by_source_median": {k: float(np.median([g["by_source"].get(k, 0.0) for g in sig]))
                                                          for k in sig[0]["by_source"]}} if sig else {})},
        "board": result.board,
        "xray": result.xray,
        "board_shape": result.shapes,
        "rejected": rejected,
        "acquisition_failed": result.skipped,
        "frames": frames,
    }
    if summary is not None:
        report["truth_error"] = summary
    write_bytes_atomic(root / "report.json", json.dumps(report, indent=1).encode())

    key = (lambda r: per[r["frame"]]["add_mm"]) if per else (lambda r: r.get("board", {}).get("rms_px", 0.0))
    worst = sorted(ok, key=key, reverse=True)[:WORST]
    kp3 = geos[0].instrument.keypoints
    tiles = []

    def draw(r: dict) -> np.ndarray:
        img = overlay(root, r, kp3, true_T.get(r["frame"]))
        write_bytes_atomic(root / "overlays" / f"{r['frame']}.png", png_bytes(img))
        return img

    # Decoding, drawing and encoding a frame take 25 ms, in OpenCV without the GIL: threads share them.
    with ThreadPoolExecutor(os.cpu_count() or 1) as pool:
        drawn = list(pool.map(draw, worst))
    for r, img in zip(worst, drawn):
        label = f"{r['frame']} " + (f"ADD {per[r['frame']]['add_mm']:.3f} mm" if r["frame"] in per
                                    else f"rms {r.get('board', {}).get('rms_px', 0):.3f} px")
        tiles.append((label, img))
    if tiles:
        write_bytes_atomic(root / "overlays" / "worst.png", png_bytes(contact_sheet(tiles)))
    write_html(root, report, per, [r["frame"] for r in worst], calibration or {})
    return report


def _calibration_section(calibration: dict[str, str]) -> str:
    """The calibrations' figures: camera RMS and views, dome residuals and 1-sigma, and the camera's residual
    plot (embedded: it lives beside camera.yaml, outside the dataset)."""
    import yaml

    from xray6d import html as H

    rows, plots = [], []
    for name, path in sorted(calibration.items()):
        p = Path(path)
        try:
            data = yaml_load(p.read_text()) or {}
        except (OSError, yaml.YAMLError):
            rows.append((name, str(p), "not readable now", ""))
            continue
        if name == "camera" and "rms_px" in data:
            figs = f"RMS {data['rms_px']:.4f} px over {len(data.get('views_used', []))} views"
        elif name == "dome" and "residual_mm" in data:
            figs = (f"residual {data['residual_mm']:.4f} mm RMS, reprojection {data.get('rms_px', float('nan')):.3f} "
                    f"px; 1-sigma {data.get('std_mm')} mm, {data.get('std_deg')} deg")
        else:
            figs = "no residuals recorded (not written by calibrate)"
        rows.append((name, str(p), figs, ", ".join(v["view"] for v in data.get("per_view", [])
                                                    if v.get("status") not in (None, "used"))))
        plot = p.with_name(p.stem + "_residuals.png")
        if plot.is_file():
            plots.append(H.plot(plot.read_bytes(), f"{name} residuals"))
    return H.table(("calibration", "file", "figures", "views left out"), rows) + "".join(plots)


def write_html(root: Path, report: dict, per: dict[str, dict], worst: list[str], calibration: dict[str, str]) -> Path:
    """``report.html``: the counts and every reason a frame was left out, the label-quality histograms (with the
    error against truth where a simulated session has it), the calibrations' figures, the worst frames' overlays
    and every frame, worst first, linked to its files. Self-contained: it opens from disk with no network."""
    from xray6d import html as H

    c = report["counts"]
    frames = report["frames"]
    counts = H.table(("", "frames"), [(k.replace("_", " "), v) for k, v in c.items()])
    reasons: dict[str, int] = {}
    for r in report["rejected"]:
        reasons[r["reason"]] = reasons.get(r["reason"], 0) + 1
    left_out = (H.table(("reason", "frames"), sorted(reasons.items(), key=lambda kv: -kv[1]))
                + H.table(("frame", "reason"), [(r["frame"], r["reason"]) for r in report["rejected"]])
                if report["rejected"] else "<p>None: every frame passed the gates.</p>")
    labeled = [f for f in frames if f["verdict"] == "labeled"]
    series = [("board RMS [px]", [f.get("rms_px") for f in labeled]),
              ("corners used", [f.get("corners_used") for f in labeled]),
              ("predicted error, ADD 1-sigma [mm]", [f.get("sigma", {}).get("add_mm") for f in labeled])]
    if per:
        series += [("ADD vs truth [mm]", [e["add_mm"] for e in per.values()]),
                   ("rotation vs truth [deg]", [e["rot_deg"] for e in per.values()])]
    quality = H.plot(H.histograms(series), "label quality")
    if "truth_error" in report:
        t = report["truth_error"]
        quality += "<p>Against the simulator's truth: " + H.esc(
            f"ADD median {t['add_mm_median']:.4f} mm, p99 {t['add_mm_p99']:.4f} mm, max {t['add_mm_max']:.4f} mm; "
            f"keypoints median {t['kp_px_median']:.3f} px") + "</p>"
        if "within_1_sigma" in t:
            rows = [(f"{n} sigma of the label's error bar", *(f"{100 * t[key][c]:.0f} %" for c in COMPONENTS))
                    for n, key in ((1, "within_1_sigma"), (2, "within_2_sigma"))]
            quality += H.table(("the truth lies within", *COMPONENTS), rows)
    q = report.get("quality", {})
    if "sigma_add_mm_median" in q:
        quality += "<p>" + H.esc(
            f"Predicted error (1-sigma ADD): median {q['sigma_add_mm_median']:.4f} mm, p90 "
            f"{q['sigma_add_mm_p90']:.4f} mm; by source (median): "
            + ", ".join(f"{k} {v:.4f} mm" for k, v in q["sigma_add_mm_by_source_median"].items())) + "</p>"

    def files(frame: str) -> list[tuple[str, str]]:
        cand = [("image", f"images/{frame}.png"), ("label", f"labels/{frame}.txt"), ("mask", f"mask/{frame}.png"),
                ("DICOM", f"dicom/{frame}.dcm"), ("overlay", f"overlays/{frame}.png")]
        return [(t, p) for t, p in cand if (root / p).is_file()]

    def score(f: dict) -> float:
        return per[f["frame"]]["add_mm"] if f["frame"] in per else float(f.get("rms_px") or 0.0)

    grid = H.tiles((f"overlays/{fr}.png", f"{fr} " + (f"ADD {per[fr]['add_mm']:.3f} mm" if fr in per else ""),
                    files(fr)) for fr in worst)
    order = sorted(labeled, key=score, reverse=True)
    every = H.table(("frame", "ADD vs truth [mm]" if per else "board RMS [px]", "predicted ADD 1-sigma [mm]",
                     "keypoints 1-sigma [px]", "corners used", "files"),
                    [(f["frame"], score(f), f.get("sigma", {}).get("add_mm", ""), f.get("sigma", {}).get("kp_px", ""),
                      f.get("corners_used", ""), H.links(files(f["frame"]))) for f in order])
    sections = [("Counts", counts), ("Frames left out, and why", left_out), ("Label quality", quality),
                ("Calibration", _calibration_section(calibration) if calibration else "<p>not recorded</p>"),
                ("Worst frames (green: the label; red: the truth, where known)", grid),
                ("Every labeled frame, worst first", every)]
    b = report.get("board", {})
    board_note = (f" Board: {b.get('source', 'not recorded')}"
                  + (f" ({b['file']})" if b.get("file") else "")
                  + (f", print scale {b['scale'][0]:.5f} x {b['scale'][1]:.5f}" if b.get("scale") else "") + ".")
    text = H.page(f"{report['object']}: labeled dataset {root.name.removesuffix('.partial')}", sections,
                  note="Sessions: " + ", ".join(report["sessions"]) + "." + board_note)
    return H.write_page(root / "report.html", text)
