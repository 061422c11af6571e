"""``label project`` against the simulator's truth: labels from the optical view of the board and the two
calibrations (from truth, and from ``calibrate``), exports read the way YOLOv5-6D and bop_toolkit read them, resume,
and bad input."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pydicom
import pytest
import yaml
from hypothesis import given, settings
from hypothesis import strategies as st
from typer.testing import CliRunner

from xray6d.calibration.raster import silhouette
from xray6d.labeling.cli import app
from xray6d.labeling.project import MAX_CHUNK, _chunks, label_session
from xray6d.dataset.reader import read_dataset
from xray6d.dataset.writer import outer_meshes
from tests.browser import local_references, needs_chromium, render, share, tinted
from tests.calibration.calib_sessions import FIXTURES, acquire, truth_calibration

runner = CliRunner()


def _invoke(*args):
    return runner.invoke(app, [str(a) for a in args])


def small_plan(name: str, folder: Path, **changes) -> Path:
    """A copy of ``fixtures/plans/<name>.yaml`` with its file references made absolute and ``changes`` applied
    (``samples`` goes into the grid)."""
    folder.mkdir(parents=True, exist_ok=True)
    plan = yaml.safe_load((FIXTURES / "plans" / f"{name}.yaml").read_text())
    for key in ("lab", "object"):
        plan[key] = str((FIXTURES / "plans" / plan[key]).resolve())
    if "samples" in changes:
        plan["grid"]["samples"] = changes.pop("samples")
    plan.update(changes)
    path = folder / f"{name}.yaml"
    path.write_text(yaml.safe_dump(plan))
    return path


@pytest.fixture(scope="module")
def cube_session(tmp_path_factory):
    return acquire(FIXTURES / "plans" / "smoke.yaml", tmp_path_factory.mktemp("lab") / "cube")


@pytest.fixture(scope="module")
def screw_sessions(tmp_path_factory):
    root = tmp_path_factory.mktemp("screw")
    train = acquire(small_plan("screw_train", root / "p", samples=12), root / "train")
    test = acquire(small_plan("screw_phantom_test", root / "p", samples=4), root / "test")
    return train, test


@pytest.fixture(scope="module")
def cube_dataset(cube_session, tmp_path_factory):
    root = tmp_path_factory.mktemp("cube-ds")
    calib = truth_calibration(cube_session, root / "calib")
    r = _invoke("project", cube_session, "--calib", calib, "--out", root / "ds", "--jobs", 2)
    assert r.exit_code == 0, r.output
    return root / "ds"


def _truth(session: Path, frame: str) -> dict:
    return json.loads((session / "truth" / f"{frame}.json").read_text())


def test_cube_labels_match_truth_with_exact_calibration(cube_session, cube_dataset, cube):
    rep = json.loads((cube_dataset / "report.json").read_text())
    assert rep["counts"]["labeled"] == 8 and rep["counts"]["rejected"] == 0
    t = rep["truth_error"]
    # The ChArUco term alone (DESIGN §8 error budget): a few hundredths of a millimetre.
    assert t["frames"] == 8 and t["add_mm_median"] < 0.03 and t["add_mm_max"] < 0.1 and t["kp_px_median"] < 0.1
    ds = read_dataset(cube_dataset)
    for fr in ds.splits["train"] + ds.splits["val"]:
        truth = _truth(cube_session, fr.frame)
        T_true = np.array(truth["T_src_from_obj"][0])
        np.testing.assert_allclose(fr.K, truth["K_xray"], rtol=1e-9)
        assert np.linalg.norm(fr.objects[0].T_src_from_obj[:3, 3] - T_true[:3, 3]) < 0.1
        # the mask is the mesh's exact silhouette: equal to the truth's up to the pixels a 0.01 mm shift moves
        mask = cv2.imread(str(fr.mask_path), cv2.IMREAD_UNCHANGED)
        true_mask = silhouette(outer_meshes(cube), T_true, fr.K, fr.image_size)
        inter, union = np.logical_and(mask > 0, true_mask > 0).sum(), np.logical_or(mask > 0, true_mask > 0).sum()
        assert inter / union > 0.99
        # every board corner the cube covers was dropped, and the rest sufficed
    assert all(f["corners_dropped"] > 0 and f["corners_used"] >= 40 for f in rep["frames"])


def test_the_print_scale_and_the_board_shape_are_absorbed(cube_session, tmp_path):
    """The simulated board is printed 0.2 % large and bulges by up to 0.5 mm: with the board file as designed every
    label is off by ~0.7 mm in depth, and the report says the print is unmeasured; with its scale (here the true
    one), and the shape estimated from the session's views, the labels are as good as the ChArUco corners allow."""
    calib = truth_calibration(cube_session, tmp_path / "calib")
    unmeasured = tmp_path / "unmeasured"
    unmeasured.mkdir()
    for name in ("camera.yaml", "dome.yaml"):
        shutil.copy(calib / name, unmeasured / name)
    nominal = json.loads((label_session(cube_session, unmeasured, tmp_path / "a", jobs=1).out
                          / "report.json").read_text())
    assert nominal["truth_error"]["add_mm_median"] > 0.4 and nominal["board"]["source"] == "nominal, unmeasured"
    # The labels' error bar says so: an unmeasured print is 0.1-0.5 % off, which it carries as a prior; the gate,
    # which must tell one frame from another, leaves that shared part out (else every frame would fail it).
    q = nominal["quality"]
    assert q["sigma_add_mm_by_source_median"]["board"] > 0.3, q
    assert 0.2 < nominal["truth_error"]["add_mm_median"] / q["sigma_add_mm_median"] < 3, q
    r = _invoke("project", cube_session, "--calib", unmeasured, "--out", tmp_path / "a2", "--jobs", 1)
    assert r.exit_code == 0 and "warning: the board's print scale is unmeasured" in r.output, r.output
    flat = label_session(cube_session, calib, tmp_path / "b", jobs=1, board_shape=False)
    shaped = label_session(cube_session, calib, tmp_path / "c", jobs=1)
    e_flat = json.loads((flat.out / "report.json").read_text())["truth_error"]
    rep = json.loads((shaped.out / "report.json").read_text())
    assert rep["board_shape"][str(cube_session.resolve())]["views"] == 8
    assert rep["truth_error"]["add_mm_median"] < 0.5 * e_flat["add_mm_median"], (rep["truth_error"], e_flat)


def test_a_bulged_board_keeps_its_steep_views_and_its_tilt(tmp_path):
    """A board bulging 0.8 mm over ~300 mm (issue 31 §2): a flat board fits its steep views 0.5-0.9 px off, and
    the shape's first pass, which fits a flat board, must still take them (they see the heights best); the
    label's rotation then comes out within 0.02 deg of truth (median; 0.014 measured on this lab, 0.036 when those
    views were left out and the shape fitted by least squares over every corner alike)."""
    from xray6d.hardware.sim.knobs import load_knobs, plan_with_knobs

    knobs = load_knobs(FIXTURES / "sim" / "default.yaml")
    knobs = knobs.model_copy(update={"board": knobs.board.model_copy(update={
        "flatness_mm": 0.8, "flatness_wavelength_mm": 300.0, "flatness_seed": 3})})
    session = acquire(plan_with_knobs("demo_cube", tmp_path / "lab", knobs), tmp_path / "session")
    res = label_session(session, truth_calibration(session, tmp_path / "calib"), tmp_path / "ds", jobs=2)
    rep = json.loads((res.out / "report.json").read_text())
    # every frame that is labeled has had its say in the shape (25 of 43 before)
    assert rep["board_shape"][str(session.resolve())]["views"] >= rep["counts"]["labeled"] >= 40, rep["counts"]
    assert rep["truth_error"]["rot_deg_median"] < 0.02, rep["truth_error"]


def test_labels_from_calibrate_output(cube_session, calibrated, sessions, tmp_path):
    """The whole chain as a lab runs it: calibration from `calibrate`, never from truth."""
    root, _ = sessions
    calib = tmp_path / "calib"
    calib.mkdir()
    for name in ("camera.yaml", "dome.yaml", "board.yaml"):
        shutil.copy(root / "default-cal" / name, calib / name)
    res = label_session(cube_session, calib, tmp_path / "ds", jobs=1)
    rep = json.loads((res.out / "report.json").read_text())
    assert rep["board"]["source"] == "measured" and rep["board"]["measured"]["by"] == "calibrate board"
    t = rep["truth_error"]
    # Measured on 300 frames (bench/label.py): 0.034 mm median, 0.12 mm max; 8 frames here, so looser bounds.
    assert t["frames"] == 8 and t["add_mm_median"] < 0.1 and t["add_mm_max"] < 0.3, t
    # Every label carries its error bar, with every calibration's part in it; it is of the size of the true error
    # (bench/label_sigma.py validates the coverage over many seeds; one dataset is one draw of each calibration).
    q = rep["quality"]
    assert set(q["sigma_add_mm_by_source_median"]) == {"view", "camera", "board", "shape", "dome"}, q
    assert 0.25 < t["add_mm_median"] / q["sigma_add_mm_median"] < 4, (t, q)
    assert set(t["within_1_sigma"]) == {"rx", "ry", "rz", "tx", "ty", "tz"}
    labeled = [f for f in rep["frames"] if f["verdict"] == "labeled"]
    assert all(len(f["sigma"]["t_mm"]) == 3 and f["sigma"]["kp_px"] > 0 for f in labeled)
    info = json.loads((res.out / "bop" / "train" / "000000" / "scene_gt_info.json").read_text())
    for entries in info.values():
        cov = np.array(entries[0]["pose_sigma"]["cov_r_rad_t_mm"]).reshape(6, 6)
        assert np.allclose(cov, cov.T) and np.all(np.linalg.eigvalsh(cov) > -1e-15)
    page = (res.out / "report.html").read_text()
    assert "predicted ADD 1-sigma [mm]" in page and "of the label&#x27;s error bar" in page


def test_screw_and_a_test_session(screw_sessions, screw, tmp_path):
    train, test = screw_sessions
    calib = truth_calibration(train, tmp_path / "calib")
    res = label_session(train, calib, tmp_path / "ds", test_session=test, jobs=2)
    rep = json.loads((res.out / "report.json").read_text())
    assert rep["truth_error"]["add_mm_max"] < 0.1 and rep["counts"]["split_test"] == 4
    # the short test session takes the board's shape from the training session of the same lab
    assert rep["board_shape"][str(test.resolve())]["from"] == str(train.resolve())
    # a frame left out is one whose label's predicted error is over the gate, and says so
    assert all("predicted error" in r["reason"] for r in rep["rejected"])
    assert all(f["sigma"]["add_mm"] <= 0.1 for f in rep["frames"] if f["verdict"] == "labeled")
    ds = read_dataset(res.out)
    assert ds.objects[0].symmetric and ds.objects[0].symmetry_axis == (0.0, 0.0, 1.0)
    assert all(f.frame.startswith("test-") for f in ds.splits["test"]) and len(ds.splits["test"]) == 4
    fr = ds.splits["test"][0]
    T_true = np.array(_truth(test, fr.frame[len("test-"):])["T_src_from_obj"][0])
    assert np.linalg.norm(fr.objects[0].T_src_from_obj[:3, 3] - T_true[:3, 3]) < 0.1


def test_screw_silhouette_shows_the_cannulation(screw):
    """Seen along its axis the screw's mask has the 1.3 mm hole: a filled mesh, not a hull of keypoints."""
    K = np.array([[4000.0, 0, 100], [0, 4000.0, 100], [0, 0, 1]])
    T = np.eye(4)
    T[:3, 3] = [0, 0, 300]
    m = silhouette(outer_meshes(screw), T, K, (201, 201))
    assert m[100, 100] == 0 and m[100, 100 + 12] == 1 and m[100, 100 + 60] == 0


def test_exports_read_as_the_seed_and_bop_toolkit_read_them(cube_dataset):
    d = cube_dataset
    seed = yaml.safe_load((d / "yolov5_6d.yaml").read_text())
    assert Path(seed["path"]) == d.resolve() and isinstance(seed["mesh"], str) and seed["diam"] == pytest.approx(0.03)
    # the seed's test.py opens the mesh from its own working folder: it resolves from anywhere
    assert Path(seed["mesh"]).is_absolute() and Path(seed["mesh"]) == d.resolve() / "models" / "cube.ply"
    for split in ("train", "val"):
        lines = (Path(seed["path"]) / seed[split]).read_text().split()
        assert lines and all(ln.startswith("./images/") and ln.endswith(".png") for ln in lines)
        for ln in lines:
            img = Path(seed["path"]) / ln
            # the seed's mask path: images -> mask, and "/00" rewritten, so ids must not start with 00
            assert img.is_file() and "/00" not in ln
            assert Path(str(img).replace("images", "mask")).is_file()
    ply = (d / seed["mesh"]).read_bytes()
    assert ply.startswith(b"ply\nformat ascii 1.0\n")
    props = [ln for ln in ply.split(b"end_header")[0].split(b"\n") if ln.startswith(b"property")]
    assert props[:3] == [b"property float x", b"property float y", b"property float z"]
    verts = np.loadtxt(ply.split(b"end_header\n")[1].decode().splitlines()[:8])
    assert np.abs(verts).max() == pytest.approx(0.015, abs=1e-6)  # metres

    bop = d / "bop"
    cam = json.loads((bop / "camera.json").read_text())
    assert {"cx", "cy", "fx", "fy", "width", "height", "depth_scale"} <= set(cam)
    info = json.loads((bop / "models" / "models_info.json").read_text())
    assert (bop / "models" / "obj_000001.ply").is_file() and info["1"]["diameter"] > 30
    targets = json.loads((bop / "test_targets_bop19.json").read_text())
    assert targets and {"im_id", "inst_count", "obj_id", "scene_id"} == set(targets[0])
    for split in ("train", "val"):
        scene = bop / split / "000000"
        gt = json.loads((scene / "scene_gt.json").read_text())
        gt_info = json.loads((scene / "scene_gt_info.json").read_text())
        cams = json.loads((scene / "scene_camera.json").read_text())
        assert set(gt) == set(gt_info) == set(cams)
        for im_id, insts in gt.items():
            assert (scene / "gray" / f"{int(im_id):06d}.png").is_file()
            assert len(cams[im_id]["cam_K"]) == 9 and insts[0]["obj_id"] == 1
            assert np.linalg.norm(insts[0]["cam_t_m2c"]) > 300  # mm
            for gt_id in range(len(insts)):
                m = cv2.imread(str(scene / "mask_visib" / f"{int(im_id):06d}_{gt_id:06d}.png"), cv2.IMREAD_UNCHANGED)
                assert set(np.unique(m)) == {0, 255}
                inf = gt_info[im_id][gt_id]
                assert inf["px_count_visib"] == (m > 0).sum() and inf["visib_fract"] == 1.0
                x, y, w, h = inf["bbox_visib"]
                ys, xs = np.nonzero(m)
                assert (x, y, w, h) == (xs.min(), ys.min(), xs.max() - xs.min() + 1, ys.max() - ys.min() + 1)


def test_dicom_copies_are_deidentified_and_valid(cube_session, cube_dataset):
    files = sorted((cube_dataset / "dicom").glob("*.dcm"))
    src = pydicom.dcmread(cube_session / "xray" / files[0].name)
    ds = [pydicom.dcmread(f) for f in files]
    for d in ds:
        assert d.PatientIdentityRemoved == "YES" and str(d.PatientName) == "" and str(d.PatientID) == ""
        assert str(d.get("InstitutionName", "")) == "" and str(d.get("PatientBirthDate", "")) == ""
        assert d.StudyInstanceUID != src.StudyInstanceUID and d.SOPInstanceUID != src.SOPInstanceUID
        assert d.file_meta.MediaStorageSOPInstanceUID == d.SOPInstanceUID
    assert len({d.SeriesInstanceUID for d in ds}) == 1  # frames of one series stay one series
    # and the key of the UID replacement does not ship with the dataset
    assert not (cube_dataset / "labeling.secret").exists()
    assert "secret" not in json.loads((cube_dataset / "labeling.json").read_text())
    assert ds[0].DistanceSourceToDetector == src.DistanceSourceToDetector
    assert np.array_equal(ds[0].pixel_array, src.pixel_array)
    if shutil.which("dciodvfy") is None:
        pytest.fail("dciodvfy (Debian package dicom3tools) is required; .ci/run installs it")
    r = subprocess.run(["dciodvfy", str(files[0])], capture_output=True, text=True)
    assert not [ln for ln in (r.stdout + r.stderr).splitlines() if ln.startswith("Error")]


def test_rerun_rewrites_nothing_and_an_interrupted_run_resumes(cube_session, cube_dataset, tmp_path):
    calib = truth_calibration(cube_session, tmp_path / "calib")
    before = {p: p.stat().st_mtime_ns for p in (cube_dataset / "labels").iterdir()}
    r = _invoke("project", cube_session, "--calib", cube_dataset.parent / "calib", "--out", cube_dataset, "--jobs", 2)
    assert r.exit_code == 0 and "0 labeled now" in r.output, r.output
    assert before == {p: p.stat().st_mtime_ns for p in (cube_dataset / "labels").iterdir()}

    out = tmp_path / "ds"

    def stop_after_3(done, total, new, phase):
        if len(new) == 3:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        label_session(cube_session, calib, out, jobs=1, progress=stop_after_3)
    assert not out.exists() and len((tmp_path / "ds.partial" / "labeling.jsonl").read_text().splitlines()) == 3
    res = label_session(cube_session, calib, out, jobs=1)
    assert res.new == 5 and not (tmp_path / "ds.partial").exists()
    for f in (cube_dataset / "labels").iterdir():
        assert (out / "labels" / f.name).read_text() == f.read_text()
    # other inputs into the same dataset are refused
    other = truth_calibration(cube_session, tmp_path / "other")
    dome = yaml.safe_load((other / "dome.yaml").read_text())
    dome["T_det_from_cam"][0][3] += 1.0
    (other / "dome.yaml").write_text(yaml.safe_dump(dome))
    r = _invoke("project", cube_session, "--calib", other, "--out", out)
    assert r.exit_code == 2 and "other sessions, calibration or options" in r.output and "--calib: " in r.output


def test_a_failed_index_in_a_worker_is_raised_and_the_rerun_finishes(cube_session, cube_dataset, tmp_path,
                                                                      monkeypatch):
    # With a pool, a worker writes the index while this process writes the report: its error must reach the
    # caller, the dataset must not appear, and the journal must keep every labeled frame for the rerun.
    calib = cube_dataset.parent / "calib"
    out = tmp_path / "ds"

    def full_disk(*args, **kwargs):
        raise OSError(28, "No space left on device (in the index's worker)")

    monkeypatch.setattr("xray6d.dataset.writer.write_bop", full_disk)  # the worker, forked after this, has it too
    with pytest.raises(OSError, match="in the index's worker"):
        label_session(cube_session, calib, out, jobs=2)
    assert not out.exists()
    journal = (tmp_path / "ds.partial" / "labeling.jsonl").read_text().splitlines()
    assert len(journal) == len((cube_session / "frames.jsonl").read_text().splitlines())
    monkeypatch.undo()
    res = label_session(cube_session, calib, out, jobs=2)
    assert res.new == 0 and not (tmp_path / "ds.partial").exists()
    for name in ("dataset.yaml", "train.txt", "val.txt", "bop/train/000000/scene_gt.json"):
        assert (out / name).read_text() == (cube_dataset / name).read_text().replace(str(cube_dataset), str(out))


def test_a_board_partly_covered_labels_or_is_gated(cube_session, tmp_path):
    session = tmp_path / "s"
    shutil.copytree(cube_session, session)
    for k, f in enumerate(sorted((session / "optical").glob("*.png"))):
        img = cv2.imread(str(f), cv2.IMREAD_GRAYSCALE)
        if k % 2:
            img[:, : img.shape[1] // 2] = 60  # half the board hidden: fewer corners, still enough
        else:
            img[:, : img.shape[1] - 200] = 60  # almost all of it: too few corners
        cv2.imwrite(str(f), img)
    res = label_session(session, truth_calibration(session, tmp_path / "c"), tmp_path / "ds", jobs=1)
    rep = json.loads((res.out / "report.json").read_text())
    assert rep["counts"]["labeled"] >= 1 and rep["counts"]["rejected"] >= 1
    # left out for too few corners, or because what is left of the board cannot place the cube well enough
    assert all("corners" in r["reason"] or "predicted error" in r["reason"] for r in rep["rejected"])
    for f in rep["frames"]:
        if f["verdict"] == "labeled":
            assert f["truth"]["add_mm"] < 0.2


def test_bad_input_exits_2_or_lists_the_frame(cube_session, tmp_path, sessions):
    calib = truth_calibration(cube_session, tmp_path / "calib")
    # a calibration folder without dome.yaml
    (tmp_path / "half").mkdir()
    shutil.copy(calib / "camera.yaml", tmp_path / "half")
    r = _invoke("project", cube_session, "--calib", tmp_path / "half", "--out", tmp_path / "o1")
    assert r.exit_code == 2 and "dome.yaml" in r.output and not (tmp_path / "o1").exists()
    # a camera.yaml of another camera (image size)
    cam = yaml.safe_load((calib / "camera.yaml").read_text())
    (tmp_path / "small").mkdir()
    shutil.copy(calib / "dome.yaml", tmp_path / "small")
    (tmp_path / "small" / "camera.yaml").write_text(yaml.safe_dump({**cam, "image_size": [640, 512]}))
    r = _invoke("project", cube_session, "--calib", tmp_path / "small", "--out", tmp_path / "o2")
    assert r.exit_code == 2 and "another camera" in r.output
    assert not (tmp_path / "o2").exists() and not (tmp_path / "o2.partial").exists()
    # a calibration session (a target, not an instrument)
    root, s = sessions
    r = _invoke("project", s["default", "calib_camera"], "--calib", calib, "--out", tmp_path / "o3")
    assert r.exit_code == 2 and "calibration target" in r.output
    # not a session
    r = _invoke("project", tmp_path / "half", "--calib", calib, "--out", tmp_path / "o4")
    assert r.exit_code == 2 and "not a session folder" in r.output
    # a failed frame, and a DICOM without geometry: listed, the rest labeled
    bad = tmp_path / "bad"
    shutil.copytree(cube_session, bad)
    lines = (bad / "frames.jsonl").read_text().splitlines()
    rec = json.loads(lines[0])
    rec.update(status="failed", error="table did not reach position")
    lines[0] = json.dumps(rec)
    (bad / "frames.jsonl").write_text("\n".join(lines) + "\n")
    victim = json.loads(lines[1])["files"]["xray"]
    d = pydicom.dcmread(bad / victim)
    del d.DistanceSourceToDetector
    d.save_as(bad / victim)
    r = _invoke("project", bad, "--calib", calib, "--out", tmp_path / "o5")
    assert r.exit_code == 0, r.output
    rep = json.loads((tmp_path / "o5" / "report.json").read_text())
    assert rep["counts"] == {**rep["counts"], "labeled": 6, "rejected": 1, "acquisition_failed": 1}
    assert "DistanceSourceToDetector" in rep["rejected"][0]["reason"]
    assert "table did not reach" in rep["acquisition_failed"][0]["reason"]
    # an empty session
    empty = tmp_path / "empty"
    shutil.copytree(cube_session, empty)
    (empty / "frames.jsonl").write_text("")
    r = _invoke("project", empty, "--calib", calib, "--out", tmp_path / "o6")
    assert r.exit_code == 2 and "no frame with status ok" in r.output and not (tmp_path / "o6.partial").exists()


def test_the_gate_on_the_predicted_error_names_it(cube_session, tmp_path):
    calib = truth_calibration(cube_session, tmp_path / "calib")
    r = _invoke("project", cube_session, "--calib", calib, "--out", tmp_path / "o", "--max-sigma", 1e-5)
    assert r.exit_code == 2 and "no frame passed the gates" in r.output, r.output
    assert "predicted error" in r.output and "over --max-sigma 1e-05 mm" in r.output, r.output
    assert not (tmp_path / "o").exists() and not (tmp_path / "o.partial").exists()


def test_test_session_of_another_object_exits_2(cube_session, screw_sessions, tmp_path):
    calib = truth_calibration(cube_session, tmp_path / "calib")
    r = _invoke("project", cube_session, "--calib", calib, "--out", tmp_path / "o", "--test", screw_sessions[1])
    assert r.exit_code == 2 and "same instrument" in r.output


def test_help_explains():
    r = _invoke("project", "--help")
    assert r.exit_code == 0 and "--calib" in r.output and "report.json" in r.output
    assert subprocess.run([str(Path(sys.executable).with_name("label")), "--help"], capture_output=True).returncode == 0


def _children(pid: int) -> list[int]:
    """The live (not zombie) processes whose parent is ``pid``."""
    out = []
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                status = (d / "status").read_text()
            except OSError:
                continue
            fields = dict(line.split(":\t", 1) for line in status.splitlines() if ":\t" in line)
            if fields.get("PPid", "").strip() == str(pid) and not fields.get("State", "").startswith("Z"):
                out.append(int(d.name))
    return out


def _alive(pid: int) -> bool:
    try:
        return not (Path("/proc") / str(pid) / "status").read_text().split("State:\t", 1)[1].startswith("Z")
    except (OSError, IndexError):
        return False


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="workers die with their parent through prctl")
def test_sigkill_of_label_project_leaves_no_worker_alive(cube_session, tmp_path):
    import os
    import signal
    import time

    calib = truth_calibration(cube_session, tmp_path / "calib")
    proc = subprocess.Popen([sys.executable, "-m", "xray6d.labeling.cli", "project", str(cube_session), "--calib",
                             str(calib), "--out", str(tmp_path / "ds"), "--jobs", "2"],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    workers: list[int] = []
    deadline = time.monotonic() + 120
    while len(workers) < 2 and proc.poll() is None and time.monotonic() < deadline:
        workers = _children(proc.pid)
        time.sleep(0.05)
    assert len(workers) == 2, "the pool never started"
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    deadline = time.monotonic() + 10
    while any(_alive(w) for w in workers) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert not any(_alive(w) for w in workers), [w for w in workers if _alive(w)]


def test_a_partial_session_is_said_and_a_changed_option_is_named(cube_session, cube_dataset, tmp_path):
    session = tmp_path / "partial"
    shutil.copytree(cube_session, session)
    journal = session / "frames.jsonl"
    lines = journal.read_text().splitlines(keepends=True)
    journal.write_text("".join(lines[:5]))
    calib = cube_dataset.parent / "calib"
    r = _invoke("project", session, "--calib", calib, "--out", tmp_path / "ds", "--jobs", 1)
    assert r.exit_code == 0, r.output
    assert r.output.count("a partial session, 5 of 8 planned frames journaled") == 2  # first on stderr, then last
    assert f"acquire run --resume {session}" in r.output
    r = _invoke("project", cube_session, "--calib", calib, "--out", cube_dataset, "--seed", 3)
    assert r.exit_code == 2 and "--seed: 0 before, 3 now" in r.output, r.output
    r = _invoke("project", cube_session, "--calib", calib, "--out", cube_dataset, "--max-rms", 0.4)
    assert r.exit_code == 2 and "--max-rms: 0.5 before, 0.4 now" in r.output, r.output


def test_ctrl_c_says_what_was_kept_and_how_to_go_on(cube_session, tmp_path, monkeypatch):
    """Ctrl-C in the middle of labeling: exit 130, the frames done are kept and said, and the same command goes on
    from there. The interrupt is raised from the progress report after the second frame is journaled, where a
    Ctrl-C would land between frames: a real SIGINT sent to a subprocess lost its race with the run under the
    suite's load (the run finished first), while this is the same point every time. (A real signal's delivery is
    tested by the SIGKILL test above and by acquire's Ctrl-C test.)"""
    import xray6d.labeling.cli as cli

    calib = truth_calibration(cube_session, tmp_path / "calib")
    out = tmp_path / "ds"
    real = cli._progress

    def interrupting(t0):
        show = real(t0)

        def call(done, total, new, phase="label"):
            show(done, total, new, phase)
            if phase == "label" and len(new) >= 2:
                raise KeyboardInterrupt

        return call

    monkeypatch.setattr(cli, "_progress", interrupting)
    r = _invoke("project", cube_session, "--calib", calib, "--out", out, "--jobs", 1)
    assert r.exit_code == 130, r.output
    journal = tmp_path / "ds.partial" / "labeling.jsonl"
    n = journal.read_text().count("\n")
    assert n == 2 and not out.exists()
    assert f"interrupted: {n} frame(s) labeled so far are kept in {tmp_path / 'ds.partial'}/" in r.output, r.output
    assert "run the same command again" in r.output and "Traceback" not in r.output
    monkeypatch.setattr(cli, "_progress", real)
    r = _invoke("project", cube_session, "--calib", calib, "--out", out, "--jobs", 1)
    assert r.exit_code == 0 and f"({8 - n} labeled now" in r.output, r.output


@needs_chromium
def test_report_html_loads_in_a_browser_with_its_table_plots_and_overlays(cube_dataset, tmp_path):
    page = cube_dataset / "report.html"
    text = page.read_text()
    assert "Frames left out, and why" in text and "Label quality" in text and "Calibration" in text
    refs, missing = local_references(page)
    assert refs and not missing, missing
    assert "http://" not in text and "https://" not in text  # nothing from the network
    console, shot = render(page, tmp_path)
    assert console == [], console
    # the overlays' green label boxes and the histograms' blue bars were drawn: the images loaded
    assert tinted(shot, 1) > 1e-4 and share(shot, (180, 119, 31), 30) > 1e-3
    # a broken page is caught by the same check
    bad = tmp_path / "bad.html"
    bad.write_text(text.replace("</body>", "<script>undefinedFunction();</script></body>"))
    console, _ = render(bad, tmp_path)
    assert any("undefinedFunction" in c for c in console)


@settings(max_examples=200, deadline=None)
@given(st.integers(0, 2000), st.integers(1, 16))
def test_chunks_cover_every_frame_once_in_order_and_shrink_towards_the_end(n, jobs):
    chunks = _chunks(list(range(n)), jobs)
    assert [i for c in chunks for i in c] == list(range(n))
    sizes = [len(c) for c in chunks]
    assert all(1 <= s <= MAX_CHUNK for s in sizes)
    assert sizes == sorted(sizes, reverse=True)
    # the last chunk a worker takes is of one frame, so no worker waits on another's long chunk at the end
    assert not sizes or sizes[-1] == 1
