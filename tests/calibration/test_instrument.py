import itertools
import subprocess
import sys

import numpy as np
import pytest

from tests.conftest import FIXTURES, ROOT


def test_meshes_in_repo_match_their_generator():
    r = subprocess.run([sys.executable, str(FIXTURES / "objects" / "make_meshes.py"), "--check"],
                       capture_output=True, text=True, cwd=ROOT)
    assert r.returncode == 0, r.stderr


def winding_number(mesh, p):
    """Generalised winding number of point p (1 inside a closed outward mesh, 0 outside): van Oosterom and
    Strackee's solid angles summed over the triangles, divided by 4 pi."""
    a, b, c = (mesh.vertices[mesh.faces[:, i]] - p for i in range(3))
    la, lb, lc = (np.linalg.norm(x, axis=1) for x in (a, b, c))
    num = np.einsum("ij,ij->i", a, np.cross(b, c))
    den = la * lb * lc + np.einsum("ij,ij->i", a, b) * lc + np.einsum("ij,ij->i", b, c) * la \
        + np.einsum("ij,ij->i", c, a) * lb
    return 2 * np.arctan2(num, den).sum() / (4 * np.pi)


def test_cube_model(cube):
    assert np.allclose(cube.bbox_mm, [[-15] * 3, [15] * 3])
    kp = cube.keypoints
    assert kp.shape == (9, 3) and np.allclose(kp[0], 0)
    # DESIGN §8 order: x slowest, z fastest.
    assert np.allclose(kp[1], [-15, -15, -15]) and np.allclose(kp[2], [-15, -15, 15])
    assert np.allclose(kp[3], [-15, 15, -15]) and np.allclose(kp[5], [15, -15, -15]) and np.allclose(kp[8], [15] * 3)
    assert np.isclose(cube.diameter_mm, 30 * np.sqrt(3))
    assert cube.threshold_diameter_mm == 30.0
    assert not cube.is_symmetric
    body, markers = cube.parts
    assert body.material == "PMMA" and markers.displaces == "body"
    assert np.isclose(markers.mu_effective_per_mm, markers.mu_per_mm - body.mu_per_mm)
    assert np.isclose(body.mesh.volume, 30**3)


def _cube_rotations():
    mats = []
    for perm in itertools.permutations(range(3)):
        for signs in itertools.product((-1, 1), repeat=3):
            R = np.zeros((3, 3))
            R[range(3), perm] = signs
            if np.linalg.det(R) > 0:
                mats.append(R)
    return mats


def test_cube_markers_break_every_cube_symmetry(cube):
    markers = cube.parts[1].mesh
    centres = np.array([c.vertices.mean(axis=0) for c in markers.split(only_watertight=True)])
    assert len(centres) >= 4
    rots = _cube_rotations()
    assert len(rots) == 24
    for R in (R for R in rots if not np.allclose(R, np.eye(3))):
        moved = centres @ R.T
        d = np.linalg.norm(moved[:, None] - centres[None], axis=-1).min(axis=1)
        assert d.max() > 1.0, f"rotation {R.tolist()} maps the markers onto themselves"


def test_screw_model(screw):
    ext = screw.bbox_mm[1] - screw.bbox_mm[0]
    assert np.allclose(ext, [6.88, 6.88, 34.3], atol=1e-3)
    assert screw.is_symmetric and screw.symmetry.axis == (0.0, 0.0, 1.0)
    assert screw.threshold_diameter_mm == 34.3
    m = screw.parts[0].mesh
    assert m.is_watertight and m.volume > 0 and m.euler_number == 0  # genus 1: the cannulation goes through
    assert 30_000 < len(m.faces) < 45_000
    # The cannulation is hollow: points on the axis are outside, points in the shaft wall are inside.
    assert abs(winding_number(m, [0, 0, 0.0])) < 1e-6
    assert abs(winding_number(m, [0.9, 0, 5.0]) - 1) < 1e-6
    # Rotational symmetry: the hull's radius about z is the head's everywhere.
    r = np.hypot(m.vertices[:, 0], m.vertices[:, 1])
    assert np.isclose(r.max(), 3.44, atol=1e-3)


def test_titanium_screw_shares_the_mesh():
    from xray6d.calibration.instrument import load_instrument

    ti = load_instrument(FIXTURES / "objects" / "screw_ti.yaml")
    assert ti.parts[0].material.startswith("titanium") and ti.parts[0].mu_per_mm < 0.3


def test_stl_and_obj_load_like_ply(tmp_path, cube):
    from xray6d.calibration.instrument import load_mesh

    for suffix in (".stl", ".obj"):
        p = tmp_path / f"body{suffix}"
        cube.parts[0].mesh.export(p)
        m = load_mesh(p, "mm", "parts.0.mesh")
        assert np.allclose(m.bounds, cube.parts[0].mesh.bounds) and np.isclose(m.volume, 27000)


def test_fiducials_must_name_a_part_beside_the_body(tmp_path):
    from xray6d.errors import ConfigError
    from xray6d.calibration.instrument import load_instrument

    src = (FIXTURES / "objects" / "cube.yaml").read_text().replace("meshes/", str(FIXTURES / "objects/meshes") + "/")
    bad = tmp_path / "cube.yaml"
    bad.write_text(src.replace("fiducials: markers", "fiducials: balls"))
    with pytest.raises(ConfigError, match="fiducials names unknown part 'balls'; parts: \\['body', 'markers'\\]"):
        load_instrument(bad)


@pytest.mark.parametrize("name", ["cube", "screw"])
def test_an_instrument_pickled_to_a_worker_is_the_same_instrument(name, request):
    # Labeling sends the instrument to its worker processes; the mesh goes as its vertices and faces only.
    import pickle

    from xray6d.calibration.raster import silhouette
    from xray6d.calibration.frames import make_transform

    inst = request.getfixturevalue(name)
    back = pickle.loads(pickle.dumps(inst))
    for a, b in zip(inst.parts, back.parts, strict=True):
        assert (a.name, a.material, a.mu_per_mm, a.displaces, a.mu_effective_per_mm) == \
            (b.name, b.material, b.mu_per_mm, b.displaces, b.mu_effective_per_mm)
        assert np.array_equal(a.mesh.vertices, b.mesh.vertices) and np.array_equal(a.mesh.faces, b.mesh.faces)
        assert b.mesh.is_watertight and np.isclose(a.mesh.volume, b.mesh.volume)
    assert back.diameter_mm == inst.diameter_mm and np.array_equal(back.keypoints, inst.keypoints)
    if inst.fiducials is not None:
        assert np.allclose(back.fiducials_mm, inst.fiducials_mm)
    K = np.array([[2000.0, 0, 480], [0, 2000.0, 371], [0, 0, 1]])
    T = make_transform(np.eye(3), [3.0, -2.0, 700.0])
    masks = [silhouette([p.mesh for p in m.parts if p.displaces is None], T, K, (960, 742)) for m in (inst, back)]
    assert masks[0].any() and np.array_equal(*masks)
