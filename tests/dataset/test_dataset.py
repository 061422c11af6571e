"""The DESIGN §8 dataset: writer and reader round trip against the simulator's truth; bad datasets fail loudly."""

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from xray6d.errors import ConfigError
from xray6d.hardware.sim.oracle import SimGeometry, make_sim_dataset
from xray6d.dataset.labels import LABEL_COLUMNS, format_label, frame_from_rows, parse_label_file
from xray6d.calibration.instrument import Symmetry
from xray6d.calibration.xray import project
from xray6d.dataset.reader import read_dataset
from xray6d.dataset.writer import DatasetWriter

ROOT = Path(__file__).resolve().parents[2]
SMALL = SimGeometry(image_size=(240, 186), fov_mm=(300, 400), depth_mm=(600, 800))


@pytest.fixture(scope="module")
def sim_ds(tmp_path_factory):
    out = tmp_path_factory.mktemp("ds") / "cube"
    make_sim_dataset(out, [ROOT / "fixtures/objects/cube.yaml", ROOT / "fixtures/objects/screw.yaml"], 10, SMALL,
                     seed=3, test_frames=2)
    return out


def test_round_trip_equals_truth(sim_ds, cube, screw):
    ds = read_dataset(sim_ds)
    assert [o.name for o in ds.objects] == ["cube", "screw"]
    assert ds.objects[1].symmetric and ds.objects[1].symmetry_axis == (0.0, 0.0, 1.0)
    assert not ds.objects[0].symmetric
    assert sorted(len(v) for v in ds.splits.values()) == [2, 3, 7]
    # the keypoints read back from the exported mesh are the instrument's own
    np.testing.assert_allclose(ds.objects[0].keypoints_mm, cube.keypoints, atol=1e-4)
    np.testing.assert_allclose(ds.objects[1].keypoints_mm, screw.keypoints, atol=1e-4)
    ids = json.loads((sim_ds / "bop/frame_ids.json").read_text())
    for split, frames in ds.splits.items():
        bop = json.loads((sim_ds / f"bop/{split}/000000/scene_gt.json").read_text())
        for fr in frames:
            o = fr.objects[0]
            im_id = next(k for k, v in ids[split].items() if v == fr.frame)
            gt = bop[im_id][0]
            np.testing.assert_allclose(o.T_src_from_obj[:3, 3], gt["cam_t_m2c"], atol=1e-6)
            np.testing.assert_allclose(o.T_src_from_obj[:3, :3].ravel(), gt["cam_R_m2c"], atol=1e-8)
            kp = project(fr.K, o.T_src_from_obj, ds.objects[o.class_id].keypoints_mm)
            np.testing.assert_allclose(o.keypoints_px, kp, atol=1e-3)
            mask = cv2.imread(str(fr.mask_path), cv2.IMREAD_UNCHANGED)
            img = cv2.imread(str(fr.image_path), cv2.IMREAD_UNCHANGED)
            assert img.dtype == np.uint8 and img.shape == mask.shape == (186, 240)
            # the centroid projects inside the silhouette, and the silhouette is darker than the air around it
            cx, cy = np.round(kp[0]).astype(int)
            assert mask[cy, cx] == 1
            assert img[mask > 0].mean() < img[mask == 0].mean()
    info = json.loads((sim_ds / "bop/models/models_info.json").read_text())
    assert info["2"]["symmetries_continuous"][0]["axis"] == [0.0, 0.0, 1.0]
    assert info["1"]["diameter"] == pytest.approx(30 * np.sqrt(3), rel=1e-6)


@settings(max_examples=80, deadline=None)
@given(st.integers(0, 2**31 - 1), st.integers(0, 4))
def test_label_line_round_trip(seed, cls):
    rng = np.random.default_rng(seed)
    K = np.array([[rng.uniform(1000, 6000), 0, rng.uniform(300, 600)], [0, rng.uniform(1000, 6000),
                 rng.uniform(200, 500)], [0, 0, 1]])
    T = np.eye(4)
    T[:3, :3] = Rotation.random(random_state=rng).as_matrix()
    T[:3, 3] = [rng.uniform(-30, 30), rng.uniform(-30, 30), rng.uniform(400, 1000)]
    kp3 = rng.uniform(-20, 20, (9, 3))
    line = format_label(cls, K, T, kp3, (960, 742), (300.0, 230.0))
    vals = np.array([float(v) for v in line.split()])
    assert len(vals) == LABEL_COLUMNS
    fr = frame_from_rows("f", Path("f.png"), vals[None], None)
    np.testing.assert_allclose(fr.K, K, rtol=1e-9)
    np.testing.assert_allclose(fr.objects[0].T_src_from_obj, T, atol=1e-6)
    np.testing.assert_allclose(fr.objects[0].keypoints_px, project(K, T, kp3), atol=1e-5)
    assert fr.objects[0].class_id == cls


def _label_with(tmp_path, edit):
    K = np.array([[4000.0, 0, 480], [0, 4000.0, 371], [0, 0, 1]])
    T = np.eye(4)
    T[:3, 3] = [0, 0, 700]
    vals = format_label(0, K, T, np.random.default_rng(0).uniform(-15, 15, (9, 3)), (960, 742),
                        (300.0, 230.0)).split()
    vals = edit(vals)
    p = tmp_path / "labels" / "x.txt"
    p.parent.mkdir(exist_ok=True)
    p.write_text(" ".join(vals) + "\n")
    return p


@pytest.mark.parametrize("edit, field, words", [
    (lambda v: v[:21], "line 1", "21 numbers"),
    (lambda v: ["3"] + v[1:], "line 1 class", "0..0"),
    (lambda v: v[:1] + [str(float(x) * 960) for x in v[1:19]] + v[19:], "line 1 keypoints", "pixels"),
    (lambda v: v[:32] + [str(float(x) * 1000) for x in v[32:]], "line 1 tvec", "millimetres"),
    (lambda v: v[:27] + ["1024", "742"] + v[29:], "line 1 image_w image_h", "1024x742"),
    (lambda v: v[:5] + ["nan"] + v[6:], "line 1", "NaN"),
])
def test_bad_label_lines_name_the_field(tmp_path, edit, field, words):
    p = _label_with(tmp_path, edit)
    with pytest.raises(ConfigError) as exc:
        parse_label_file(p, 1, (960, 742))
    assert exc.value.field == field and words in str(exc.value) and str(p) in str(exc.value)


def test_bad_dataset_yaml(tmp_path, sim_ds):
    import shutil

    d = tmp_path / "ds"
    shutil.copytree(sim_ds, d)
    meta = yaml.safe_load((d / "dataset.yaml").read_text())
    (d / "dataset.yaml").write_text(yaml.safe_dump({**meta, "mesh_unit": "mm"}))
    with pytest.raises(ConfigError, match="diameter_mm"):
        read_dataset(d)
    (d / "dataset.yaml").write_text(yaml.safe_dump({**meta, "channels": 2}))
    with pytest.raises(ConfigError, match="channels"):
        read_dataset(d)
    (d / "dataset.yaml").write_text(yaml.safe_dump(meta))
    victim = (d / "train.txt").read_text().split()[0]
    (d / victim.replace("images", "labels").replace(".png", ".txt")).unlink()
    with pytest.raises(ConfigError, match="missing for image"):
        read_dataset(d)


def test_interrupted_export_leaves_nothing(tmp_path, cube):
    out = tmp_path / "ds"
    with pytest.raises(RuntimeError):
        with DatasetWriter(out, [cube]) as w:
            T = np.eye(4)
            T[:3, 3] = [0, 0, 700]
            w.add("a", np.zeros((10, 12), np.uint16), np.diag([1000.0, 1000.0, 1.0]), (0.3, 0.3), [(0, T)])
            raise RuntimeError("killed")
    assert not out.exists() and not (tmp_path / "ds.partial").exists()
    with pytest.raises(ConfigError, match="exists"):
        (tmp_path / "ds").mkdir()
        DatasetWriter(out, [cube])


def test_linemod_style_folder_reads_with_poses_from_its_keypoints(sim_ds, tmp_path):
    """A YOLOv5-6D LINEMOD folder: JPEGImages/, 21-number labels, a .data file with one K and the mesh in metres."""
    ds = read_dataset(sim_ds)
    frames = [f for f in ds.splits["train"] if f.objects[0].class_id == 0][:3]
    K = frames[0].K
    root = tmp_path / "LINEMOD" / "cube"
    (root / "JPEGImages").mkdir(parents=True)
    (root / "labels").mkdir()
    names = []
    for fr in frames:
        img = cv2.imread(str(fr.image_path))
        cv2.imwrite(str(root / "JPEGImages" / f"{fr.frame}.png"), img)
        o = fr.objects[0]
        # the same pose seen through the one K of the folder
        kp = project(K, o.T_src_from_obj, ds.objects[0].keypoints_mm) / [240, 186]
        ext = kp.max(0) - kp.min(0)
        (root / "labels" / f"{fr.frame}.txt").write_text(" ".join(f"{v:.12g}" for v in [0, *kp.ravel(), *ext]))
        names.append(f"JPEGImages/{fr.frame}.png")
    (root / "train.txt").write_text("\n".join(names) + "\n")
    import shutil

    shutil.copy(sim_ds / "models" / "cube.ply", root / "cube.ply")
    (root / "cube.data").write_text(f"train = train.txt\nmesh = cube.ply\ndiam = 0.03\nfx = {K[0, 0]}\n"
                                    f"fy = {K[1, 1]}\nu0 = {K[0, 2]}\nv0 = {K[1, 2]}\nwidth = 240\nheight = 186\n")
    lm = read_dataset(root / "cube.data")
    assert lm.channels == 3 and lm.objects[0].diameter_mm == pytest.approx(30.0)
    for fr, got in zip(frames, lm.split("train")):
        np.testing.assert_allclose(got.objects[0].T_src_from_obj, fr.objects[0].T_src_from_obj, atol=1e-4)
    (root / "cube.data").write_text("train = train.txt\nmesh = cube.ply\n")
    with pytest.raises(ConfigError, match="diam"):
        read_dataset(root / "cube.data")


def test_a_discrete_symmetry_travels_whole_to_the_reader_bop_and_the_metrics(tmp_path, cube):
    """One Symmetry value: what the instrument declares is what dataset.yaml, BOP's models_info and the reader
    carry, and MSSD minimises over its rotations (a turn of the symmetric cube by 90 deg costs nothing)."""
    from dataclasses import replace

    from xray6d.calibration.instrument import SymmetrySpec
    from xray6d.calibration.rotations import rotation_about
    from xray6d.model.metrics import extreme_points, mssd_mspd

    turns = [np.eye(4)] + [np.eye(4) for _ in range(3)]
    for k in (1, 2, 3):
        turns[k][:3, :3] = rotation_about("z", k * np.pi / 2)
    sym_cube = replace(cube, symmetry=SymmetrySpec(kind="discrete", transforms=[t.tolist() for t in turns]))
    T = np.eye(4)
    T[:3, 3] = [0, 0, 700]
    with DatasetWriter(tmp_path / "ds", [sym_cube]) as w:
        for name in ("a", "b"):
            w.add(name, np.full((256, 256), 2000, np.uint16), np.array([[2000.0, 0, 128], [0, 2000.0, 128], [0, 0, 1]]),
                  (0.3, 0.3), [(0, T)])
        w.finish({"train": ["a"], "val": ["b"]})
    ds = read_dataset(tmp_path / "ds")
    sym = ds.objects[0].symmetry
    assert sym.kind == "discrete" and ds.objects[0].symmetric
    np.testing.assert_allclose(sym.transforms, np.array(turns), atol=1e-9)
    info = json.loads((tmp_path / "ds" / "bop" / "models" / "models_info.json").read_text())["1"]
    np.testing.assert_allclose(np.array(info["symmetries_discrete"]).reshape(-1, 4, 4), np.array(turns), atol=1e-9)
    R = np.eye(4)
    R[:3, :3] = rotation_about("z", np.pi / 2)
    pts = extreme_points(ds.objects[0].points_mm)
    K = np.diag([2000.0, 2000.0, 1.0])
    assert mssd_mspd(pts, K, T, T @ R, sym.rotations())[0] < 1e-9
    assert mssd_mspd(pts, K, T, T @ R, Symmetry().rotations())[0] > 10.0


@given(kind=st.sampled_from(["none", "continuous", "discrete"]),
       axis=st.tuples(*[st.floats(-1, 1, allow_nan=False)] * 3).filter(lambda a: np.linalg.norm(a) > 0.1),
       angle=st.floats(0.1, 3.0))
@settings(max_examples=40, deadline=None)
def test_symmetry_records_round_trip(kind, axis, angle):
    from xray6d.calibration.rotations import axis_angle_to_matrix

    T = np.eye(4)
    T[:3, :3] = axis_angle_to_matrix(axis, angle)
    sym = Symmetry(kind, axis if kind == "continuous" else None, [np.eye(4), T] if kind == "discrete" else None)
    back = Symmetry.from_record(yaml.safe_load(yaml.safe_dump(sym.record())))
    assert back.kind == sym.kind and back.symmetric == (kind != "none")
    np.testing.assert_allclose(back.rotations(7.0), sym.rotations(7.0), atol=1e-8)
    # the older pair of fields: an axis is continuous, a bare "symmetric" discrete, neither no symmetry
    assert Symmetry.from_record(None, True, axis).kind == "continuous"
    assert Symmetry.from_record(None, True, None).kind == "discrete"
    assert Symmetry.from_record(None, False, None).kind == "none"
