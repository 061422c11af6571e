"""``report.json`` and ``overlays/`` of a labeled dataset (DESIGN §8).

The report lists every session frame with its quality (ChArUco corners found, dropped near the instrument and used,
board reprojection RMS, deviation from the pose the C-arm read-back predicts) and verdict, the frames left out with
the reason, and -- only where a simulated session has ``truth/`` -- the label error against truth under
``truth_error``. The overlays draw the projected box on the X-ray, as the paper's figures do, for the worst frames
(by truth error where known, else by board RMS), and a contact sheet of them.
"""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np

from xray6d.atomic import write_bytes_atomic
from xray6d.calibration.pose_error import add, proj_2d, rotation_error_deg
from xray6d.calibration.xray import project
from xray6d.png import png_bytes
from xray6d.dataset.images import draw_box

WORST = 16


def pose_errors(T_label: np.ndarray, T_true: np.ndarray, K: np.ndarray, points_mm: np.ndarray,
                keypoints_mm: np.ndarray) -> dict:
    """Errors of a label against truth: ADD (mean distance of the model points, mm), mean keypoint distance (px),
    rotation (deg) and translation (mm, at the obj origin)."""
    return {"add_mm": add(points_mm, T_true, T_label), "kp_px": proj_2d(keypoints_mm, K, T_true, T_label),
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
                                        geo.instrument.keypoints)
    if not per:
        return None, {}, {}
    add = np.array([e["add_mm"] for e in per.values()])
    summary = {"frames": len(per), "add_mm_median": float(np.median(add)), "add_mm_p99": float(np.percentile(add, 99)),
               "add_mm_max": float(add.max()),
               "kp_px_median": float(np.median([e["kp_px"] for e in per.values()])),
               "rot_deg_median": float(np.median([e["rot_deg"] for e in per.values()])),
               "trans_mm_median": float(np.median([e["trans_mm"] for e in per.values()])),
               "frames_over_1mm": int((add > 1.0).sum())}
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


def write_report(root: Path, result, readers, geos, splits: dict[str, list[str]]) -> dict:
    """Write ``report.json`` and ``overlays/`` under ``root``; returns the report."""
    summary, per, true_T = truth_errors(result.records, readers, geos)
    ok = [r for r in result.records if r["status"] == "ok"]
    rejected = [{"frame": r["frame"], "reason": r.get("reason", "")} for r in result.records if r["status"] != "ok"]
    frames = []
    for r in result.records:
        entry = {"frame": r["frame"], "verdict": "labeled" if r["status"] == "ok" else "rejected"}
        entry.update(r.get("board", {}))
        if r["frame"] in per:
            entry["truth"] = {k: round(v, 6) for k, v in per[r["frame"]].items()}
        frames.append(entry)
    rms = [r["board"]["rms_px"] for r in ok if "rms_px" in r.get("board", {})]
    report = {
        "sessions": [str(g.folder) for g in geos],
        "object": geos[0].instrument.name,
        "counts": {"session_frames": sum(len(rd.frames) for rd in readers), "labeled": len(ok),
                   "rejected": len(rejected), "acquisition_failed": len(result.skipped),
                   **{f"split_{k}": len(v) for k, v in splits.items()}},
        "quality": {"board_rms_px_median": float(np.median(rms)) if rms else None,
                    "corners_used_median": float(np.median([r["board"]["corners_used"] for r in ok])) if ok else None},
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
    for r in worst:
        img = overlay(root, r, kp3, true_T.get(r["frame"]))
        write_bytes_atomic(root / "overlays" / f"{r['frame']}.png", png_bytes(img))
        label = f"{r['frame']} " + (f"ADD {per[r['frame']]['add_mm']:.3f} mm" if r["frame"] in per
                                    else f"rms {r.get('board', {}).get('rms_px', 0):.3f} px")
        tiles.append((label, img))
    if tiles:
        write_bytes_atomic(root / "overlays" / "worst.png", png_bytes(contact_sheet(tiles)))
    return report
