"""Every loader (board, object, C-arm model, lab) raises a typed error naming the file and the field."""

import shutil

import numpy as np
import pytest
import trimesh
import yaml

from xray6d.calibration.carm import load_carm
from xray6d.calibration.charuco import load_board
from xray6d.errors import ConfigError, MeshError
from xray6d.calibration.instrument import load_instrument
from xray6d.hardware.sim.lab import SimulatedLab
from tests.conftest import FIXTURES


def _write(tmp_path, name, data):
    p = tmp_path / name
    p.write_text(yaml.safe_dump(data))
    return p


def _board(**over):
    d = yaml.safe_load((FIXTURES / "boards" / "charuco_9x7_25mm.yaml").read_text())
    d.update(over)
    return d


@pytest.mark.parametrize("over, field, words", [
    ({"squares_y": 6}, "squares_y", "must be odd"),
    ({"dictionary": "DICT_9X9_1"}, "dictionary", "allowed: DICT_"),
    ({"marker_mm": 30.0}, "<root>", "smaller than square_mm"),
    ({"squares_x": "many"}, "squares_x", "integer"),
    ({"colour": "red"}, "colour", "unknown key"),
    ({"square_mm": -1}, "square_mm", "greater than 0"),
])
def test_board_errors(tmp_path, over, field, words):
    p = _write(tmp_path, "b.yaml", _board(**over))
    with pytest.raises(ConfigError) as e:
        load_board(p)
    assert e.value.field == field and str(p) in str(e.value) and words in str(e.value)


def test_board_corners_follow_opencv_board_frame():
    b = load_board(FIXTURES / "boards" / "charuco_9x7_25mm.yaml")
    assert b.corners_board.shape == (48, 3)
    assert np.allclose(b.corners_board[0], [25, 25, 0]) and np.allclose(b.corners_board[1], [50, 25, 0])
    assert np.allclose(b.corners_board[8], [25, 50, 0])  # ids run along x first, y grows downwards


def test_carm_errors(tmp_path):
    d = yaml.safe_load((FIXTURES / "carm" / "generic_ceiling.yaml").read_text())
    d["sid_mm"] = {"min": 1300, "max": 1000}
    with pytest.raises(ConfigError, match="sid_mm: .*must not exceed max") as e:
        load_carm(_write(tmp_path, "c.yaml", d))
    assert e.value.field == "sid_mm"
    d = yaml.safe_load((FIXTURES / "carm" / "generic_ceiling.yaml").read_text())
    d["rotation_order"] = "xxy"
    with pytest.raises(ConfigError, match="rotation_order 'xxy' unknown"):
        load_carm(_write(tmp_path, "c.yaml", d))
    with pytest.raises(ConfigError, match="file not found"):
        load_carm(tmp_path / "none.yaml")
    (tmp_path / "bad.yaml").write_text("name: [unclosed\n")
    with pytest.raises(ConfigError, match="not valid YAML"):
        load_carm(tmp_path / "bad.yaml")


def test_carm_geometry_at_rest_and_rotated():
    c = load_carm(FIXTURES / "carm" / "generic_ceiling.yaml")
    T = c.T_iso_from_src(0, 0, 0)
    assert np.allclose(T.t, [0, 0, -750]) and np.allclose(T.R, np.eye(3))
    # rx = 90 swings the source about the iso x axis: from below the isocentre to +y (right-handed).
    assert np.allclose(c.T_iso_from_src(90, 0, 0).t, [0, 750, 0], atol=1e-9)
    # The central ray always passes through the isocentre.
    for angles in [(10, -20, 30), (-45, 45, 170)]:
        T = c.T_iso_from_src(*angles)
        assert np.allclose(T.inverse() @ np.zeros(3), [0, 0, 750])


def _object_dir(tmp_path):
    d = tmp_path / "objects"
    shutil.copytree(FIXTURES / "objects", d)
    return d


def test_metres_declared_as_mm_is_refused(tmp_path):
    d = _object_dir(tmp_path)
    m = trimesh.load(d / "meshes" / "cube_body.ply")
    m.apply_scale(0.001)
    m.export(d / "meshes" / "cube_m.stl")
    spec = {"name": "c", "unit": "mm", "size_mm": [30, 30, 30],
            "parts": [{"name": "body", "mesh": "meshes/cube_m.stl", "material": "PMMA", "mu_per_mm": 0.02}]}
    with pytest.raises(MeshError, match="looks like it is in m, so set unit: m") as e:
        load_instrument(_write(d, "c.yaml", spec))
    assert e.value.field == "size_mm"
    spec["unit"] = "m"
    model = load_instrument(_write(d, "c.yaml", spec))
    assert np.allclose(model.bbox_mm, [[-15] * 3, [15] * 3])
    # Without size_mm, a 0.03 mm "instrument" is still refused as implausible.
    spec.pop("size_mm")
    spec["unit"] = "mm"
    with pytest.raises(MeshError, match="implausible"):
        load_instrument(_write(d, "c.yaml", spec))


def test_open_mesh_and_bad_parts_are_refused(tmp_path):
    d = _object_dir(tmp_path)
    m = trimesh.creation.box(extents=(10, 10, 10))
    trimesh.Trimesh(m.vertices, m.faces[:-1], process=False).export(d / "open.obj")
    spec = {"name": "o", "unit": "mm", "parts": [{"name": "a", "mesh": "open.obj", "material": "x", "mu_per_mm": 1}]}
    with pytest.raises(MeshError, match="not closed") as e:
        load_instrument(_write(d, "o.yaml", spec))
    assert e.value.field == "parts.0.mesh"
    spec["parts"][0]["mesh"] = "missing.ply"
    with pytest.raises(MeshError, match="not found"):
        load_instrument(_write(d, "o.yaml", spec))
    spec["parts"][0].update(mesh="open.obj", displaces="nothing")
    with pytest.raises(ConfigError, match="displaces unknown part"):
        load_instrument(_write(d, "o.yaml", spec))
    spec["parts"][0].pop("displaces")
    spec["symmetry"] = {"kind": "continuous"}
    with pytest.raises(ConfigError, match="symmetry: .*needs a non-zero axis"):
        load_instrument(_write(d, "o.yaml", spec))


def test_off_centre_mesh_is_recentred(tmp_path):
    d = _object_dir(tmp_path)
    m = trimesh.creation.box(extents=(10, 20, 30))
    m.apply_translation([100, 5, -7])
    m.export(d / "box.obj")
    spec = {"name": "b", "unit": "mm", "parts": [{"name": "a", "mesh": "box.obj", "material": "x", "mu_per_mm": 1}]}
    model = load_instrument(_write(d, "b.yaml", spec))
    assert np.allclose(model.bbox_mm, [[-5, -10, -15], [5, 10, 15]])
    assert np.allclose(model.T_obj_from_mesh[:3, 3], [-100, -5, 7])


def test_lab_errors(tmp_path):
    d = yaml.safe_load((FIXTURES / "lab" / "default.yaml").read_text())
    d["carm"] = str(FIXTURES / "carm" / "nope.yaml")
    for k in ("board", "knobs"):
        d[k] = str((FIXTURES / "lab" / d[k]).resolve())
    with pytest.raises(ConfigError, match="nope.yaml: <file>: file not found"):
        SimulatedLab.from_file(_write(tmp_path, "lab.yaml", d))
    d["carm"] = str(FIXTURES / "carm" / "generic_ceiling.yaml")
    d["camera"]["K"] = [[1, 0], [0, 1]]
    with pytest.raises(ConfigError, match="camera.K"):
        SimulatedLab.from_file(_write(tmp_path, "lab.yaml", d))
