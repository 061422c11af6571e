"""Pose metrics (DESIGN §9, paper § Evaluation Criteria): per-frame errors, BOP's MSSD and MSPD, the results table.

Poses are ``T_src_from_obj`` (4, 4) in mm; model points (N, 3) in mm in ``obj``; K (3, 3) pixels.
"""

from __future__ import annotations

import numpy as np

from xray6d.calibration.frames import transform_points
from xray6d.calibration.instrument import Symmetry
# The errors between two poses of one object are geometry, shared with labeling's report against truth; they are
# named here too, as the metrics of this module.
from xray6d.calibration.pose_error import add, add_s, proj_2d, rotation_error_deg  # noqa: F401
from xray6d.calibration.xray import project

THRESHOLDS = (("add_0.1d", 0.1), ("add_0.05d", 0.05), ("add_0.02d", 0.02))


def mssd_mspd(points: np.ndarray, K: np.ndarray, T_gt: np.ndarray, T_pred: np.ndarray,
              syms: np.ndarray) -> tuple[float, float]:
    """BOP's Maximum Symmetry-aware Surface Distance (mm) and Maximum Symmetry-aware Projection Distance (px):
    the largest vertex displacement, minimised over the object's symmetries ``syms`` (S, 3, 3)."""
    pred = transform_points(T_pred, points)
    uv_pred = project(K, None, pred)
    best_s, best_p = np.inf, np.inf
    for S in syms:
        gt = points @ (T_gt[:3, :3] @ S).T + T_gt[:3, 3]
        best_s = min(best_s, float(np.linalg.norm(pred - gt, axis=1).max()))
        best_p = min(best_p, float(np.linalg.norm(uv_pred - project(K, None, gt), axis=1).max()))
    return best_s, best_p


def bop_diameter(points: np.ndarray) -> float:
    """The object's diameter as BOP's models_info has it: the largest distance between two of its vertices (mm);
    the hull's vertices (:func:`extreme_points`) are enough."""
    from scipy.spatial.distance import pdist

    return float(pdist(points).max())


#: BOP's thresholds: MSSD at 0.05..0.5 of the object diameter, MSPD at 5..50 px for a 640 px wide image.
BOP_MSSD_FRACTIONS = np.arange(0.05, 0.501, 0.05)
BOP_MSPD_PX = np.arange(5.0, 50.1, 5.0)


def extreme_points(points: np.ndarray) -> np.ndarray:
    """The vertices of the points' convex hull. A vertex displacement ``|(R1 - R2) x + t1 - t2|`` is convex in x, so
    its maximum over the mesh (MSSD) is attained on them; for MSPD's projected displacement it is the standard
    approximation (exact up to the perspective's curvature across the object)."""
    from scipy.spatial import ConvexHull

    return points[ConvexHull(points).vertices] if len(points) > 4 else points


def frame_errors(points: np.ndarray, K: np.ndarray, T_gt: np.ndarray, T_pred: np.ndarray | None,
                 symmetry: Symmetry = Symmetry(), image_width: int | None = None,
                 syms: np.ndarray | None = None, extreme: np.ndarray | None = None) -> dict:
    """Per-frame errors; a missing prediction (``T_pred`` None) has infinite errors and fails every threshold.

    ``symmetry``: the object's (:class:`xray6d.calibration.instrument.Symmetry`): ADD-S for any, the angle of a
    continuous one's axis. With ``image_width``, also BOP's ``mssd_mm`` and ``mspd_px640`` (MSPD scaled to a 640 px
    wide image, as BOP normalises its thresholds), over ``syms`` (default ``symmetry.rotations()``) and the hull
    vertices ``extreme`` (default :func:`extreme_points`)."""
    if T_pred is None:
        inf = float("inf")
        out = {"detected": False, "add_mm": inf, "proj_px": inf, "trans_mm": inf, "rot_deg": inf,
               "depth_pct": float("nan")}
        if image_width is not None:
            out.update(mssd_mm=inf, mspd_px640=inf)
        return out
    axis = symmetry.continuous_axis
    dist = add_s(points, T_gt, T_pred) if symmetry.symmetric else add(points, T_gt, T_pred)
    out = {"detected": True, "add_mm": dist, "proj_px": proj_2d(points, K, T_gt, T_pred),
           "trans_mm": float(np.linalg.norm(T_gt[:3, 3] - T_pred[:3, 3])),
           "rot_deg": rotation_error_deg(T_gt[:3, :3], T_pred[:3, :3], axis),
           "depth_pct": depth_error_pct(T_gt, T_pred)}
    if image_width is not None:
        syms = symmetry.rotations() if syms is None else syms
        s, p = mssd_mspd(extreme_points(points) if extreme is None else extreme, K, T_gt, T_pred, syms)
        out.update(mssd_mm=s, mspd_px640=p * 640.0 / image_width)
    return out


def depth_error_pct(T_gt: np.ndarray, T_pred: np.ndarray) -> float:
    """The predicted object's distance from the source (the frame's origin) against the true one, signed, % of the
    true: what a single X-ray reads least well, from the object's size alone. A median of it well away from zero
    over a split is a bias shared by its frames, which no averaging of views removes."""
    true = float(np.linalg.norm(T_gt[:3, 3]))
    return 100.0 * (float(np.linalg.norm(T_pred[:3, 3])) - true) / true


def summarise(rows: list[dict], diameter_mm: float, symmetric: bool, bop_diameter_mm: float | None = None) -> dict:
    """The paper's X-ray results table for one object: accuracies (%) at 0.1d, 0.05d, 0.02d and 1 mm, 2D
    projection at 5 px, translation and angle error mean and std over detected frames, and frame counts; with the
    keypoint error in the source image (``kp_px``: mean over the 9, ``centre_px``: the centroid) when rows have it.
    Rows with BOP's errors add ``ar_mssd`` and ``ar_mspd`` (%), recall averaged over BOP's thresholds, MSSD's
    relative to ``bop_diameter_mm`` (the largest vertex distance, as models_info has it)."""
    n = len(rows)
    d = np.array([r["add_mm"] for r in rows], dtype=float)
    px = np.array([r["proj_px"] for r in rows], dtype=float)
    det = [r for r in rows if r["detected"]]
    out = {"metric": "ADD-S" if symmetric else "ADD", "diameter_mm": diameter_mm, "frames": n,
           "detected": len(det)}
    for key, f in THRESHOLDS:
        out[key] = 100.0 * float(np.mean(d < f * diameter_mm)) if n else 0.0
    out["add_1mm"] = 100.0 * float(np.mean(d < 1.0)) if n else 0.0
    out["proj_5px"] = 100.0 * float(np.mean(px < 5.0)) if n else 0.0
    if n and all("mssd_mm" in r for r in rows):
        e = np.array([r["mssd_mm"] for r in rows], dtype=float)
        p = np.array([r["mspd_px640"] for r in rows], dtype=float)
        dia = bop_diameter_mm or diameter_mm
        out["ar_mssd"] = 100.0 * float(np.mean([np.mean(e < f * dia) for f in BOP_MSSD_FRACTIONS]))
        out["ar_mspd"] = 100.0 * float(np.mean([np.mean(p < t) for t in BOP_MSPD_PX]))
    for key in ("trans_mm", "rot_deg", "add_mm", "kp_px", "centre_px", "mssd_mm", "mspd_px640"):
        v = np.array([r[key] for r in det if key in r], dtype=float)
        out[f"{key}_mean"] = float(v.mean()) if len(v) else float("nan")
        out[f"{key}_std"] = float(v.std()) if len(v) else float("nan")
    # Medians: a pose metres off (a wrong start) would set a mean.
    z = np.array([r["depth_pct"] for r in det if "depth_pct" in r], dtype=float)
    z = z[np.isfinite(z)]
    out["depth_pct_median"] = float(np.median(z)) if len(z) else float("nan")
    out["depth_abs_pct_median"] = float(np.median(np.abs(z))) if len(z) else float("nan")
    return out


def fitness(summary: dict, key: str = "add_0.1d") -> float:
    """What `best.pt` is chosen by: ADD(-S) at 0.1d (``key``: ``add_0.1d_view`` for a whole-frame stage, which
    can learn only what its view shows); ties (all at 0 % early in training, say) broken by the mean distance
    relative to d, through log1p so that it never saturates and never outweighs one frame of accuracy (<= 1.5e-3
    for any finite mean; one frame of 10 000 is 1e-2)."""
    mean = summary.get("add_mm_mean", float("nan"))
    tie = 15.0 if not np.isfinite(mean) else min(float(np.log1p(mean / summary["diameter_mm"])), 15.0)
    return summary.get(key, summary["add_0.1d"]) - 1e-4 * tie
