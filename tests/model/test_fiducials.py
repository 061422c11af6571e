"""Reading the cube's steel balls in simulated X-rays: the true pose among the 24 its body cannot tell apart, and
the pose refined on the balls, against the simulator's truth."""

from pathlib import Path

import numpy as np
import pytest
import yaml
from scipy.spatial.transform import Rotation

from xray6d.errors import ConfigError
from xray6d.hardware.sim.oracle import SimGeometry, make_sim_dataset
from xray6d.dataset.reader import read_dataset
from xray6d.model.data import read_image
from xray6d.model.fiducials import _centroid, _fit, _without_worst, resolve
from xray6d.model.geometry import view_poses
from xray6d.model.infer import detections
from xray6d.model.metrics import add

ROOT = Path(__file__).resolve().parents[2]
CUBE_MARKERS_MM = [(-9.0, -9.0, -9.0), (9.0, -9.0, 4.0), (-4.0, 8.0, 9.0), (6.0, 5.0, -7.0), (0.0, -2.0, 1.0)]


@pytest.fixture(scope="module")
def cube_frames(tmp_path_factory):
    """Eight full-size frames (960x742) of the cube at the default geometry, fully in view."""
    out = tmp_path_factory.mktemp("fid") / "cube"
    make_sim_dataset(out, [ROOT / "fixtures/objects/cube.yaml"], 8, SimGeometry(), seed=11, val_fraction=0.5)
    return read_dataset(out)


def _angle_deg(Ra, Rb):
    return float(np.degrees(Rotation.from_matrix(Ra.T @ Rb).magnitude()))


def _member(T, o, k):
    """One of the 48 poses the whole-frame network may predict for the cube (view_poses: the body's 24 rotations
    and their mirrors in depth); k >= 24 is a mirror."""
    return view_poses(T, o)[int(k) % 48]


def _perturbed(T, rng, deg, mm):
    out = T.copy()
    # A turn of exactly deg about a random axis (a normal draw's length would reach twice deg now and then).
    axis = rng.normal(size=3)
    out[:3, :3] = Rotation.from_rotvec(axis / np.linalg.norm(axis) * np.deg2rad(deg)).as_matrix() @ T[:3, :3]
    out[:3, 3] += rng.normal(size=3) * mm / np.sqrt(3)
    return out


def test_the_dataset_carries_the_cubes_fiducials_and_its_24_body_symmetries(cube, screw, cube_frames):
    o = cube_frames.objects[0]
    np.testing.assert_allclose(o.fiducials_mm, CUBE_MARKERS_MM, atol=1e-6)
    assert o.fiducial_diameter_mm == pytest.approx(2.0, rel=0.02)
    assert len(o.body_symmetries) == 24 and np.allclose(o.body_symmetries[0], np.eye(3))
    # Each is a symmetry of the body and none but the identity maps the balls onto themselves.
    body = next(p.mesh.vertices for p in cube.parts if p.name == "body")
    for S in o.body_symmetries:
        moved = np.round(body @ S.T, 6)
        assert {tuple(v) for v in moved} == {tuple(v) for v in np.round(body, 6)}
    balls = np.asarray(CUBE_MARKERS_MM)
    fixed = [np.allclose(np.sort(balls @ S.T, axis=0), np.sort(balls, axis=0)) for S in o.body_symmetries]
    assert fixed == [True] + [False] * 23
    assert screw.fiducials_mm is None and screw.body_symmetries is None


def test_every_mirrored_member_is_read_back_to_the_true_pose(cube_frames):
    """From each of the 24 mirrors in depth (view_poses), which cast the cube's shadow but are no rotation of it,
    the balls give back the labeled pose: the reader's candidates include the mirrors."""
    o = cube_frames.objects[0]
    assert o.fiducials.point_symmetric
    fr = cube_frames.split("val")[0]
    image = read_image(fr.image_path, 1)
    T = fr.objects[0].T_src_from_obj
    for k in range(24, 48):
        r = resolve(image, fr.K, _member(T, o, k), o.fiducials)
        assert r.refined and add(o.points_mm, T, r.T_src_from_obj) < 0.5, k


@pytest.mark.parametrize("deg,mm", [(0.0, 0.0), (3.0, 2.0), (6.0, 4.0), (40.0, 4.0)])
def test_the_balls_pick_the_true_pose_from_any_member_and_refine_it(cube_frames, deg, mm):
    """From any of the 48 view poses (a mirror in depth half the time), as far off as the network's poses are, the
    balls give back the labeled pose:
    ``choose`` within the perturbation, ``refine`` within 0.5 mm ADD (0.1d is 3 mm). 40 deg off, no candidate is
    near enough to fit, and the pose comes from the balls alone."""
    o = cube_frames.objects[0]
    fid = o.fiducials
    rng = np.random.default_rng(int(deg * 10 + mm))
    frames = cube_frames.split("train") + cube_frames.split("val")
    adds = []
    for fr in frames:
        image = read_image(fr.image_path, 1)
        T = fr.objects[0].T_src_from_obj
        start = _perturbed(_member(T, o, rng.integers(48)), rng, deg, mm)
        chosen = resolve(image, fr.K, start, fid, refine=False)
        if deg < 10:
            assert _angle_deg(chosen.T_src_from_obj[:3, :3], T[:3, :3]) < deg + 5, fr.frame
        refined = resolve(image, fr.K, start, fid, refine=True)
        assert refined.refined and refined.matched >= 4, fr.frame
        adds.append(add(o.points_mm, T, refined.T_src_from_obj))
    assert max(adds) < 0.5, adds
    assert np.median(adds) < 0.3, adds


def test_a_balls_centre_does_not_depend_on_where_its_search_starts(cube_frames):
    """The centroid's disk is re-centred on its own estimate: from any of the four pixels around a ball's centre
    (where its peak may lie), the centre comes out the same to 0.01 px, and within 0.15 px of its projected truth.
    A disk held where the search started moved it by 0.1-0.2 px, which PnP turned into 1-2 mm of depth."""
    from xray6d.calibration.xray import project

    o = cube_frames.objects[0]
    fid = o.fiducials
    checked = 0
    for fr in cube_frames.split("train") + cube_frames.split("val"):
        image = read_image(fr.image_path, 1)
        T = fr.objects[0].T_src_from_obj
        truth = project(fr.K, T, fid.centres_mm)
        r = float(np.sqrt(fr.K[0, 0] * fr.K[1, 1])) * fid.diameter_mm / 2 / T[2, 3]
        gaps = np.linalg.norm(truth[:, None] - truth[None], axis=-1) + np.eye(len(truth)) * 1e9
        for k in np.flatnonzero(gaps.min(axis=1) > 4 * r):  # a ball with no neighbour in its ring
            x, y = np.floor(truth[k]).astype(int)
            found = np.array([_centroid(image, x + dx, y + dy, r) for dx in (0, 1) for dy in (0, 1)])
            assert np.ptp(found, axis=0).max() < 0.01, (fr.frame, k, found)
            assert np.linalg.norm(found.mean(axis=0) - truth[k]) < 0.15, (fr.frame, k)
            checked += 1
    assert checked >= 20


def test_the_refined_pose_does_not_depend_on_the_start(cube_frames):
    """From starts as far off as a network's (15 deg, 10 mm, 30 % of depth), the refined pose is the one the
    labeled pose's own start gives, to 0.2 mm ADD: the search's start no longer leaks into the blob centres."""
    o = cube_frames.objects[0]
    fid = o.fiducials
    rng = np.random.default_rng(5)
    for fr in cube_frames.split("train") + cube_frames.split("val"):
        image = read_image(fr.image_path, 1)
        T = fr.objects[0].T_src_from_obj
        at_truth = resolve(image, fr.K, T, fid).T_src_from_obj
        for _ in range(3):
            start = _perturbed(_member(T, o, rng.integers(48)), rng, 15.0, 10.0)
            start[:3, 3] *= 1 + rng.uniform(-0.3, 0.3)
            moved = resolve(image, fr.K, start, fid).T_src_from_obj
            assert add(o.points_mm, at_truth, moved) < 0.2, fr.frame


def _cuts_to_three_balls(image, K, T, fid):
    """The frame cut at each edge, vertical or horizontal, that leaves exactly three balls in view, each over a
    diameter inside, the other two over a diameter outside, and the body's shadow cut across: a list of (image, K)
    of the cuts. Cutting shifts the principal point and nothing else."""
    from xray6d.calibration.xray import project

    p = project(K, T, fid.centres_mm)
    d = float(np.sqrt(K[0, 0] * K[1, 1])) * fid.diameter_mm / T[2, 3]
    out = []
    for axis in (0, 1):
        u = np.sort(p[:, axis])
        for lo, hi, keep_low in ((u[1], u[2], False), (u[2], u[3], True)):
            if hi - lo <= 2.5 * d:
                continue
            x = int(round((lo + hi) / 2))
            Kc = K.copy()
            if keep_low:
                cut = image[:, :x] if axis == 0 else image[:x]
            else:
                cut = image[:, x:] if axis == 0 else image[x:]
                Kc[axis, 2] -= x
            out.append((np.ascontiguousarray(cut), Kc))
    return out


def test_three_balls_at_the_frames_edge_and_the_bodys_shadow_give_the_pose(cube_frames):
    """An object cut by the frame's edge with three balls left in view (8 cuts of the 8 frames): no pose fits four,
    so without the body the reader keeps the network's pose (27-216 mm ADD here; before two balls on one blob
    stopped counting as two, it "fitted" two of the cuts 100 mm off); with the body's mesh, the pose among those
    three balls allow whose shadow explains the image best comes back within 0.1d (3 mm) of the truth, from starts
    as far off as a network's (measured: 0.03-0.63 mm)."""
    from xray6d.model.register import Mesh

    o = cube_frames.objects[0]
    fid, body = o.fiducials, Mesh.of(o)
    rng = np.random.default_rng(3)
    adds, alone = [], []
    for fr in cube_frames.split("train") + cube_frames.split("val"):
        T = fr.objects[0].T_src_from_obj
        for image, K in _cuts_to_three_balls(read_image(fr.image_path, 1), fr.K, T, fid):
            start = _perturbed(_member(T, o, rng.integers(48)), rng, 6.0, 4.0)
            start[:3, 3] *= 1 + rng.uniform(-0.3, 0.3)
            without = resolve(image, K, start, fid)
            assert not without.refined and not without.outline, fr.frame
            alone.append(add(o.points_mm, T, without.T_src_from_obj))
            r = resolve(image, K, start, fid, body=body)
            assert r.refined and r.outline and r.matched == 3, fr.frame
            adds.append(add(o.points_mm, T, r.T_src_from_obj))
    assert len(adds) >= 8
    assert max(adds) < 3.0, adds
    assert np.median(adds) < 1.0, adds
    assert np.median(alone) > 3.0, alone


@pytest.mark.parametrize("ball", range(5))
def test_one_ball_pulled_off_its_centre_is_left_out_of_the_fit(cube_frames, ball):
    """Blobs at the balls' exact projections but one 2 px off (a ball over the body's edge): the fit on all five
    spreads the error and misses the pose; without the worst, the pose comes back to 0.05 mm ADD."""
    from xray6d.calibration.xray import project

    o = cube_frames.objects[0]
    fid = o.fiducials
    fr = cube_frames.split("val")[0]
    T = fr.objects[0].T_src_from_obj
    blobs = project(fr.K, T, fid.centres_mm)
    blobs[ball] += [0.0, 2.0]
    d_px = float(np.sqrt(fr.K[0, 0] * fr.K[1, 1])) * fid.diameter_mm / T[2, 3]
    on_all = _fit(fr.K, T, fid.centres_mm, blobs, T)
    kept = _without_worst(fr.K, on_all, blobs, fid.centres_mm, d_px, 0.75 * d_px)
    assert add(o.points_mm, T, on_all) > 0.3
    assert add(o.points_mm, T, kept) < 0.05
    # Where every blob is where its ball projects, nothing is left out.
    exact = project(fr.K, T, fid.centres_mm)
    np.testing.assert_array_equal(_without_worst(fr.K, T, exact, fid.centres_mm, d_px, 0.75 * d_px), T)


def test_without_balls_in_the_image_the_pose_is_left_alone(cube_frames):
    o = cube_frames.objects[0]
    fid = o.fiducials
    fr = cube_frames.split("val")[0]
    T = _member(fr.objects[0].T_src_from_obj, o, 30)
    blank = np.full((742, 960), 0.8, np.float32)
    r = resolve(blank, fr.K, T, fid)
    assert r.matched == 0 and not r.refined
    np.testing.assert_array_equal(r.T_src_from_obj, T)


def test_detections_read_the_balls_as_predict_pose_and_eval_pose_do(cube_frames):
    """The shared post-processing path: keypoints of a mirrored member in a letterboxed input come out as the
    labeled pose with ``refine``, as that member with ``off``."""
    from xray6d.model.geometry import letterbox_matrix, rect_size
    from xray6d.calibration.xray import project

    o = cube_frames.objects[0]
    fr = cube_frames.split("val")[1]
    T = fr.objects[0].T_src_from_obj
    Tc = _member(T, o, 37)
    A, _ = letterbox_matrix(fr.image_size, rect_size(fr.image_size, 384))
    K_in = A @ fr.K
    kp = project(K_in, Tc, o.keypoints_mm)[None]
    conf, cls = np.array([0.9]), np.ones((1, 1))
    image = read_image(fr.image_path, 1)
    off = detections(kp, conf, cls, K_in, A, [o], 0.0, image, "off")[0]
    assert off.fiducials is None and add(o.points_mm, Tc, off.T_src_from_obj) < 0.01
    ref = detections(kp, conf, cls, K_in, A, [o], 0.0, image, "refine")[0]
    assert ref.fiducials.refined and add(o.points_mm, T, ref.T_src_from_obj) < 0.5
    with pytest.raises(ValueError, match="allowed: refine, choose, off"):
        detections(kp, conf, cls, K_in, A, [o], 0.0, image, "guess")


def test_a_body_symmetry_that_is_not_a_rotation_is_refused_by_name(cube_frames, tmp_path):
    meta = yaml.safe_load((cube_frames.root / "dataset.yaml").read_text())
    meta["fiducials"][0]["body_symmetries"][1] = [1, 0, 0, 0, 1, 0, 0, 0, -1]  # a mirror
    bad = cube_frames.root / "bad.yaml"
    bad.write_text(yaml.safe_dump(meta))
    with pytest.raises(ConfigError, match=r"fiducials\[0\]\.body_symmetries\[1\] is not a rotation"):
        read_dataset(bad)
