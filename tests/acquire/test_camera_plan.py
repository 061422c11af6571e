"""Grid points in plans, and the circle-plate plan made for a lab's camera (``acquire camera-plan``)."""

import subprocess
import sys

import numpy as np
import pytest
import yaml

from xray6d.acquire.camera_plan import _footprint, best_camera_plan
from xray6d.acquire.plan import load_plan
from xray6d.calibration.coverage import CORNERS, corner_regions
from xray6d.calibration.lab import load_lab
from xray6d.calibration.targets import load_target
from xray6d.errors import ConfigError
from xray6d.hardware.sim.lab import SimulatedLab
from tests.conftest import FIXTURES, ROOT

PLANS = FIXTURES / "plans"
SMOKE = (PLANS / "smoke.yaml").read_text()
POINTS = SMOKE.replace("  tx: {uniform: [-40, 40]}\n  ty: {uniform: [-40, 40]}\n",
                       "  points: [{tx: -30, ty: 5}, {tx: 0, ty: 0}, {tx: 30, ty: -5}]\n")
PLATE = load_target(FIXTURES / "targets" / "circle_plate.yaml")


def _plan(tmp_path, text):
    path = tmp_path / "plan.yaml"
    path.write_text(text.replace("../", str(FIXTURES) + "/"))
    return path


def test_grid_points_are_crossed_with_the_stepped_axes_and_a_placement_may_have_its_own(tmp_path):
    p = load_plan(_plan(tmp_path, POINTS))
    # 2 placements x (2 rx x 2 ry) x 3 points
    assert len(p.frames) == 24
    by_id = {f.id: f.state for f in p.frames}
    # The points are innermost: index 0..2 run over them at the first (rx, ry).
    assert [(by_id[f"p0-0000{i}"].tx, by_id[f"p0-0000{i}"].ty) for i in range(3)] == [(-30, 5), (0, 0), (30, -5)]
    assert by_id["p0-00003"].ry == 25 and by_id["p0-00003"].tx == -30
    own = POINTS.replace('{side_up: "+x", spin_deg: -30}', '{side_up: "+x", spin_deg: -30, points: [{tx: 12, ty: 7}]}')
    q = load_plan(_plan(tmp_path, own))
    assert len(q.frames) == 12 + 4
    assert {(f.state.tx, f.state.ty) for f in q.frames if f.placement == 1} == {(12, 7)}
    # A plan without points keeps its digest: sessions written before points existed still resume.
    old = load_plan(_plan(tmp_path, SMOKE)).resolved()
    assert "points" not in old["grid"] and not any("points" in p for p in old["placements"])


@pytest.mark.parametrize("edit, field, words", [
    (("points: [{tx: -30, ty: 5}", "points: [{tx: -30}"), "grid", "every point must name the axes of the first"),
    (("points: [{tx: -30, ty: 5}", "tx: {values: [0]}\n  points: [{tx: -30, ty: 5}"), "grid",
     "tx is given as an axis and in points"),
    (("points: [{tx: -30, ty: 5}", "points: [{tx: -30, tq: 5}"), "grid", "points.0 names the axis 'tq'"),
    (("points: [{tx: -30, ty: 5}", "points: [{tx: -330, ty: 5}"), "grid.points.0.tx",
     "-330 is outside the generic-ceiling-c-arm range [-300, 300]"),
    (('spin_deg: -30}', 'spin_deg: -30, points: [{tx: 1}]}'), "<root>", "placements.1.points.0"),
])
def test_each_points_error_names_its_field(tmp_path, edit, field, words):
    path = _plan(tmp_path, POINTS.replace(*edit))
    with pytest.raises(ConfigError) as e:
        load_plan(path)
    assert words in str(e.value), str(e.value)
    assert e.value.field == field or field in str(e.value)


def _true_footprints(plan_path, lab_path):
    """Each planned view's plate rims where the simulator of ``lab_path`` images them: its own chain from the
    commanded state to the camera (the truth here, not the planner's)."""
    p = load_plan(plan_path)
    sim = SimulatedLab.from_file(lab_path)
    out = []
    for f in p.frames:
        true, xray = sim.representable_state(f.state)
        _, T_cam_from_board = sim.poses(true, xray)
        out.append(_footprint(sim.camera, T_cam_from_board.matrix @ p.board_poses[f.placement].matrix, PLATE))
    return out


def _nominal_lab(tmp_path, lab_path, focal_scale=1.0, dist=None, tilt_deg=0.0):
    lab = yaml.safe_load(lab_path.read_text())
    for key in ("carm", "board", "knobs"):
        lab[key] = str((lab_path.parent / lab[key]).resolve())
    K = np.array(lab["camera"]["K"])
    K[:2, :2] *= focal_scale
    lab["camera"]["K"] = K.tolist()
    if dist is not None:
        lab["camera"]["dist"] = dist
    lab["T_det_from_cam"]["rotation_deg"][0] += tilt_deg
    path = tmp_path / "nominal_lab.yaml"
    path.write_text(yaml.safe_dump(lab))
    return path


@pytest.mark.parametrize("camera", ["default", "wide"])
def test_a_plan_made_from_a_nominal_camera_reaches_every_corner_of_the_true_image(tmp_path, camera):
    """The plan is made from a lab file whose camera is 2 % off in focal length, with a datasheet's distortion (every
    coefficient 20 % off), and mounted 1 deg off; projected through the true camera and mounting, 95 % of the
    views' plates lie wholly inside the image and each of the four corner regions holds some plate."""
    lab_path = FIXTURES / "lab" / "default.yaml"
    if camera == "wide":
        lab = yaml.safe_load(lab_path.read_text())
        for key in ("carm", "board", "knobs"):
            lab[key] = str((lab_path.parent / lab[key]).resolve())
        lab["camera"] = {"K": [[1000.0, 0, 962.5], [0, 1000.0, 538.1], [0, 0, 1]],
                         "dist": [-0.3, 0.12, 0.0005, -0.0004, -0.02], "image_size": [1920, 1080]}
        lab_path = tmp_path / "wide.yaml"
        lab_path.write_text(yaml.safe_dump(lab))
    truth = load_lab(lab_path)
    dist = (0.8 * truth.camera.dist).tolist()
    nominal = load_lab(_nominal_lab(tmp_path, lab_path, 1.02, dist, 1.0))
    made = best_camera_plan(nominal, PLATE, lab_ref=str(lab_path), object_ref="circle_plate.yaml")
    assert made.corners == 4 and made.coverage > 0.8 and made.views >= 36
    plan_path = tmp_path / "plan.yaml"
    plan = dict(made.plan, lab=str(lab_path), object=str(FIXTURES / "targets" / "circle_plate.yaml"))
    plan_path.write_text(yaml.safe_dump(plan))
    fps = _true_footprints(plan_path, lab_path)
    w, h = truth.camera.image_size
    inside = [fp is not None and fp.min() >= 0 and fp[:, 0].max() < w and fp[:, 1].max() < h for fp in fps]
    assert np.mean(inside) >= 0.95, f"{sum(inside)} of {len(fps)} views wholly inside"
    mask = np.zeros((h, w), bool)
    for fp in fps:
        if fp is not None:
            q = np.round(fp).astype(int)
            q = q[(q[:, 0] >= 0) & (q[:, 0] < w) & (q[:, 1] >= 0) & (q[:, 1] < h)]
            mask[q[:, 1], q[:, 0]] = True
    missing = [n for n, r in zip(CORNERS, corner_regions((w, h))) if not mask[r].any()]
    assert not missing


def test_camera_plan_writes_a_valid_plan_and_refuses_a_lab_that_sees_no_plate(tmp_path):
    out = tmp_path / "calib_camera.yaml"
    r = subprocess.run([sys.executable, "-m", "xray6d.acquire.cli", "camera-plan", "--lab", "default.yaml", "--out",
                        str(out)], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    assert "4 of its 4 corners" in r.stdout and out.is_file()
    assert load_plan(out).frames
    # A camera mounted looking away from the table: exit 2, one line, nothing written.
    bad = _nominal_lab(tmp_path, FIXTURES / "lab" / "default.yaml", tilt_deg=180.0)
    out2 = tmp_path / "none.yaml"
    r = subprocess.run([sys.executable, "-m", "xray6d.acquire.cli", "camera-plan", "--lab", str(bad), "--out",
                        str(out2)], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert r.returncode == 2 and not out2.exists()
    errors = [ln for ln in r.stderr.splitlines() if ln.startswith("error:")]  # after the progress line
    assert len(errors) == 1 and "nominal_lab.yaml" in errors[0]
