"""The labels' error bars (labeling.uncertainty, labeling.shape.rest_uncertainty, calibration.intrinsics'
covariance) against Monte Carlo: draw each input's error from its stated covariance, label again, and compare the
spread of the labels with the spread predicted to first order."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from xray6d.calibration.camera import CameraModel
from xray6d.calibration.charuco import load_board
from xray6d.calibration.frames import make_transform, transform_points
from xray6d.calibration.intrinsics import intrinsics_covariance
from xray6d.calibration.rotations import matrix_to_rodrigues, rodrigues_to_matrix
from xray6d.labeling.board import BoardDetector, Gates, board_pose
from xray6d.labeling.shape import BoardShape
from xray6d.labeling.uncertainty import InputCovariance, label_sigma, pose_delta
from tests.calibration.calib_sessions import FIXTURES

BOARD = load_board(FIXTURES / "boards" / "charuco_11x9_25mm.yaml")
K_CAM = np.array([[1050.0, 0, 641.3], [0, 1050.0, 509.2], [0, 0, 1]])
DIST = np.array([-0.12, 0.05, 0.0004, -0.0003, 0.0])
CUBE = np.array([[x, y, z] for x in (-12.5, 12.5) for y in (-12.5, 12.5) for z in (-12.5, 12.5)])
KEYPOINTS = np.vstack([[0.0, 0.0, 0.0], CUBE])


def _scene(seed: int):
    """A board 380-520 mm from the camera, tilted 15-35 deg, the cube resting on its centre; the lab's camera
    mounting; SID 1000-1200 mm and an X-ray K of 0.3-0.5 mm pixels."""
    rng = np.random.default_rng(seed)
    tilt = np.radians(rng.uniform(15, 35)) * rng.choice([-1, 1])
    R = rodrigues_to_matrix([tilt, np.radians(rng.uniform(-10, 10)), np.radians(rng.uniform(-180, 180))])
    centre = np.r_[np.array(BOARD.size_mm) / 2, 0.0]
    T_cb = make_transform(R, [rng.uniform(-30, 30), rng.uniform(-30, 30), rng.uniform(380, 520)] - R @ centre)
    T_dc = make_transform(rodrigues_to_matrix(np.radians([-151.0, 0.6, -0.4])), [3.0, -190.0, -25.0])
    sid = rng.uniform(1000, 1200)
    f = sid / rng.uniform(0.3, 0.5)
    T_sd = make_transform(np.eye(3), [0, 0, sid])
    T_bo = make_transform(np.eye(3), centre + [0, 0, -12.5])
    return T_cb, T_dc, T_sd, T_bo, np.array([[f, 0, 479.5], [0, f, 370.5], [0, 0, 1]])


K_FISH = np.array([[700.0, 0, 641.3], [0, 700.0, 509.2], [0, 0, 1]])
DIST_FISH = np.array([0.03, -0.012, 0.002, -0.0004])


@pytest.mark.parametrize("seed, lens", [(0, "pinhole"), (1, "pinhole"), (2, "pinhole"), (0, "fisheye"),
                                        (1, "fisheye")])
def test_first_order_error_bars_match_monte_carlo(seed, lens):
    """Every source at once: the corners' noise, the camera's intrinsics (with the dome solved through the same
    camera), the print scale and the dome. Per pose component the label's spread over 400 draws matches the
    predicted 1-sigma within 15 %, and so do the ADD and keypoint 1-sigma; on a pinhole camera and on a fisheye,
    whose board poses are solved through its pinhole-equivalent pixels."""
    T_cb, T_dc, T_sd, T_bo, Kx = _scene(seed)
    rng = np.random.default_rng(100 + seed)
    K0, dist0 = (K_CAM, DIST) if lens == "pinhole" else (K_FISH, DIST_FISH)
    cam = CameraModel(K0, dist0, (1280, 1024), lens)
    obj = BOARD.corners_board
    sigma_px = 0.12
    n = cam.n_intrinsics
    sd_c = (np.array([0.4, 0.4, 0.5, 0.5, 2e-3, 8e-3, 5e-5, 5e-5, 1e-2]) if lens == "pinhole" else
            np.array([0.4, 0.4, 0.5, 0.5, 2e-3, 4e-3, 2e-3, 5e-4]))
    corr = np.eye(n)
    corr[0, 1] = corr[1, 0] = 0.95  # fx with fy, as a real calibration has them
    corr[4, 5] = corr[5, 4] = -0.9
    cov_c = corr * np.outer(sd_c, sd_c)
    D = rng.normal(0, 1e-4, (6, n))  # the dome's answer to the camera's error
    D[3:, :4] = rng.normal(0, 0.05, (3, 4))
    cov_d = np.diag(np.r_[np.radians([0.004, 0.006, 0.003]) ** 2, np.array([0.02, 0.03, 0.015]) ** 2])
    sd_s = (1e-4, 2e-4)
    inputs = InputCovariance(cov_c, cov_d, sd_s, False, D)
    img0 = cam.project_from(T_cb, obj)
    # The board poses and their residual RMS come from labeling's own solver, as label project has them.
    detector = BoardDetector(BOARD, cam)
    ids = np.arange(len(obj))
    r_dc = matrix_to_rodrigues(T_dc[:3, :3])
    deltas, disp, kp, rms = [], [], [], []
    for _ in range(400):
        e_c = rng.multivariate_normal(np.zeros(n), cov_c)
        e_d = rng.multivariate_normal(np.zeros(6), cov_d)
        e_s = rng.normal(0, sd_s)
        # The truth: a camera off by e_c, a print off by e_s; the label assumes the calibrated values.
        true_cam = CameraModel(K0 + np.array([[e_c[0], 0, e_c[2]], [0, e_c[1], e_c[3]], [0, 0, 0]]), dist0 + e_c[4:],
                               (1280, 1024), lens)
        true_obj = obj * np.r_[1 + e_s[0], 1 + e_s[1], 1.0]
        T_bo_true = T_bo.copy()
        T_bo_true[:2, 3] *= 1 + e_s
        img = true_cam.project_from(T_cb, true_obj) + rng.normal(0, sigma_px, img0.shape)
        bp = board_pose(None, detector, [], Gates(), detected=(ids, img))
        assert bp.status == "ok" and bp.corners_used == len(obj), bp.status
        T_label_cb = bp.T_cam_from_board
        rms.append(bp.rms_px)
        x_dc = np.r_[r_dc, T_dc[:3, 3]] + e_d - D @ e_c  # the dome calibrated through the same wrong camera
        T_label_dc = make_transform(rodrigues_to_matrix(x_dc[:3]), x_dc[3:])
        T_label = T_sd @ T_label_dc @ T_label_cb @ T_bo
        T_true = T_sd @ T_dc @ T_cb @ T_bo_true
        deltas.append(pose_delta(T_label, T_true))
        disp.append(np.mean(np.sum((transform_points(T_label, CUBE) - transform_points(T_true, CUBE)) ** 2, 1)))
        kp.append(np.mean(np.sum((_px(Kx, T_label) - _px(Kx, T_true)) ** 2, 1)))
    pred = label_sigma(T_sd, T_dc, T_cb, T_bo, obj, img0, cam, float(np.sqrt(np.mean(np.square(rms)))), inputs,
                       (1.0, 1.0), Kx, CUBE, KEYPOINTS)
    emp = np.std(deltas, axis=0)
    predicted = np.sqrt(np.diag(pred.cov))
    np.testing.assert_allclose(emp / predicted, 1.0, atol=0.15, err_msg=f"empirical {emp}, predicted {predicted}")
    assert abs(np.sqrt(np.mean(disp)) / pred.add_mm - 1) < 0.15, (np.sqrt(np.mean(disp)), pred.add_mm)
    assert abs(np.sqrt(np.mean(kp)) / pred.kp_px - 1) < 0.15, (np.sqrt(np.mean(kp)), pred.kp_px)
    assert set(pred.by_source) == {"view", "camera", "board", "dome"}
    assert pred.add_mm ** 2 == pytest.approx(sum(v ** 2 for v in pred.by_source.values()), rel=0.2)


def _px(K, T):
    P = transform_points(T, KEYPOINTS) @ K.T
    return P[:, :2] / P[:, 2:]


def test_an_exact_input_adds_nothing_and_the_prior_is_left_out_of_the_gate():
    T_cb, T_dc, T_sd, T_bo, Kx = _scene(5)
    cam = CameraModel(K_CAM, DIST, (1280, 1024))
    obj = BOARD.corners_board
    img = cam.project_from(T_cb, obj)
    plain = label_sigma(T_sd, T_dc, T_cb, T_bo, obj, img, cam, 0.1, InputCovariance(), (1.0, 1.0), Kx, CUBE,
                        KEYPOINTS)
    assert set(plain.by_source) == {"view"}
    prior = label_sigma(T_sd, T_dc, T_cb, T_bo, obj, img, cam, 0.1, InputCovariance(board=(0.003, 0.003),
                                                                                      board_prior=True),
                        (1.0, 1.0), Kx, CUBE, KEYPOINTS)
    # A print off by 0.3 % puts a board 450 mm away ~1.3 mm deeper: the error bar says so ...
    assert prior.add_mm > 0.5 and prior.by_source["board"] > 10 * prior.by_source["view"]
    # ... and the gate, which must tell frames apart, looks at the rest.
    assert prior.gated_add_mm(True) == pytest.approx(plain.add_mm, rel=1e-6)


@pytest.mark.parametrize("seed", [0, 1])
def test_intrinsics_covariance_is_opencvs_on_its_diagonal_and_predicts_the_spread(seed):
    """The Schur-complement covariance of (fx, fy, cx, cy, k1, k2, p1, p2, k3): its diagonal is
    calibrateCameraExtended's; over 60 noisy calibrations of the same views the focal length and principal point
    spread as it predicts (within 30 %, the spread of 60 draws) and fx, fy are as correlated as it says."""
    rng = np.random.default_rng(seed)
    grid = np.array([[x, y, 0.0] for x in range(0, 200, 20) for y in range(0, 160, 20)], np.float64)
    poses = []
    for _ in range(14):
        R = rodrigues_to_matrix(np.radians(rng.uniform(-35, 35, 3)) * [1, 1, 0.3])
        poses.append((matrix_to_rodrigues(R), np.array([rng.uniform(-120, -60), rng.uniform(-100, -60),
                                                         rng.uniform(380, 520)])))
    clean = [cv2.projectPoints(grid, r, t, K_CAM, DIST)[0].reshape(-1, 2) for r, t in poses]
    fits = []
    for k in range(61):
        img = [c + rng.normal(0, 0.1, c.shape) for c in clean]
        rms, K, dist, rv, tv, std, _, _ = cv2.calibrateCameraExtended(
            [grid.astype(np.float32)] * len(img), [i.astype(np.float32) for i in img], (1280, 1024), None, None,
            criteria=(cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 200, 1e-12))
        if k == 0:
            cov = intrinsics_covariance([grid] * len(img), img, rv, tv, K, dist)
            np.testing.assert_allclose(np.sqrt(np.diag(cov)), np.asarray(std).ravel()[:9], rtol=1e-3)
        else:
            fits.append([K[0, 0], K[1, 1], K[0, 2], K[1, 2]])
    fits = np.array(fits)
    emp = fits.std(0)
    np.testing.assert_allclose(emp / np.sqrt(np.diag(cov))[:4], 1.0, atol=0.3)
    rho = cov[0, 1] / np.sqrt(cov[0, 0] * cov[1, 1])
    assert abs(np.corrcoef(fits[:, 0], fits[:, 1])[0, 1] - rho) < 0.15


def test_the_rest_uncertainty_measures_the_hole_under_the_instrument():
    """A board with a known bulge, its corner heights measured with 0.006 mm noise and the four corners under the
    instrument never seen: the height and slope interpolated over the hole are off by what the hiding-elsewhere
    estimate says (RMS over 40 noise draws within a factor 1.4 of its median; 0.85-1.02 measured)."""
    xy = BOARD.corners_board[:, :2]
    centre = np.array(BOARD.size_mm) / 2

    def surface(p):
        return 0.4 * np.cos(2 * np.pi * (p[..., 0] / 330 + 0.2)) * np.cos(2 * np.pi * (p[..., 1] / 410 - 0.1))

    def grad(p, eps=1e-4):
        return np.array([(surface(p + [eps, 0]) - surface(p - [eps, 0])) / (2 * eps),
                         (surface(p + [0, eps]) - surface(p - [0, eps])) / (2 * eps)])

    hidden = np.hypot(*(xy - centre).T) < 20
    assert hidden.sum() == 4
    rng = np.random.default_rng(3)
    errs, sds = [], []
    for _ in range(40):
        z = surface(xy) + rng.normal(0, 0.006, len(xy))
        shape = BoardShape(tuple(map(tuple, xy)), tuple(np.where(hidden, 0.0, z)), tuple(np.where(hidden, 0.0, 1.0)),
                           corner_sd=tuple(np.where(hidden, 0.0, 0.006)))
        # Heights are relative to their best-fit plane in the estimate; both sides here share the same frame.
        est = np.r_[shape.z(*centre), shape.slope(*centre)]
        errs.append(est - np.r_[surface(centre), grad(centre)])
        sds.append(shape.rest_uncertainty(*centre))
    rms, sd = np.sqrt(np.mean(np.square(errs), 0)), np.median(sds, 0)
    assert np.all(sd > 0)
    ratio = rms / sd
    assert np.all((ratio > 1 / 1.4) & (ratio < 1.4)), (rms, sd)


@settings(max_examples=60, deadline=None)
@given(st.lists(st.floats(-1.0, 1.0), min_size=3, max_size=3), st.floats(0.0, 3.1),
       st.lists(st.floats(-500.0, 500.0), min_size=3, max_size=3), st.integers(0, 2 ** 31 - 1))
def test_pose_delta_is_the_rotation_vector_and_translation_applied(axis, angle, t, seed):
    """pose_delta(T_a, T_b) = (r, dt) exactly when R_a = exp(r) R_b and t_a = t_b + dt, for any angle below pi
    and down to the 1e-6 rad steps the error bars differentiate with."""
    a = np.asarray(axis)
    if np.linalg.norm(a) < 1e-3:
        return
    r = a / np.linalg.norm(a) * angle
    rng = np.random.default_rng(seed)
    T_b = make_transform(rodrigues_to_matrix(rng.normal(size=3)), rng.normal(0, 100, 3))
    T_a = make_transform(rodrigues_to_matrix(r) @ T_b[:3, :3], T_b[:3, 3] + t)
    np.testing.assert_allclose(pose_delta(T_a, T_b), np.r_[r, t], atol=1e-9)
    tiny = r / max(angle, 1e-12) * 1e-6
    T_c = make_transform(rodrigues_to_matrix(tiny) @ T_b[:3, :3], T_b[:3, 3])
    np.testing.assert_allclose(pose_delta(T_c, T_b)[:3], tiny, rtol=1e-6, atol=1e-13)
