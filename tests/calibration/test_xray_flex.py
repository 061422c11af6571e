"""The X-ray's real geometry (issue 31 §5): a detector of fixed, non-square pitch, a C-arm whose focal spot flexes
against the detector, ``calibrate xray`` measuring it from the dome's X-ray views, and ``label project`` using it.
Judged against the simulator's truth."""

import json
import shutil

import numpy as np
import pytest
import yaml
from hypothesis import given, settings
from hypothesis import strategies as st
from typer.testing import CliRunner

from tests.calibration.calib_sessions import FIXTURES, acquire, truth_calibration
from xray6d.calibration.carm import load_carm
from xray6d.calibration.dome import Cylinders
from xray6d.calibration.frames import invert_transform, transform_points
from xray6d.calibration.targets import DomeGeometry, load_target
from xray6d.calibration.xray import XrayProjection, xray_from_dicom
from xray6d.calibration.xray_flex import (CylinderSamples, XrayTable, cylinder_samples, fit_view, load_xray_table,
                                          measure_centroids, predicted_centroids, footprint_masks)
from xray6d.errors import ConfigError
from xray6d.hardware.sim.dicom import build_xa_dataset
from xray6d.hardware.sim.kinematics import source_offset_mm
from xray6d.hardware.sim.lab import Placement, SimulatedLab
from xray6d.hardware.state import RigState

REALISTIC = FIXTURES / "lab" / "realistic.yaml"


def _app():
    from xray6d.calibration.cli import app

    return app


# ------------------------------------------------------------------------------------------- fixed, non-square pitch

def test_a_fixed_pitch_panel_crops_with_the_fov_and_keeps_its_spacing():
    carm = load_carm(FIXTURES / "carm" / "flat_panel_ceiling.yaml")
    full = carm.xray_projection(1100.0, carm.panel_diagonal_mm)
    assert full.image_size == (1296, 1000) and full.pixel_spacing_mm == (0.296, 0.3)
    for fov in (156.0, 300.0, 484.0):
        x = carm.xray_projection(1000.0, fov)
        w, h = x.image_size
        assert w % 2 == 0 and h % 2 == 0 and x.pixel_spacing_mm == (0.296, 0.3)
        assert abs(np.hypot(w * 0.3, h * 0.296) - fov) < 1.0  # the read-out region's diagonal is the FOV
        np.testing.assert_allclose(x.principal_point_px, ((w - 1) / 2 + 4.0, (h - 1) / 2 - 3.0))
        np.testing.assert_allclose(np.diag(x.K)[:2], [1000.0 / 0.3, 1000.0 / 0.296])  # non-square: fx != fy


def test_a_fov_beyond_the_panel_names_the_field(tmp_path):
    data = yaml.safe_load((FIXTURES / "carm" / "flat_panel_ceiling.yaml").read_text())
    data["fov_diagonal_mm"]["max"] = 600.0
    (tmp_path / "c.yaml").write_text(yaml.safe_dump(data))
    with pytest.raises(ConfigError, match="fov_diagonal_mm.max"):
        load_carm(tmp_path / "c.yaml")


def test_the_header_of_a_non_square_cropped_frame_rebuilds_its_K_and_validates(tmp_path):
    import subprocess

    import pydicom
    from pydicom.uid import generate_uid

    lab = SimulatedLab.from_file(REALISTIC)
    f = lab.frame(RigState(rx=10, ry=-5, sid=1000, fov=250), [], np.random.default_rng(1))
    ds = build_xa_dataset(f.xray_pixels, f.xray, f.reported.to_dict(), source_isocenter_mm=750.0,
                          study_uid=generate_uid(), series_uid=generate_uid(), instance_number=1)
    ds.save_as(tmp_path / "x.dcm", enforce_file_format=True)
    back = xray_from_dicom(pydicom.dcmread(tmp_path / "x.dcm"))
    assert back.image_size == f.xray.image_size == (f.xray_pixels.shape[1], f.xray_pixels.shape[0])
    np.testing.assert_allclose(back.K, f.xray.K, rtol=1e-12)
    if shutil.which("dciodvfy") is None:
        pytest.fail("dciodvfy (Debian package dicom3tools) is required; .ci/run installs it")
    r = subprocess.run(["dciodvfy", str(tmp_path / "x.dcm")], capture_output=True, text=True)
    assert not [line for line in (r.stdout + r.stderr).splitlines() if line.startswith("Error")], r.stderr


# ------------------------------------------------------------------------------------------------------- flex

@settings(max_examples=60, deadline=None)
@given(st.tuples(*[st.floats(-5, 5)] * 3), st.floats(900, 1300), st.floats(0.1, 0.5), st.floats(0.1, 0.5),
       st.integers(0, 2 ** 31))
def test_a_source_offset_projects_where_the_ray_from_the_moved_source_meets_the_detector(d, sid, ps_row, ps_col,
                                                                                        seed):
    """K and T_src_from_det with ``source_offset_mm`` against the geometry itself: the ray from the focal spot,
    moved by the offset in the detector's axes, through each point meets the detector plane at the pixel the header's
    spacing and principal point give that place."""
    x = XrayProjection(sid, (ps_row, ps_col), (400.0, 300.0), (800, 600), source_offset_mm=d)
    P_det = np.random.default_rng(seed).uniform([-80, -80, -700], [80, 80, -150], (20, 3))  # between source, panel
    S = np.array([d[0], d[1], d[2] - sid])  # the focal spot in det
    t = -S[2] / (P_det[:, 2] - S[2])
    hit = S[:2] + t[:, None] * (P_det[:, :2] - S[:2])  # on z = 0, mm
    expected = np.c_[400.0 + hit[:, 0] / ps_col, 300.0 + hit[:, 1] / ps_row]
    got = x.project(transform_points(x.T_src_from_det.matrix, P_det))
    np.testing.assert_allclose(got, expected, atol=1e-8)


def test_flex_moves_the_focal_spot_against_the_detector_and_nothing_else():
    flexing = SimulatedLab.from_file(REALISTIC)
    rigid = SimulatedLab(flexing.carm, flexing.board, flexing.camera, flexing.T_det_from_cam,
                         flexing.T_table_from_board, flexing.knobs.model_copy(
                             update={"carm": flexing.knobs.carm.model_copy(update={"flex_mm": (0.0, 0.0, 0.0),
                                                                                    "flex_harmonic_mm": 0.0})}))
    rest = RigState(sid=1100, fov=300)
    assert not source_offset_mm(flexing.carm, flexing.knobs, rest).any()
    tilted = RigState(rx=35, ry=-40, rz=0, sid=1000, fov=300)
    d = source_offset_mm(flexing.carm, flexing.knobs, tilted)
    assert 1.0 < np.linalg.norm(d) < 5.0  # millimetres, as published C-arm calibrations see
    # a turn about the vertical does not change how gravity pulls on the arm
    np.testing.assert_allclose(source_offset_mm(flexing.carm, flexing.knobs, RigState(rx=35, ry=-40, rz=70)), d)
    true, xray = flexing.representable_state(tilted)
    (Ts, Tc), (Ts0, Tc0) = flexing.poses(true, xray), rigid.poses(true, xray)
    np.testing.assert_allclose(Tc.matrix, Tc0.matrix, atol=1e-12)  # the camera rides on the detector
    np.testing.assert_allclose(Ts.matrix[:3, :3], Ts0.matrix[:3, :3], atol=1e-12)
    np.testing.assert_allclose(Ts.matrix[:3, 3], Ts0.matrix[:3, 3] - d, atol=1e-9)
    K = flexing.true_projection(true, xray).K
    np.testing.assert_allclose(K[:2, 2] - xray.K[:2, 2], [d[0] / 0.3, d[1] / 0.296], rtol=1e-9)


@pytest.fixture(scope="module")
def dome_frame():
    """A flexing lab's X-ray of the dome at a tilted pose with the dome's true cylinders in the detector frame:
    (frame, header projection, true offset, cylinder samples in det)."""
    lab = SimulatedLab.from_file(REALISTIC)
    dome = load_target(FIXTURES / "targets" / "dome.yaml")
    T_board_from_dome = np.array([[1.0, 0, 0, 137.5], [0, -1.0, 0, 112.5], [0, 0, -1.0, 0], [0, 0, 0, 1]])
    from xray6d.calibration.frames import Pose

    pl = Placement(dome, Pose(T_board_from_dome, "board", "obj"))
    f = lab.frame(RigState(rx=-30, ry=40, rz=5, sid=1050, fov=300), [pl], np.random.default_rng(3))
    g = DomeGeometry.from_spec(dome.spec)
    cyl = Cylinders(np.asarray(g.ends), np.asarray(g.axes), np.full(len(g.ends), g.length_mm), np.asarray(g.ends))
    s = cylinder_samples(cyl, np.eye(4), dome.spec.cylinder_diameter_mm / 2)
    T = invert_transform(f.xray_true.T_src_from_det.matrix) @ f.T_src_from_obj[0].matrix
    det = CylinderSamples(transform_points(T, s.volume.reshape(-1, 3)).reshape(s.volume.shape),
                          transform_points(T, s.rims.reshape(-1, 3)).reshape(s.rims.shape))
    return f, f.xray, np.array(f.xray_true.source_offset_mm), det


def test_the_rendered_dome_lies_where_the_true_projection_puts_it_not_the_header(dome_frame):
    """The simulator renders with the flexed source, and the cylinders' measured centroids say so: against the
    line-integral centroid through the true projection within about a tenth of a pixel (noise; a cylinder whose end
    meets the cap's silhouette, where the background bends sharply, more), against the header's by pixels."""
    f, header, d, det = dome_frame
    obs, ok = measure_centroids(f.xray_pixels, footprint_masks(f.xray_true, det.rims, 5.0, f.xray_pixels.shape))
    assert ok.sum() >= 6
    true = np.linalg.norm(obs[ok] - predicted_centroids(f.xray_true, det.volume[ok]), axis=1)
    off = np.linalg.norm(obs[ok] - predicted_centroids(header, det.volume[ok]), axis=1)
    assert np.median(true) < 0.2 and np.median(off) > 2.0, (true, off)


def test_one_view_measures_the_lateral_offset(dome_frame):
    f, header, d, det = dome_frame
    v = fit_view("v", {"rx": -30.0, "ry": 40.0, "rz": 5.0}, header, f.xray_pixels, det)
    assert not isinstance(v, str), v
    assert np.linalg.norm(v.offset_mm[:2] - d[:2]) < 0.15, (v.offset_mm, d)
    sd = np.sqrt(np.diag(v.cov_mm2))[:2]
    assert 0.005 < sd.max() < 0.15 and v.header_rms_px > 2.0 and v.rms_px < 0.5
    # the axial part is not measured: the header's SID, with the assumed 1-sigma
    assert v.offset_mm[2] == 0.0 and np.sqrt(v.cov_mm2[2, 2]) == 0.5


# ----------------------------------------------------------------------------------------------------- the table

def _view(rx, ry, off, sd=0.02, rz=0.0):
    return {"rx": rx, "ry": ry, "rz": rz, "offset_mm": list(off), "cov_mm2": (np.eye(3) * sd ** 2).tolist()}


def test_the_table_interpolates_linearly_inside_and_refuses_outside():
    f = lambda rx, ry: np.array([0.03 * rx - 0.01 * ry, 0.02 * ry + 0.5, 0.0])  # noqa: E731
    grid = [(rx, ry) for rx in (-40, 0, 40) for ry in (-40, 0, 40)]
    tab = XrayTable.from_views([_view(rx, ry, f(rx, ry)) for rx, ry in grid])
    rng = np.random.default_rng(0)
    for rx, ry in rng.uniform(-40, 40, (20, 2)):
        off, cov = tab.offset(rx, ry)
        np.testing.assert_allclose(off, f(rx, ry), atol=1e-9)
        # the nodes' errors are one error (the dome's geometry, the axial assumption): they do not average down
        np.testing.assert_allclose(cov, np.eye(3) * 0.02 ** 2, atol=1e-12)
    assert tab.offset(40.5, 0.0) is not None  # within a degree of the measured poses
    assert tab.offset(45.0, 0.0) is None and tab.offset(0.0, -60.0) is None


def test_views_at_one_pose_are_one_node_weighted_by_their_variance():
    tab = XrayTable.from_views([_view(0, 0, (1.0, 0, 0), 0.01, rz=-10), _view(0.2, 0, (2.0, 0, 0), 0.03, rz=10),
                                _view(30, 0, (0, 0, 0)), _view(0, 30, (0, 0, 0))])
    assert len(tab.nodes) == 3
    off, cov = tab.offset(0.1, 0.0)
    np.testing.assert_allclose(off[0], (1 / 0.01 ** 2 + 2 / 0.03 ** 2) / (1 / 0.01 ** 2 + 1 / 0.03 ** 2), rtol=1e-4)


def test_a_bad_xray_yaml_names_the_field(tmp_path):
    p = tmp_path / "xray.yaml"
    p.write_text(yaml.safe_dump({"views": [_view(0, 0, (0, 0, 0)), {"rx": 1, "ry": 2, "offset_mm": [1, 2]}]}))
    with pytest.raises(ConfigError, match=r"views\.1"):
        load_xray_table(p)
    p.write_text(yaml.safe_dump({"views": [_view(0, 0, (0, 0, 0)), _view(0.5, 0.5, (0, 0, 0))]}))
    with pytest.raises(ConfigError, match="at least 3"):
        load_xray_table(p)


# --------------------------------------------------------------------------------------- the command, end to end

def _xray_session(root, lab):
    """The bundled calib_xray plan on 3 x 3 poses to +-30 deg, acquired in ``lab``."""
    plan = yaml.safe_load((FIXTURES / "plans" / "calib_xray.yaml").read_text())
    plan["lab"] = str(lab)
    plan["object"] = str(FIXTURES / "targets" / "dome.yaml")
    plan["grid"]["rx"] = plan["grid"]["ry"] = {"values": [-30, 0, 30]}
    (root / "plan.yaml").write_text(yaml.safe_dump(plan))
    return acquire(root / "plan.yaml", root / "session")


@pytest.fixture(scope="module")
def xray_session(tmp_path_factory):
    """A flexing lab's X-ray calibration session (:func:`_xray_session`)."""
    root = tmp_path_factory.mktemp("xflex")
    return root, _xray_session(root, REALISTIC)


def test_calibrate_xray_measures_each_pose_against_truth(xray_session):
    root, session = xray_session
    out = root / "calib" / "xray.yaml"
    r = CliRunner().invoke(_app(), ["xray", str(session), "--out", str(out)])
    assert r.exit_code == 0, r.output
    assert "9 views" in r.output.splitlines()[-1] or " of 9 views" in r.output, r.output
    data = yaml.safe_load(out.read_text())
    assert len(data["views"]) >= 8 and data["range_deg"]["rx"][0] < -29
    errs = []
    for v in data["views"]:
        rec = next(json.loads(line) for line in (session / "frames.jsonl").read_text().splitlines()
                   if json.loads(line)["frame"] == v["view"])
        header = xray_from_dicom(__import__("pydicom").dcmread(session / rec["files"]["xray"]))
        Kt = np.array(json.loads((session / "truth" / f"{v['view']}.json").read_text())["K_xray"])
        true = np.array([(Kt[0, 2] - header.K[0, 2]) * 0.3, (Kt[1, 2] - header.K[1, 2]) * 0.296])
        errs.append(np.linalg.norm(np.array(v["offset_mm"][:2]) - true))
    assert np.median(errs) < 0.12 and max(errs) < 0.3, errs
    assert data["summary"]["header_rms_px_median"] > 1.0 > data["summary"]["rms_px_median"]
    assert "warning" not in r.output
    load_xray_table(out)  # what label project reads


def test_calibrate_xray_says_so_when_the_c_arm_does_not_flex(tmp_path):
    """On the rigid default lab the header fits the dome as well as the measurement: using xray.yaml would only add
    its noise, and the command says so in one warning line (the file is still written)."""
    session = _xray_session(tmp_path, FIXTURES / "lab" / "default.yaml")
    out = tmp_path / "xray.yaml"
    r = CliRunner().invoke(_app(), ["xray", str(session), "--out", str(out)])
    assert r.exit_code == 0 and out.is_file(), r.output
    warn = [line for line in r.output.splitlines() if "warning" in line]
    assert len(warn) == 1 and "does not flex measurably" in warn[0], r.output
    data = yaml.safe_load(out.read_text())
    assert max(np.linalg.norm(np.array(v["offset_mm"][:2])) for v in data["views"]) < 0.4  # truth: 0


def test_calibrate_xray_refuses_a_session_that_is_not_of_the_dome(sessions, tmp_path):
    _, s = sessions
    r = CliRunner().invoke(_app(), ["xray", str(s["default", "calib_camera"]), "--out", str(tmp_path / "x.yaml")])
    assert r.exit_code == 2 and "not a calibration dome" in r.output and not (tmp_path / "x.yaml").exists()


def test_label_project_uses_xray_yaml_where_the_c_arm_flexes(xray_session, tmp_path):
    """Labels of a flexing lab: with the header's geometry pixels and a millimetre off, with the measured
    xray.yaml a tenth of that; a frame outside the measured poses is left out, saying why."""
    from xray6d.labeling.project import label_session

    root, xsession = xray_session
    plan = yaml.safe_load((FIXTURES / "plans" / "cube_sides.yaml").read_text())
    plan["lab"] = str(REALISTIC)
    plan["object"] = str(FIXTURES / "objects" / "cube.yaml")
    plan["placements"] = plan["placements"][:2]
    plan["grid"] = {**plan["grid"], "rx": {"uniform": [-40, 40]}, "ry": {"uniform": [-40, 40]},
                    "rz": {"uniform": [-45, 45]}, "samples": 12}
    (tmp_path / "cube.yaml").write_text(yaml.safe_dump(plan))
    cube = acquire(tmp_path / "cube.yaml", tmp_path / "cube")
    calib = truth_calibration(cube, tmp_path / "calib")
    header = json.loads((label_session(cube, calib, tmp_path / "ds-h", jobs=2).out / "report.json").read_text())
    assert header["xray"] == {"source": "header"}
    r = CliRunner().invoke(_app(), ["xray", str(xsession), "--out", str(calib / "xray.yaml")])
    assert r.exit_code == 0, r.output
    res = label_session(cube, calib, tmp_path / "ds-x", jobs=2)
    rep = json.loads((res.out / "report.json").read_text())
    assert rep["xray"]["source"] == "measured"
    # the session's poses beyond the measured +-30 deg are left out, saying so; the others are labeled
    reach = {r["frame"]: max(abs(r["readback"]["rx"]), abs(r["readback"]["ry"]))
             for r in (json.loads(line) for line in (cube / "frames.jsonl").read_text().splitlines())}
    left = {x["frame"] for x in rep["rejected"] if "outside the poses xray.yaml measured" in x["reason"]}
    # within a degree of the hull of the measured poses is inside (their corners lie within 0.1 deg of +-30)
    assert {f for f, a in reach.items() if a > 31.2} <= left <= {f for f, a in reach.items() if a > 30.8}, left
    assert left, reach
    h, m = header["truth_error"], rep["truth_error"]
    assert h["add_mm_median"] > 0.5 and h["kp_px_median"] > 1.0, h
    assert m["add_mm_median"] < 0.15 and m["kp_px_median"] < 0.4, m
    # the error bar carries the offset's uncertainty, mostly the assumed axial 1-sigma (0.5 mm)
    sig = [f["sigma"]["std_by_source"]["xray"] for f in (json.loads(line) for line in
                                                          (res.out / "labeling.jsonl").read_text().splitlines())
           if "sigma" in f]
    assert sig and all(abs(s[5] - 0.5) < 1e-3 and max(s[3:5]) < 0.15 and max(s[:3]) == 0 for s in sig), sig
    shutil.rmtree(tmp_path / "ds-h")
