"""``calibrate camera`` and ``calibrate dome`` against the simulator's truth (``truth/rig.json``), at default noise
and with every noise knob at zero, and one test per class of bad input."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
import yaml
from typer.testing import CliRunner

from xray6d.calibration.cli import app
from xray6d.calibration.rotations import matrix_to_rodrigues, rotation_angle_between
from tests.calibration.calib_sessions import FIXTURES, acquire

runner = CliRunner()


def _invoke(*args):
    return runner.invoke(app, [str(a) for a in args])


def _camera_errors(cam, truth):
    K, Kt = np.array(cam["K"]), np.array(truth["camera"]["K"])
    focal = max(abs(K[0, 0] / Kt[0, 0] - 1), abs(K[1, 1] / Kt[1, 1] - 1))
    pp = float(np.hypot(K[0, 2] - Kt[0, 2], K[1, 2] - Kt[1, 2]))
    return focal, pp


def _dome_errors(dome, truth):
    T, Tt = np.array(dome["T_det_from_cam"]), np.array(truth["T_det_from_cam"])
    return (float(np.linalg.norm(T[:3, 3] - Tt[:3, 3])),
            float(np.degrees(rotation_angle_between(Tt[:3, :3], T[:3, :3]))))


def test_camera_calibration_meets_the_targets_at_default_noise(calibrated):
    cam, _, truth = calibrated["default"]
    focal, pp = _camera_errors(cam, truth)
    assert focal < 5e-4 and pp < 0.3 and cam["rms_px"] <= 0.1
    assert cam["image_size"] == truth["camera"]["image_size"] and len(cam["views_used"]) >= 20
    assert set(cam["std"]) >= {"fx", "fy", "cx", "cy", "k1"} and all(v > 0 for v in cam["std"].values())
    cov = np.array(cam["cov"])  # (9, 9), whose diagonal is the std OpenCV reports
    names = ("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2", "k3")
    np.testing.assert_allclose(np.sqrt(np.diag(cov)), [cam["std"][k] for k in names], rtol=2e-3)
    sd = np.sqrt(np.diag(cov))
    assert np.allclose(cov, cov.T, rtol=1e-5, atol=0) and np.all(np.linalg.eigvalsh(cov / np.outer(sd, sd)) > -1e-6)


def test_camera_calibration_is_tighter_without_noise(calibrated):
    focal, pp = _camera_errors(*calibrated["zero"][::2])
    assert focal < 2e-4 and pp < 0.1
    assert calibrated["zero"][0]["rms_px"] < calibrated["default"][0]["rms_px"]


def test_dome_calibration_against_truth(calibrated):
    # Measured (bench/calibrate.py): 0.041 mm / 0.008 deg at default noise, 0.029 mm / 0.004 deg with every knob at
    # zero (the floor is the CBCT's 0.5 mm voxels); the bounds leave room for other seeds.
    for noise, (mm, deg) in {"default": (0.1, 0.02), "zero": (0.06, 0.01)}.items():
        _, dome, truth = calibrated[noise]
        dt, dr = _dome_errors(dome, truth)
        assert dt < mm and dr < deg, (noise, dt, dr)
        assert dome["residual_mm"] < 0.3 and len(dome["views_used"]) >= 10 and dome["cylinders"] == 10


def test_dome_covariance_and_its_answer_to_the_camera(sessions, calibrated, tmp_path):
    """dome.yaml's covariance (6, 6) is a covariance and its std_mm / std_deg are its diagonal; d_intrinsics says how
    the result moves with the camera: calibrate dome again with fx and fy 0.5 px larger in camera.yaml, and the
    result moves as predicted (within 25 %, and by more than it would by chance: the move is >10x the step's
    rounding)."""
    root, s = sessions
    cam, dome, _ = calibrated["default"]
    cov = np.array(dome["cov"])
    assert cov.shape == (6, 6) and np.allclose(cov, cov.T) and np.all(np.linalg.eigvalsh(cov) > 0)
    np.testing.assert_allclose(np.sqrt(np.diag(cov))[3:], dome["std_mm"], rtol=1e-3)
    np.testing.assert_allclose(np.degrees(np.sqrt(np.diag(cov))[:3]), dome["std_deg"], rtol=1e-3)
    D = np.array(dome["d_intrinsics"])
    assert D.shape == (6, 9)
    K = np.array(cam["K"])
    K[0, 0] += 0.5
    K[1, 1] += 0.5
    (tmp_path / "camera.yaml").write_text(yaml.safe_dump({**cam, "K": K.tolist()}))
    r = _invoke("dome", s["default", "calib_dome"], "--camera", tmp_path / "camera.yaml", "--out", tmp_path / "d.yaml")
    assert r.exit_code == 0, r.output
    T0, T1 = np.array(dome["T_det_from_cam"]), np.array(yaml.safe_load((tmp_path / "d.yaml").read_text())
                                                        ["T_det_from_cam"])
    moved = np.r_[matrix_to_rodrigues(T1[:3, :3]) - matrix_to_rodrigues(T0[:3, :3]), T1[:3, 3] - T0[:3, 3]]
    predicted = D[:, 0] * 0.5 + D[:, 1] * 0.5
    assert np.linalg.norm(moved[3:]) > 0.02, moved
    assert np.linalg.norm(moved[3:] - predicted[3:]) < 0.25 * np.linalg.norm(predicted[3:]), (moved, predicted)


def test_ct_series_passes_dciodvfy(sessions):
    import subprocess

    if shutil.which("dciodvfy") is None:
        pytest.skip("dciodvfy (dicom3tools) is not installed")
    _, s = sessions
    f = sorted((s["default", "calib_dome"] / "ct").glob("*.dcm"))[100]
    out = subprocess.run(["dciodvfy", str(f)], capture_output=True, text=True)
    errors = [ln for ln in (out.stdout + out.stderr).splitlines() if "Error" in ln]
    assert not errors, errors


def test_cylinders_are_found_at_their_true_ends(sessions):
    from xray6d.calibration.ct import read_ct_series
    from xray6d.calibration.dome import fit_dome_ct, segment_cylinders
    from xray6d.calibration.frames import transform_points
    from xray6d.calibration.targets import load_target

    _, s = sessions
    folder = s["default", "calib_dome"]
    dome = load_target(FIXTURES / "targets" / "dome.yaml")
    vol = read_ct_series(folder / "ct")
    cyl = segment_cylinders(vol, dome.spec)
    truth = json.loads((folder / "truth" / "cbct.json").read_text())
    true_ends = transform_points(np.array(truth["T_iso_from_obj"][0]), dome.geometry.ends)
    found = transform_points(vol.T_iso_from_patient, cyl.ends)
    d = np.linalg.norm(found[:, None] - true_ends[None], axis=2).min(1)
    assert len(found) == 10 and np.all(d < 0.1), d
    assert np.allclose(cyl.lengths_mm, dome.spec.cylinder_length_mm, atol=0.15)
    # the dome file's geometry fitted to the voxels: the ends within a few micrometres, several times nearer
    fit = fit_dome_ct(vol, dome.spec, cyl)
    d_fit = np.linalg.norm(transform_points(vol.T_iso_from_patient, fit.ends)[:, None] - true_ends[None], axis=2).min(1)
    assert np.sqrt(np.mean(d_fit ** 2)) < 0.01 and np.sqrt(np.mean(d_fit ** 2)) < 0.5 * np.sqrt(np.mean(d ** 2)), \
        (d_fit, d)
    assert np.allclose(fit.lengths_mm, cyl.lengths_mm) and fit.fit["moved_mm"] < 0.05
    # the CT's own noise is what is left (the default lab's CBCT: 20 HU)
    assert 15 < fit.fit["rms_hu"] < 30 and 0.2 < fit.fit["blur_mm"] < 0.8


def test_a_dome_file_that_is_not_the_scanned_dome_is_refused(sessions):
    from xray6d.calibration.ct import read_ct_series
    from xray6d.calibration.dome import fit_dome_ct, segment_cylinders
    from xray6d.calibration.intrinsics import CalibrationError
    from xray6d.calibration.targets import load_target

    _, s = sessions
    vol = read_ct_series(s["default", "calib_dome"] / "ct")
    dome = load_target(FIXTURES / "targets" / "dome.yaml")
    cyl = segment_cylinders(vol, dome.spec)
    layout = [list(c) for c in dome.spec.cylinders]
    layout[3][1] += 40.0  # one cylinder elsewhere: no rotation puts all ten axes on the file's
    other = dome.spec.model_copy(update={"cylinders": [tuple(c) for c in layout]})
    with pytest.raises(CalibrationError, match="do not match the dome file's layout"):
        fit_dome_ct(vol, other, cyl)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_correspondences_are_found_without_order(seed):
    from xray6d.calibration.dome import match_view
    from xray6d.calibration.frames import make_transform, transform_points
    from xray6d.calibration.rotations import euler_to_matrix
    from xray6d.calibration.targets import load_target

    rng = np.random.default_rng(seed)
    g = load_target(FIXTURES / "targets" / "dome.yaml").geometry
    R = euler_to_matrix(np.radians([180 + rng.uniform(-30, 30), rng.uniform(-30, 30), rng.uniform(0, 360)]), "xyz")
    T = make_transform(R, [rng.uniform(-20, 20), rng.uniform(-20, 20), 400.0])
    P = transform_points(T, g.ends)
    vis = np.einsum("ij,ij->i", -P / np.linalg.norm(P, axis=1, keepdims=True), g.axes @ R.T) > 0.2
    obs = P[vis, :2] / P[vis, 2:]
    perm = rng.permutation(len(obs))
    clutter = rng.uniform(obs.min(0), obs.max(0), (2, 2))
    m = match_view("v", np.vstack([obs[perm], clutter]), g.ends, g.axes, 1050.0)
    assert m.status == "used"
    truth_idx = np.flatnonzero(vis)[perm]
    assert all(truth_idx[o] == i for i, o in zip(m.model, [np.flatnonzero((np.vstack([obs[perm], clutter]) ==
                                                                           x).all(1))[0] for x in m.obs]))
    assert np.allclose(m.T_cam_from_iso, T, atol=1e-6)


def test_too_few_views_exits_2_and_writes_nothing(sessions, tmp_path):
    _, s = sessions
    r = _invoke("camera", s["default", "calib_camera"], "--out", tmp_path / "camera.yaml", "--min-views", "60")
    assert r.exit_code == 2 and "usable views" in r.output and not any(tmp_path.iterdir())


def test_a_grid_never_found_exits_2(sessions, tmp_path):
    _, s = sessions
    r = _invoke("camera", s["default", "calib_dome"], "--out", tmp_path / "camera.yaml")
    assert r.exit_code == 2 and "not a circle plate" in r.output and not any(tmp_path.iterdir())
    r = _invoke("camera", s["default", "calib_dome"], "--out", tmp_path / "camera.yaml", "--target", "charuco",
                "--min-views", "30")
    assert r.exit_code == 2 and "usable views" in r.output and not any(tmp_path.iterdir())


def test_camera_yaml_of_another_image_size_exits_2(sessions, calibrated, tmp_path):
    root, s = sessions
    cam = yaml.safe_load((root / "default-cal" / "camera.yaml").read_text())
    cam["image_size"] = [640, 512]
    (tmp_path / "small.yaml").write_text(yaml.safe_dump(cam))
    r = _invoke("dome", s["default", "calib_dome"], "--camera", tmp_path / "small.yaml", "--out", tmp_path / "d.yaml")
    assert r.exit_code == 2 and "image_size" in r.output and not (tmp_path / "d.yaml").exists()


def test_a_volume_without_cylinders_exits_2(sessions, calibrated, tmp_path):
    import pydicom

    root, s = sessions
    session = tmp_path / "s"
    shutil.copytree(s["default", "calib_dome"], session)
    for f in (session / "ct").glob("*.dcm"):
        ds = pydicom.dcmread(f)
        ds.PixelData = np.full((ds.Rows, ds.Columns), -960, np.int16).tobytes()
        ds.save_as(f)
    r = _invoke("dome", session, "--camera", root / "default-cal" / "camera.yaml", "--out", tmp_path / "d.yaml")
    assert r.exit_code == 2 and "found 0 cylinder" in r.output and not (tmp_path / "d.yaml").exists()


def test_a_missing_slice_or_changed_spacing_is_refused(sessions, tmp_path):
    import pydicom

    from xray6d.calibration.ct import CtSeriesError, read_ct_series

    _, s = sessions
    files = sorted((s["default", "calib_dome"] / "ct").glob("*.dcm"))
    gap = tmp_path / "gap"
    gap.mkdir()
    for f in files[:40] + files[41:60]:
        shutil.copy(f, gap)
    with pytest.raises(CtSeriesError, match="slice missing"):
        read_ct_series(gap)
    odd = tmp_path / "odd"
    odd.mkdir()
    for f in files[:20]:
        shutil.copy(f, odd)
    ds = pydicom.dcmread(odd / files[7].name)
    ds.PixelSpacing = ["0.6", "0.6"]
    ds.save_as(odd / files[7].name)
    with pytest.raises(CtSeriesError, match="PixelSpacing"):
        read_ct_series(odd)


def test_ambiguous_or_too_few_correspondences_exit_2(sessions, calibrated, tmp_path):
    root, s = sessions
    session = tmp_path / "s"
    shutil.copytree(s["default", "calib_dome"], session)
    import cv2

    for f in (session / "optical").glob("*.png"):
        cv2.imwrite(str(f), np.full((1024, 1280), 40, np.uint8))  # the dome's ends are not seen anywhere
    r = _invoke("dome", session, "--camera", root / "default-cal" / "camera.yaml", "--out", tmp_path / "d.yaml")
    assert r.exit_code == 2 and "could be matched" in r.output and not (tmp_path / "d.yaml").exists()


def test_disk_bias_is_the_offset_of_the_area_centroid():
    """A tilted disk's image centroid, found by rasterising it densely, against disk_bias."""
    import cv2

    from xray6d.calibration.intrinsics import disk_bias

    K = np.array([[1050.0, 0, 640], [0, 1050.0, 512], [0, 0, 1]])
    dist = np.array([-0.12, 0.05, 0.0004, -0.0003, 0.0])
    n = np.array([[0.3, -0.5, -0.8]])
    n /= np.linalg.norm(n)
    c = np.array([[60.0, -40.0, 380.0]])
    # dense samples over the disk, projected: their mean is the area centroid up to the image's area distortion,
    # which over a 12-px disk is second order; compare against a fine polygon of the rim instead
    b = disk_bias(c, n, 2.0, np.zeros(3), np.zeros(3), K, dist, samples=4096)
    b_coarse = disk_bias(c, n, 2.0, np.zeros(3), np.zeros(3), K, dist, samples=96)
    u = np.cross(n[0], [1.0, 0, 0])
    u /= np.linalg.norm(u)
    v = np.cross(n[0], u)
    r, a = np.meshgrid(np.sqrt(np.linspace(0, 1, 400)[1:]) * 2.0, np.linspace(0, 2 * np.pi, 800, endpoint=False))
    pts = c[0] + (r * np.cos(a))[..., None] * u + (r * np.sin(a))[..., None] * v
    uv = cv2.projectPoints(pts.reshape(-1, 3), np.zeros(3), np.zeros(3), K, dist)[0].reshape(-1, 2)
    centre = cv2.projectPoints(c, np.zeros(3), np.zeros(3), K, dist)[0].reshape(2)
    # Jacobian-weighted mean of the samples = the image-area centroid
    J = np.abs(np.linalg.det(np.stack([np.gradient(uv.reshape(800, 399, 2)[..., k], axis=ax)
                                       for k in (0, 1) for ax in (0, 1)], -1).reshape(800, 399, 2, 2))).ravel()
    area_centroid = (uv * J[:, None]).sum(0) / J.sum()
    assert np.linalg.norm(b[0] - (area_centroid - centre)) < 2e-3
    assert np.linalg.norm(b[0] - b_coarse[0]) < 1e-3 and 0.01 < np.linalg.norm(b[0]) < 0.5


def test_a_truncated_view_is_named_and_recorded_and_temporaries_of_a_killed_run_are_cleaned(sessions, calibrated,
                                                                                            tmp_path):
    """A cut-short optical PNG is one line naming the file (not libpng's anonymous 'Read Error'), and the view is
    recorded as unreadable in camera.yaml, dome.yaml and board.yaml; what killed runs left beside the outputs (atomic writes'
    temporaries, the plot's too) is gone after the next run."""
    root, s = sessions
    out = tmp_path / "cal"
    out.mkdir()
    stale = [out / ".camera.yaml.0a1b2c3d.tmp", out / ".camera_residuals.png.0a1b2c3d.tmp",
             out / ".dome.yaml.deadbeef.tmp"]
    for f in stale:
        f.write_bytes(b"")
    keep = out / ".notes.txt.0a1b2c3d.tmp"  # another file's temporary is not this command's to remove
    keep.write_bytes(b"")
    for name, args, target in (("calib_camera", ("camera",), "camera.yaml"),
                               ("calib_dome", ("dome", "--camera", root / "default-cal" / "camera.yaml"),
                                "dome.yaml"),
                               ("calib_board", ("board", "--camera", root / "default-cal" / "camera.yaml"),
                                "board.yaml")):
        session = tmp_path / name
        shutil.copytree(s["default", name], session)
        views = sorted((session / "optical").glob("*.png"))
        cut = views[1]
        cut.write_bytes(cut.read_bytes()[: cut.stat().st_size // 2])
        r = _invoke(args[0], session, *args[1:], "--out", out / target)
        assert r.exit_code == 0, r.output
        assert str(cut) in r.output and "truncated PNG" in r.output and "libpng" not in r.output
        saved = yaml.safe_load((out / target).read_text())
        frame = cut.stem
        listed = saved["measured"]["unreadable"] if name == "calib_board" else saved["per_view"]
        assert any(v["view"] == frame and v["status"] == "unreadable" for v in listed), listed
    assert not any(f.exists() for f in stale) and keep.exists()
    assert (out / "camera_residuals.png").stat().st_size > 0


@pytest.mark.parametrize("sx, sy, flatness", [(1.001, 1.004, 0.8), (0.997, 1.003, 0.5)])
def test_the_boards_print_scale_per_axis_from_table_moves(sessions, calibrated, tmp_path, sx, sy, flatness):
    """A print stretched differently along x and y, on a bulging board: calibrate board measures each scale to
    0.02 % from the table's read-back, with a 1-sigma that covers its error, never from the simulator's knob."""
    from xray6d.hardware.sim.knobs import load_knobs, plan_with_knobs

    root, _ = sessions
    knobs = load_knobs(FIXTURES / "sim" / "default.yaml")
    knobs = knobs.model_copy(update={"board": knobs.board.model_copy(update={
        "print_scale": sx, "print_scale_y": sy, "flatness_mm": flatness, "flatness_seed": 3})})
    session = acquire(plan_with_knobs("calib_board", tmp_path / "lab", knobs), tmp_path / "s")
    out = tmp_path / "board.yaml"
    r = _invoke("board", session, "--camera", root / "default-cal" / "camera.yaml", "--out", out)
    assert r.exit_code == 0, r.output
    b = yaml.safe_load(out.read_text())
    for got, true, std in ((b["scale_x"], sx, b["measured"]["std"][0]), (b["scale_y"], sy, b["measured"]["std"][1])):
        assert abs(got - true) < 2e-4 and abs(got - true) < 4 * std + 2e-5, (got, true, std)
    assert b["name"] == "charuco-11x9-25mm" and b["square_mm"] == 25.0  # the file's geometry, its print measured
    assert b["measured"]["views"] >= 50 and "print scale x" in r.output


def test_calibrate_board_refuses_a_moving_c_arm_and_too_little_travel(sessions, calibrated, tmp_path):
    root, s = sessions
    cam = root / "default-cal" / "camera.yaml"
    r = _invoke("board", s["default", "calib_dome"], "--camera", cam, "--out", tmp_path / "b.yaml")
    assert r.exit_code == 2 and "the C-arm moved" in r.output and not (tmp_path / "b.yaml").exists()
    session = tmp_path / "few"
    shutil.copytree(s["default", "calib_board"], session)
    journal = session / "frames.jsonl"
    journal.write_text("".join(journal.read_text().splitlines(keepends=True)[:4]))
    r = _invoke("board", session, "--camera", cam, "--out", tmp_path / "b.yaml")
    assert r.exit_code == 2 and "at least 6 are needed" in r.output and not (tmp_path / "b.yaml").exists()
