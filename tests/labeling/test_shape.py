"""The board's shape from a session's views (labeling.shape.estimate_shape) against a known bulge: exact
projections of the bent board's corners from random camera poses, with noise that grows with the view's steepness
and a few corners found a pixel off, as the ChArUco detector finds foreshortened ones in steep views."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from xray6d.calibration.camera import CameraModel
from xray6d.calibration.charuco import load_board
from xray6d.calibration.frames import make_transform, transform_from_rvec
from xray6d.calibration.rotations import matrix_to_rodrigues, rodrigues_to_matrix
from xray6d.labeling.shape import estimate_shape
from tests.calibration.calib_sessions import FIXTURES

BOARD = load_board(FIXTURES / "boards" / "charuco_11x9_25mm.yaml")
K_CAM = np.array([[1050.0, 0, 641.3], [0, 1050.0, 509.2], [0, 0, 1]])
DIST = np.array([-0.12, 0.05, 0.0004, -0.0003, 0.0])
CAMERA = CameraModel(K_CAM, DIST, (1280, 1024))
CENTRE = np.array(BOARD.size_mm) / 2


def _height(xy: np.ndarray) -> np.ndarray:
    """z (mm, board frame, into the board) of a 0.8 mm bulge of ~300 mm wavelength."""
    return -0.8 * np.cos(2 * np.pi * (xy[..., 0] / 290 + 0.15)) * np.cos(2 * np.pi * (xy[..., 1] / 330 - 0.2))


def _views(seed: int):
    """Views (ids, distorted px, flat-board PnP pose) of the bent board from 40 poses 0-70 deg from its normal,
    the corners within 30 mm of the board's centre hidden (the instrument), with noise 0.03 px per coordinate over
    cos(tilt); and each view's tilt (rad)."""
    rng = np.random.default_rng(seed)
    P = BOARD.corners_board.copy()
    P[:, 2] = _height(P[:, :2])
    hidden = np.hypot(*(P[:, :2] - CENTRE).T) < 30
    views, tilts = [], []
    while len(views) < 40:
        tilt = np.radians(rng.uniform(0, 70))
        R = rodrigues_to_matrix([tilt, 0.0, 0.0]) @ rodrigues_to_matrix([0.0, 0.0, rng.uniform(-np.pi, np.pi)])
        t = np.array([rng.uniform(-20, 20), rng.uniform(-20, 20), rng.uniform(450, 550)]) - R @ np.r_[CENTRE, 0.0]
        uv = cv2.projectPoints(P, matrix_to_rodrigues(R), t, K_CAM, DIST)[0].reshape(-1, 2)
        inside = (uv[:, 0] > 5) & (uv[:, 0] < 1275) & (uv[:, 1] > 5) & (uv[:, 1] < 1019) & ~hidden
        ids = np.flatnonzero(inside)
        if len(ids) < 30:
            continue
        views.append(_view(ids, uv[ids] + rng.normal(0, 0.03 / np.cos(tilt), (len(ids), 2))))
        tilts.append(tilt)
    return views, np.array(tilts), P


def _view(ids: np.ndarray, uv: np.ndarray):
    ok, rvec, tvec = cv2.solvePnP(BOARD.corners_board[ids], uv, K_CAM, DIST, flags=cv2.SOLVEPNP_SQPNP)
    return ids, uv, transform_from_rvec(rvec, tvec)


def _with_outliers(views, tilts: np.ndarray, seed: int):
    """The same views with 1.5 % of all observations, drawn among those of the views steeper than 55 deg, moved
    0.4-1.3 px in a random direction (each such view's flat-board pose found again)."""
    rng = np.random.default_rng(seed + 1000)
    steep = [k for k, t in enumerate(tilts) if t > np.radians(55)]
    obs = [(k, j) for k in steep for j in range(len(views[k][0]))]
    n_bad = int(round(0.015 * sum(len(v[0]) for v in views)))
    out = [(ids, uv.copy(), T) for ids, uv, T in views]
    for i in rng.choice(len(obs), min(n_bad, len(obs)), replace=False):
        k, j = obs[i]
        ang = rng.uniform(0, 2 * np.pi)
        out[k][1][j] += rng.uniform(0.4, 1.3) * np.array([np.cos(ang), np.sin(ang)])
    return [_view(ids, uv) if k in steep else (ids, uv, T) for k, (ids, uv, T) in enumerate(out)]


def _errors(shape, P):
    """(heights' error (seen corners,) mm with the best-fit plane taken off as the estimate takes it, their
    predicted 1-sigma, the slope's error at the board's centre in deg)."""
    w = np.asarray(shape.corner_w)
    seen = w > 0
    A = np.c_[np.ones(len(P)), P[:, :2]]
    sw = np.sqrt(w[seen])
    plane = np.linalg.lstsq(A[seen] * sw[:, None], P[seen, 2] * sw, rcond=None)[0]
    truth = P[:, 2] - A @ plane
    err = np.asarray(shape.corner_z)[seen] - truth[seen]
    exact = type(shape)(shape.corner_xy, tuple(np.where(seen, truth, 0.0)), shape.corner_w)
    slope = np.degrees(np.linalg.norm(np.subtract(shape.slope(*CENTRE), exact.slope(*CENTRE))))
    return err, np.asarray(shape.corner_sd)[seen], slope


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_a_few_corners_found_off_in_steep_views_do_not_bend_the_shape(seed):
    """With 1.5 % of the observations, in the steep views, a pixel off, the heights are as good as from the same
    views without them (RMS within 1.3x, and under 8 um; 0.99-1.02x and 4.9-6.0 um measured), the slope at the
    centre within 0.012 deg of what exact heights give, and each height's predicted 1-sigma is its error's size
    (RMS ratio 0.6-1.5). Least squares over all observations alike, as before 2026-12-24, gave 1.9-2.9x the heights'
    error here."""
    clean, tilts, P = _views(seed)
    dirty = _with_outliers(clean, tilts, seed)
    e_clean, _, _ = _errors(estimate_shape(clean, BOARD, CAMERA), P)
    e, sd, slope = _errors(estimate_shape(dirty, BOARD, CAMERA), P)
    rms, rms_clean = np.sqrt(np.mean(e ** 2)), np.sqrt(np.mean(e_clean ** 2))
    assert rms < 1.3 * rms_clean and rms < 0.008, (rms, rms_clean)
    assert slope < 0.012, slope
    ratio = np.sqrt(np.mean((e / sd) ** 2))
    assert 0.6 < ratio < 1.5, ratio
