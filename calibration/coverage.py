"""Where a camera calibration has points, and how well its model is known across the image (``camera.yaml``'s
``coverage``).

A lens model fitted to points in the middle of the image extrapolates into the corners: the distortion polynomial is
then as good as its highest coefficients' luck, and a board corner imaged there is placed wrongly by pixels. Two
measures, both from what the calibration itself has (no truth):

- **points**: the image is cut into cells (32 across, as many down as keep them square); the share of cells that hold
  a used point, and which of the four corner regions (each 10 % of the width by 10 % of the height) hold none;
- **predicted uncertainty**: at every 16th pixel, the 1-sigma displacement of where the model puts that pixel's ray,
  from the intrinsics' covariance (``camera.yaml`` ``cov``): ``sqrt(trace(J C Jᵀ))`` with J the derivative of the
  projected pixel by (fx, fy, cx, cy, the coefficients) at a fixed ray. Inside the points it is a few hundredths of a
  pixel; where the model extrapolates, it grows.
"""

from __future__ import annotations

import numpy as np

from xray6d.calibration.camera import CameraModel, project_with_jacobian

CORNERS = ("top-left", "top-right", "bottom-left", "bottom-right")

#: A calibration is reported as not covering the image when fewer cells than this hold points (the generated plan
#: fills 84-91 % of them: the circles are sparse; the bundled one 18-28 %), when a corner region
#: holds none, or when its predicted 1-sigma exceeds ``SIGMA_LIMIT_PX`` anywhere.
COVERAGE_LIMIT = 0.7
SIGMA_LIMIT_PX = 0.1


def cells_for(size: tuple[int, int], across: int = 32) -> tuple[int, int]:
    """(cells across, cells down) for an image ``size`` (w, h): ``across`` columns of square-ish cells."""
    w, h = size
    return across, max(1, int(round(across * h / w)))


def cell_grid(mask: np.ndarray, cells: tuple[int, int]) -> np.ndarray:
    """(down, across) bool: does each cell of the (h, w) ``mask`` hold any nonzero pixel."""
    h, w = mask.shape
    nx, ny = cells
    ys = np.linspace(0, h, ny + 1).astype(int)
    xs = np.linspace(0, w, nx + 1).astype(int)
    return np.array([[mask[ys[j]:ys[j + 1], xs[i]:xs[i + 1]].any() for i in range(nx)] for j in range(ny)])


def corner_regions(size: tuple[int, int]) -> list[tuple[slice, slice]]:
    """(rows, cols) slices of the four corner regions, in :data:`CORNERS` order: 10 % of the width by 10 % of the
    height each."""
    w, h = size
    cw, ch = max(1, w // 10), max(1, h // 10)
    return [(slice(0, ch), slice(0, cw)), (slice(0, ch), slice(w - cw, w)),
            (slice(h - ch, h), slice(0, cw)), (slice(h - ch, h), slice(w - cw, w))]


def predicted_sigma(K: np.ndarray, dist: np.ndarray, cov: np.ndarray, size: tuple[int, int],
                    step: int = 16, lens: str = "pinhole") -> tuple[np.ndarray, np.ndarray]:
    """(pixels (M, 2), 1-sigma displacement (M,) px) at every ``step``-th pixel of the image: how far, at one
    sigma of the intrinsics' covariance ``cov`` ((4 + n, 4 + n) over fx, fy, cx, cy and the n coefficients of
    ``dist``), the model may put that pixel's ray."""
    w, h = size
    u, v = np.meshgrid(np.arange(0, w, step, dtype=np.float64), np.arange(0, h, step, dtype=np.float64))
    uv = np.stack([u.ravel(), v.ravel()], 1)
    camera = CameraModel(K, dist, size, lens)
    xy = camera.undistort_points(uv)
    _, _, Jc = project_with_jacobian(np.c_[xy, np.ones(len(xy))], np.zeros(3), np.zeros(3), K, camera.dist_full,
                                      lens)
    n = cov.shape[0]
    Jc = Jc[:, :n].reshape(-1, 2, n)
    var = np.einsum("mij,jk,mik->m", Jc, cov, Jc)
    return uv, np.sqrt(np.maximum(var, 0.0))


def coverage_report(image_points: list[np.ndarray], size: tuple[int, int], K: np.ndarray, dist: np.ndarray,
                    cov: np.ndarray | None, lens: str = "pinhole") -> dict:
    """``camera.yaml``'s ``coverage``: ``image`` (share of cells with a used point), ``cells`` [across, down],
    ``corners_uncovered`` (names from :data:`CORNERS`), ``sigma_px`` (``median``, ``p99``, ``max`` of the predicted
    1-sigma displacement and ``at``, the pixel of the max), ``covered`` (False when any limit above is broken) and
    ``advice`` (one line saying what to do, or absent). ``image_points``: (N, 2) px per used view."""
    w, h = size
    cells = cells_for(size)
    mask = np.zeros((h, w), np.uint8)
    for p in image_points:
        q = np.round(np.asarray(p, np.float64).reshape(-1, 2)).astype(int)
        q = q[(q[:, 0] >= 0) & (q[:, 0] < w) & (q[:, 1] >= 0) & (q[:, 1] < h)]
        mask[q[:, 1], q[:, 0]] = 1
    share = float(cell_grid(mask, cells).mean())
    uncovered = [name for name, r in zip(CORNERS, corner_regions(size)) if not mask[r].any()]
    out = {"image": round(share, 4), "cells": list(cells), "corners_uncovered": uncovered}
    sig_max = 0.0
    if cov is not None:
        uv, s = predicted_sigma(K, dist, cov, size, lens=lens)
        i = int(np.argmax(s))
        sig_max = float(s[i])
        out["sigma_px"] = {"median": round(float(np.median(s)), 4), "p99": round(float(np.percentile(s, 99)), 4),
                           "max": round(sig_max, 4), "at": [int(uv[i, 0]), int(uv[i, 1])]}
    problems = []
    if share < COVERAGE_LIMIT:
        problems.append(f"points in {100 * share:.0f} % of the image")
    if uncovered:
        problems.append(f"none in the {', '.join(uncovered)} corner{'s' if len(uncovered) > 1 else ''}")
    if sig_max > SIGMA_LIMIT_PX:
        at = out["sigma_px"]["at"]
        problems.append(f"the model is uncertain by up to {sig_max:.2g} px (1 sigma, at {at[0]}, {at[1]})")
    out["covered"] = not problems
    if problems:
        out["advice"] = ("; ".join(problems) + ": labels whose board corners fall where the model extrapolates are "
                         "worse; acquire a plate plan made for this camera (acquire camera-plan --lab LAB) and "
                         "calibrate again")
    return out
