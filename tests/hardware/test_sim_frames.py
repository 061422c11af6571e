"""Simulated frames against the simulator's own ground truth, validated by real tools (dciodvfy, ChArUco)."""

import shutil
import subprocess

import cv2
import numpy as np
import pydicom
import pytest
from pydicom.uid import generate_uid

from xray6d.calibration.frames import Pose
from xray6d.calibration.rotations import rotation_angle_between
from xray6d.calibration.xray import xray_from_dicom
from xray6d.hardware.sim.dicom import build_xa_dataset, write_atomic
from xray6d.hardware.state import RigState
from xray6d.hardware.sim.lab import Placement, SimulatedLab
from xray6d.calibration.placement import resting_on_board
from xray6d.hardware.sim.scenes import random_state
from tests.conftest import FIXTURES


def _write_frame(tmp_path, lab, f, name="f.dcm"):
    ds = build_xa_dataset(f.xray_pixels, f.xray, f.reported.to_dict(), source_isocenter_mm=lab.carm.source_isocenter_mm,
                          study_uid=generate_uid(), series_uid=generate_uid(), instance_number=1)
    return write_atomic(ds, tmp_path / name)


@pytest.fixture(scope="module")
def quiet_lab(lab):
    return SimulatedLab.from_file(FIXTURES / "lab" / "default.yaml", knobs=lab.knobs.noiseless())


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_cube_footprint_in_dicom_matches_projected_box(tmp_path, quiet_lab, cube, seed):
    rng = np.random.default_rng(seed)
    side = ["+z", "-x", "+y", "-z"][seed]
    pl = Placement(cube, resting_on_board(cube, quiet_lab.board, side, rng.uniform(-180, 180)))
    f = quiet_lab.frame(random_state(quiet_lab.carm, rng), [pl], rng)
    path = _write_frame(tmp_path, quiet_lab, f)
    ds = pydicom.dcmread(path)
    xray = xray_from_dicom(ds, path)
    assert np.array_equal(xray.K, f.xray.K)
    air = ds.pixel_array[0, 0]
    dark = np.argwhere(ds.pixel_array < air)  # (row, col) of every attenuated pixel
    uv = xray.project(f.T_src_from_obj[0] @ cube.corners)
    # Pixel centres inside the projected bbox (columns, rows). Nothing outside it may darken; inside, only the
    # thinnest sliver at a silhouette vertex (under one stored count of attenuation) may stay at the air value.
    box = np.array([np.ceil(uv.min(axis=0)), np.floor(uv.max(axis=0))])
    got = np.array([dark.min(axis=0)[::-1], dark.max(axis=0)[::-1]])
    assert np.all(got[0] >= box[0]) and np.all(got[1] <= box[1])
    assert np.abs(got - box).max() <= 1


def test_every_written_dicom_passes_dciodvfy(tmp_path, lab, cube, screw):
    if shutil.which("dciodvfy") is None:
        pytest.fail("dciodvfy (Debian package dicom3tools) is required; .ci/run installs it")
    rng = np.random.default_rng(5)
    for i, obj in enumerate([cube, screw]):
        f = lab.frame(random_state(lab.carm, rng), [Placement(obj, resting_on_board(obj, lab.board))], rng)
        path = _write_frame(tmp_path, lab, f, f"{i}.dcm")
        out = subprocess.run(["dciodvfy", str(path)], capture_output=True, text=True)
        text = out.stdout + out.stderr
        assert "XAImage" in text
        assert [line for line in text.splitlines() if "Error" in line] == []


def test_charuco_detection_recovers_true_board_pose(lab):
    """OpenCV 5's CharucoDetector on rendered frames, default optical noise, a board flat and printed to scale (the
    print's errors have their own test below): pose within 0.2 mm and 0.05 degrees."""
    from xray6d.hardware.sim.knobs import BoardKnobs

    lab = SimulatedLab.from_file(FIXTURES / "lab" / "default.yaml",
                                 knobs=lab.knobs.model_copy(update={"board": BoardKnobs()}))
    det = cv2.aruco.CharucoDetector(lab.board.cv_board)
    states = np.random.default_rng(11)  # the views, apart from the frames' noise
    n_ok = 0
    for k in range(8):
        st = random_state(lab.carm, states, rotation_deg=30.0)
        f = lab.frame(st, [], np.random.default_rng(100 + k))
        corners, ids, _, _ = det.detectBoard(f.optical)
        assert ids is not None and len(ids) >= 20
        obj, img = lab.board.cv_board.matchImagePoints(corners, ids)
        ok, rvec, tvec = cv2.solvePnP(obj, img, lab.camera.K, lab.camera.dist, flags=cv2.SOLVEPNP_SQPNP)
        ok, rvec, tvec = cv2.solvePnP(obj, img, lab.camera.K, lab.camera.dist, rvec, tvec, useExtrinsicGuess=True,
                                      flags=cv2.SOLVEPNP_ITERATIVE)
        est = Pose.from_rvec_tvec(rvec.ravel(), tvec.ravel(), "cam", "board")
        true = f.T_cam_from_board
        assert np.linalg.norm(est.t - true.t) < 0.2
        assert np.degrees(rotation_angle_between(est.R, true.R)) < 0.05
        # Corners themselves are sub-pixel: compare with the true projection. (Over 24 views at this noise the
        # median is 0.02-0.10 px, the steepest views highest, with OpenCV's noise and the simulator's alike.)
        proj = lab.camera.project_from(true.matrix, lab.board.corners_board[ids])
        assert np.median(np.linalg.norm(corners - proj, axis=1)) < 0.15
        n_ok += 1
    assert n_ok == 8


def test_truth_chain_is_consistent(lab, cube):
    """T_src_from_obj = T_src_from_det(SID) @ T_det_from_cam @ T_cam_from_board @ T_board_from_obj (DESIGN §2)."""
    rng = np.random.default_rng(3)
    pl = Placement(cube, resting_on_board(cube, lab.board, "+x", 30.0))
    f = lab.frame(random_state(lab.carm, rng), [pl], rng)
    # T_board_from_obj as the object really lies: placed by the print, resting on its bulge
    T_board_from_obj = lab.physical(pl)
    chain = f.xray.T_src_from_det @ lab.T_det_from_cam @ f.T_cam_from_board @ T_board_from_obj
    assert np.allclose(chain.matrix, f.T_src_from_obj[0].matrix, atol=1e-9)
    # The same pose built independently of the lab's own poses(): the C-arm model at the true state, the table, the
    # fixture. (The chain above shares T_det_from_cam with how T_cam_from_board was made; this one shares nothing.)
    t = f.true
    T_src_from_iso = lab.carm.T_iso_from_src(t.rx, t.ry, t.rz).inverse()
    direct = T_src_from_iso @ lab.carm.T_iso_from_table(t.tx, t.ty, t.tz) @ lab.T_table_from_board @ T_board_from_obj
    assert np.allclose(direct.matrix, f.T_src_from_obj[0].matrix, atol=1e-9)
    # And the rendered X-ray agrees: the cube's shadow covers where K puts its corners (their convex hull).
    import cv2

    P = f.T_src_from_obj[0].matrix @ np.c_[cube.corners, np.ones(len(cube.corners))].T
    uv = ((f.xray.K @ P[:3]) / P[2]).T[:, :2]
    hull = np.zeros(f.xray_pixels.shape, np.uint8)
    cv2.fillConvexPoly(hull, cv2.convexHull(np.round(uv * 16).astype(np.int32)), 1, cv2.LINE_AA, 4)
    shadow = cv2.medianBlur(f.xray_pixels, 5) < np.median(f.xray_pixels) - 40  # well clear of the noise
    iou = (shadow & (hull > 0)).sum() / (shadow | (hull > 0)).sum()
    assert iou > 0.93, iou  # 0.946 here; the hull moved by 4 px gives 0.910 (the cube's thin edges fall under -40)
    # As planned, the cube rests on a flat board: its lowest corner touches z = 0 and all of it lies above.
    z = (pl.T_board_from_obj @ cube.corners)[:, 2]
    assert np.isclose(z.max(), 0.0) and np.isclose(z.min(), -30.0)


def test_knobs_set_to_zero_give_deterministic_exact_states(quiet_lab, lab):
    rng = np.random.default_rng(0)
    st = RigState(rx=10, ry=-5, rz=3, sid=1000, fov=250, tx=1, ty=2, tz=690)
    f = quiet_lab.frame(st, [], rng)
    assert f.true == f.reported
    assert all(np.isclose(getattr(f.true, k), getattr(st, k), rtol=1e-12, atol=0) for k in st.to_dict())
    g = lab.frame(st, [], np.random.default_rng(0))
    assert g.true != st and abs(g.true.rx - st.rx) < 0.5
    # Same seed, same frame: the noise is reproducible.
    h = lab.frame(st, [], np.random.default_rng(0))
    assert np.array_equal(g.optical, h.optical) and np.array_equal(g.xray_pixels, h.xray_pixels)


def test_out_of_range_state_is_refused(lab):
    with pytest.raises(ValueError, match="sid=2000 is outside"):
        lab.frame(RigState(sid=2000), [], np.random.default_rng(0))


def test_phantom_adds_anatomy_to_the_xray_only(lab, screw):
    rng_a, rng_b = np.random.default_rng(4), np.random.default_rng(4)
    st = RigState(sid=1100, fov=400)
    pl = [Placement(screw, resting_on_board(screw, lab.board, "+z"))]
    from xray6d.calibration.frames import make_transform

    w, h = lab.board.size_mm
    ph = Pose(make_transform(np.diag([1.0, -1.0, -1.0]), [w / 2, h / 2, 1.0]), "board", "phantom")
    plain = lab.frame(st, pl, rng_a)
    with_spine = lab.frame(st, pl, rng_b, phantom=ph)
    assert with_spine.xray_pixels.mean() < plain.xray_pixels.mean() - 100
    assert np.array_equal(plain.optical, with_spine.optical)


@pytest.mark.parametrize("scale, scale_y, flatness", [(1.004, None, 0.0), (1.002, None, 0.5), (1.001, 1.005, 0.0)])
def test_a_printed_bulging_board_is_seen_where_its_corners_physically_are(lab, scale, scale_y, flatness):
    """The board printed at ``scale`` (``scale_y`` along y where the printer stretches one axis) and bulging by up
    to ``flatness`` mm: ChArUco corners detected in the rendered frame lie where the physical corners project, not
    where a flat, to-scale board's would."""
    from xray6d.hardware.sim.knobs import BoardKnobs

    knobs = lab.knobs.noiseless().model_copy(update={"board": BoardKnobs(print_scale=scale, print_scale_y=scale_y,
                                                                         flatness_mm=flatness)})
    bent = SimulatedLab.from_file(FIXTURES / "lab" / "default.yaml", knobs=knobs)
    rng = np.random.default_rng(5)
    state = RigState(rx=25.0, ry=-20.0, rz=10.0, sid=1100.0, fov=300.0, tx=10.0, ty=-5.0, tz=690.0)
    true, xray = bent.representable_state(state)
    _, T_cb = bent.poses(true, xray)
    img = bent.optical_at(true, xray, [], rng)
    det = cv2.aruco.CharucoDetector(bent.board.cv_board)
    corners, ids, _, _ = det.detectBoard(img)
    ids = ids.ravel()
    P = bent.board.corners_board[ids].copy()
    P[:, :2] *= (scale, scale if scale_y is None else scale_y)
    P[:, 2] = -bent.surface.height(P[:, 0], P[:, 1])
    err = np.linalg.norm(bent.camera.project_from(T_cb.matrix, P) - corners.reshape(-1, 2), axis=1)
    flat = np.linalg.norm(bent.camera.project_from(T_cb.matrix, bent.board.corners_board[ids])
                          - corners.reshape(-1, 2), axis=1)
    assert len(ids) > 60 and np.median(err) < 0.05 and np.median(flat) > 5 * np.median(err)


def test_an_object_rests_on_the_bulge(lab, cube):
    """Lifted by the surface height under it and tilted with the surface: its bottom face lies on the surface."""
    from xray6d.calibration.frames import transform_points
    from xray6d.hardware.sim.knobs import BoardKnobs

    knobs = lab.knobs.noiseless().model_copy(update={"board": BoardKnobs(flatness_mm=0.5, flatness_seed=3)})
    bent = SimulatedLab.from_file(FIXTURES / "lab" / "default.yaml", knobs=knobs)
    nominal = resting_on_board(cube, bent.board, "+z", 20.0, (30.0, -20.0))
    T = bent.physical(Placement(cube, nominal)).matrix
    bottom = transform_points(T, np.array([[0.0, 0.0, -15.0]]))[0]  # "+z" up: the obj's -z face lies on the board
    x, y = bottom[:2]
    assert abs(bottom[2] + bent.surface.height(x, y)) < 0.01
    gx, gy = bent.surface.gradient(x, y)
    n_surface = np.array([-gx, -gy, -1.0]) / np.sqrt(1 + gx * gx + gy * gy)
    up = T[:3, :3] @ np.array([0.0, 0.0, 1.0])
    assert np.degrees(np.arccos(np.clip(up @ n_surface, -1, 1))) < 0.01 and abs(gx) + abs(gy) > 1e-3
