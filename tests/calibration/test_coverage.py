"""Camera calibration across the whole image: the lens models, where the points are, and the model's predicted
uncertainty, against synthetic lenses whose every coefficient is known."""

import cv2
import numpy as np
import pytest

from xray6d.calibration.camera import CameraModel, project_points
from xray6d.calibration.coverage import coverage_report, predicted_sigma
from xray6d.calibration.intrinsics import CalibrationError, _check_radial, calibrate_views
from xray6d.calibration.rotations import rodrigues_to_matrix, matrix_to_rodrigues

SIZE = (1280, 1024)
K = np.array([[1050.0, 0, 641.3], [0, 1050.0, 509.2], [0, 0, 1]])
GRID = np.array([[x, y, 0.0] for x in range(0, 160, 10) for y in range(0, 120, 10)], np.float64)


def _views(dist, rng, reach: float, n: int = 24, noise: float = 0.05, lens: str = "pinhole", K=K):
    """Views of GRID at 450-550 mm, tilted up to 30 deg, their centres on a 6 x 5 lattice spanning ``reach`` of
    the image's half-size about its centre (1: the lattice's outer centres on the borders and corners), ``n`` in
    all (the lattice repeated with fresh tilts); points off the image are dropped."""
    obj, img = [], []
    centre = GRID.mean(0)
    lattice = [(a, b) for a in np.linspace(-1, 1, 6) for b in np.linspace(-1, 1, 5)]
    k = 0
    while len(obj) < n:
        a, b = lattice[k % len(lattice)]
        k += 1
        R = rodrigues_to_matrix(np.radians(rng.uniform(-30, 30, 3)) * [1, 1, 0.3])
        z = rng.uniform(450, 550)
        target = np.array([SIZE[0] / 2, SIZE[1] / 2]) * (1 + reach * np.array([a, b]))
        ray = (np.linalg.solve(K, [*target, 1.0]) if lens == "pinhole" else
               np.r_[CameraModel(K, dist, SIZE, lens).undistort_points(target[None])[0], 1.0])
        t = ray * z - R @ centre
        uv = project_points(GRID, matrix_to_rodrigues(R), t, K, np.asarray(dist, float), lens)
        keep = (uv[:, 0] >= 2) & (uv[:, 0] < SIZE[0] - 2) & (uv[:, 1] >= 2) & (uv[:, 1] < SIZE[1] - 2)
        if keep.sum() < 30:
            continue
        obj.append(GRID[keep])
        img.append(uv[keep] + rng.normal(0, noise, (int(keep.sum()), 2)))
    return obj, img


def _displacement(cal_K, cal_dist, dist_true, step=16, lens="pinhole", K_true=K):
    truth = CameraModel(K_true, dist_true, SIZE, lens)
    u, v = np.meshgrid(np.arange(0, SIZE[0], step, dtype=float), np.arange(0, SIZE[1], step, dtype=float))
    uv = np.stack([u.ravel(), v.ravel()], 1)
    xy = truth.undistort_points(uv)
    back = CameraModel(cal_K, cal_dist, SIZE, lens).project(np.c_[xy, np.ones(len(xy))])
    return np.linalg.norm(back - uv, axis=1)


STANDARD = [-0.12, 0.05, 0.0004, -0.0003, -0.01]


@pytest.mark.parametrize("model, dist", [
    ("standard", STANDARD),
    ("rational", [-0.2, 0.06, 0.0004, -0.0003, -0.01, 0.08, 0.01, 0.0]),
    ("thin-prism", [-0.12, 0.05, 0.0004, -0.0003, -0.01, 0, 0, 0, 0.002, -0.0004, -0.0015, 0.0003]),
    ("tilted", [-0.2, 0.06, 0.0004, -0.0003, -0.01, 0.08, 0.01, 0, 0, 0, 0, 0, 0.004, -0.003]),
    ("fisheye", [0.03, -0.012, 0.002, -0.0004]),
])
def test_each_lens_model_recovers_its_own_lens_over_the_whole_image(model, dist):
    """Views out to the image's borders: the model of the lens's own kind fits it to the noise, is off nowhere in
    the image by more than 3x its own predicted 1-sigma, and (pinhole lenses) says the image's corners are
    covered."""
    rng = np.random.default_rng(3)
    lens = "fisheye" if model == "fisheye" else "pinhole"
    # A fisheye: 105 deg across the image's width.
    K_true = np.array([[700.0, 0, 641.3], [0, 700.0, 509.2], [0, 0, 1]]) if lens == "fisheye" else K
    obj, img = _views(dist, rng, reach=1.0, n=30, noise=0.02, lens=lens, K=K_true)
    cal = calibrate_views([f"v{i}" for i in range(len(obj))], obj, img, SIZE, model=model)
    assert cal.dist.size == len(dist) and cal.cov.shape == (4 + len(dist),) * 2
    d = _displacement(cal.K, cal.dist, dist, lens=lens, K_true=K_true)
    _, sigma = predicted_sigma(cal.K, cal.dist, cal.cov, SIZE, lens=lens)
    assert d.max() < 3 * sigma.max(), f"{model}: up to {d.max():.3f} px off ({sigma.max():.3f})"
    assert cal.rms_px == pytest.approx(0.02 * np.sqrt(2), rel=0.2)  # OpenCV: the RMS of the 2-D residual
    if lens == "pinhole":
        # (These synthetic views reach a 105 deg fisheye's edges but not its corners; there the bound above holds
        # with the model's own, larger, predicted uncertainty.)
        assert not cal.coverage["corners_uncovered"] and cal.coverage["image"] > 0.85
    assert cal.to_dict()["model"] == model


def test_points_in_the_middle_only_are_reported_and_the_predicted_sigma_matches_the_spread():
    """Views only in the middle half of the image: coverage names all four corners and gives advice; the predicted
    1-sigma displacement grows towards the corners, and over 16 noisy calibrations the true displacement at the
    worst pixel spreads as it predicts (within a factor 1.6)."""
    rng = np.random.default_rng(5)
    obj, img0 = _views(STANDARD, rng, reach=0.35, n=16, noise=0.0)
    cal = calibrate_views([f"v{i}" for i in range(len(obj))], obj, [p + rng.normal(0, 0.05, p.shape) for p in img0],
                          SIZE)
    c = cal.coverage
    assert set(c["corners_uncovered"]) == {"top-left", "top-right", "bottom-left", "bottom-right"}
    assert not c["covered"] and "acquire camera-plan" in c["advice"]
    uv, s = predicted_sigma(cal.K, cal.dist, cal.cov, SIZE)
    centre = np.argmin(np.linalg.norm(uv - np.array(SIZE) / 2, axis=1))
    worst = int(np.argmax(s))
    assert s[worst] > 5 * s[centre]
    errs = []
    for _ in range(16):
        noisy = [p + rng.normal(0, 0.05, p.shape) for p in img0]
        k = calibrate_views([f"v{i}" for i in range(len(obj))], obj, noisy, SIZE)
        truth = CameraModel(K, STANDARD, SIZE)
        xy = truth.undistort_points(uv[worst][None])
        errs.append(CameraModel(k.K, k.dist, SIZE).project(np.c_[xy, [1.0]])[0] - uv[worst])
    rms = float(np.sqrt(np.mean(np.sum(np.square(errs), axis=1))))
    assert 1 / 1.6 < rms / s[worst] < 1.6, (rms, s[worst])


def test_a_rational_model_whose_denominator_vanishes_in_the_image_is_refused():
    """Seen on the bundled plate plan: k1 -1.85 over k4 -1.73 fits the points as well as the standard model, but its
    denominator is zero before the image's corners."""
    bad = np.array([-1.8494, 0.2233, 0.0004, -0.0003, -0.1188, -1.7295, -0.0338, -0.038])
    with pytest.raises(CalibrationError, match="degenerate: its denominator falls"):
        _check_radial(bad, K, SIZE, "rational")
    _check_radial(np.array(STANDARD), K, SIZE, "standard")
    # A wide lens's strong barrel is no fold: 1920x1080 at f 1000, k1 -0.3.
    _check_radial(np.array([-0.3, 0.12, 0.0005, -0.0004, -0.02]), np.array([[1000.0, 0, 962.5], [0, 1000, 538.1],
                                                                           [0, 0, 1]]), (1920, 1080), "standard")
    # A fisheye: theta (1 - 0.3 theta^2) peaks at 61 deg, before the corners of a 105 deg image (67 deg).
    K_f = np.array([[700.0, 0, 641.3], [0, 700.0, 509.2], [0, 0, 1]])
    with pytest.raises(CalibrationError, match="angle mapping folds back at 61 deg"):
        _check_radial(np.array([-0.3, 0.0, 0.0, 0.0]), K_f, SIZE, "fisheye")
    _check_radial(np.array([0.03, -0.012, 0.002, -0.0004]), K_f, SIZE, "fisheye")


def test_coverage_of_points_everywhere_is_whole():
    u, v = np.meshgrid(np.linspace(1, SIZE[0] - 2, 64), np.linspace(1, SIZE[1] - 2, 52))
    pts = [np.stack([u.ravel(), v.ravel()], 1)]
    c = coverage_report(pts, SIZE, K, np.array(STANDARD), None)
    assert c["image"] == 1.0 and c["corners_uncovered"] == [] and c["covered"] and "advice" not in c


def test_a_fisheye_camera_yaml_round_trips_and_its_pinhole_equivalent_pixels_are_the_rays(tmp_path):
    """camera.yaml of a fisheye calibration loads as a fisheye; OpenCV's pinhole solvers, given its
    :meth:`pnp_points` and :attr:`pnp_K_dist`, see each ray where a distortion-free pinhole of the same K would."""
    import yaml

    from xray6d.calibration.results import load_camera, read_camera_covariance

    rng = np.random.default_rng(7)
    K_f = np.array([[700.0, 0, 641.3], [0, 700.0, 509.2], [0, 0, 1]])
    dist = [0.03, -0.012, 0.002, -0.0004]
    obj, img = _views(dist, rng, reach=0.9, n=20, noise=0.02, lens="fisheye", K=K_f)
    cal = calibrate_views([f"v{i}" for i in range(len(obj))], obj, img, SIZE, model="fisheye")
    path = tmp_path / "camera.yaml"
    path.write_text(yaml.safe_dump(cal.to_dict()))
    cam = load_camera(path)
    assert cam.lens == "fisheye" and cam.dist.size == 4 and read_camera_covariance(path).shape == (8, 8)
    P = np.c_[rng.uniform(-300, 300, (50, 2)), rng.uniform(200, 400, 50)]
    uv = cam.project(P)
    K, d = cam.pnp_K_dist
    ideal = cv2.projectPoints(P, np.zeros(3), np.zeros(3), K, d)[0].reshape(-1, 2)
    np.testing.assert_allclose(cam.pnp_points(uv), ideal, atol=1e-6)
