"""A screw's pose from the points its X-ray determines (model.axis): the profile read from its mesh, targets that
move continuously with the pose, the pose solved back from them exactly (either depth root, any K), to 0.1d from
points with a network's noise, inside ``detections``, and a point run on screw frames that writes the maps' layout
and the axis into its checkpoint."""

import numpy as np
import pytest
import trimesh
from hypothesis import given, settings, strategies as st
from scipy.spatial.transform import Rotation

from xray6d.calibration.instrument import object_model
from xray6d.calibration.xray import project
from xray6d.dataset.reader import read_dataset
from xray6d.errors import ConfigError
from xray6d.hardware.sim.oracle import make_sim_dataset
from xray6d.model.axis import KINDS, MAPS, AxisProfile, axis_profile, consensus, distinct, solve_axes, solve_axis
from xray6d.model.checkpoint import load_checkpoint, save_checkpoint
from xray6d.model.config import TrainConfig
from xray6d.model.infer import PoseEstimator, detections
from xray6d.model.metrics import add_s, rotation_error_deg
from xray6d.model.geometry import zoom_matrix
from xray6d.model.points import VIEW_SCALES, VIEWS, PointResult, PointStage, point_layout, point_slots, slot_maps
from xray6d.model.train import train

from .conftest import ROOT, TINY_GEO


@pytest.fixture(scope="module")
def screw_class(screw):
    return object_model(screw)


def _K(rng):
    f = rng.uniform(2000, 7000)
    return np.array([[f, 0, rng.uniform(400, 560)], [0, f * rng.uniform(0.98, 1.02), rng.uniform(300, 440)],
                     [0, 0, 1.0]])


def _pose(rng, tilt_deg=(5.0, 60.0), head_far=None):
    """A screw pose whose axis makes ``tilt_deg`` with the ray to it, the head farther from the source (or
    nearer; random where None), any turn about the axis, 600-800 mm from the source."""
    t = np.array([rng.uniform(-40, 40), rng.uniform(-40, 40), rng.uniform(600, 800)])
    ray = t / np.linalg.norm(t)
    side = np.cross(ray, rng.normal(size=3))
    side /= np.linalg.norm(side)
    tilt = np.radians(rng.uniform(*tilt_deg))
    v = np.cos(tilt) * ray + np.sin(tilt) * side
    far = rng.random() < 0.5 if head_far is None else head_far
    v = v if far else -v  # obj +z (the head) along v
    R = Rotation.align_vectors([v], [[0.0, 0.0, 1.0]])[0].as_matrix()
    R = R @ Rotation.from_euler("z", rng.uniform(-180, 180), degrees=True).as_matrix()
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    return T


def _maps(points, rng):
    """The points as the point stage gives them: per kind, the pairs in either order."""
    out = []
    for k in range(MAPS):
        p = points[[i for i, kind in enumerate(KINDS) if kind == k]]
        out.append((p[rng.permutation(len(p))], np.ones(len(p))))
    return out


def test_the_screws_profile_is_read_from_its_mesh_either_way_up(screw_class):
    prof = axis_profile(screw_class)
    assert prof.axis == (0.0, 0.0, 1.0)
    assert prof.head_s == pytest.approx(17.15, abs=1e-3) and prof.tip_s == pytest.approx(-17.15, abs=1e-3)
    assert prof.rim_r == pytest.approx(3.44, abs=1e-3) and 13.5 < prof.rim_s < 15.5  # the head: 6.88 mm across
    assert prof.shaft_r == pytest.approx(1.75, abs=0.01) and prof.shaft_s == pytest.approx(-10.29, abs=0.01)
    flipped = AxisProfile.of(screw_class.points_mm * [1, 1, -1], (0.0, 0.0, 1.0))
    assert flipped.axis == (0.0, 0.0, -1.0) and flipped.rim_r == prof.rim_r
    assert flipped.head_s == pytest.approx(prof.head_s) and flipped.rim_s == pytest.approx(prof.rim_s)
    disc = trimesh.creation.cylinder(radius=10.0, height=3.0).vertices
    assert AxisProfile.of(disc, (0.0, 0.0, 1.0)) is None
    assert AxisProfile.from_record(prof.record()) == prof


def test_the_layout_gives_a_screw_four_maps_after_a_cubes_one(screw_class, cube):
    cube_class = object_model(cube)
    layout = point_layout([cube_class, screw_class])
    assert layout == [(0, 1), (1, MAPS)] and point_slots([cube_class, screw_class]) == 6
    assert slot_maps(layout, np.array([1, 0]), 6).tolist() == [[1, 2, 3, 3, 4, 4], [0, 0, 0, 0, 0, 0]]
    no_mesh = type(screw_class)(screw_class.name, screw_class.diameter_mm, None, screw_class.keypoints_mm,
                                screw_class.symmetry)
    assert point_layout([no_mesh]) == [(0, 0)] and point_slots([no_mesh]) == 0


def test_the_view_points_move_continuously_with_the_pose(screw_class):
    """A sweep of 0.25 degree steps from 40 degrees off the ray to 40 degrees the other way: each map's points,
    as the set its heatmap shows, step by what the turn moves the body and never jump; nor where the axis
    passes the ray, where the head's pair changes which of its points is which."""
    prof = axis_profile(screw_class)
    K = np.array([[4000.0, 0, 480], [0, 4000.0, 371], [0, 0, 1]])
    steps = []
    for a in np.arange(-40.0, 40.0, 0.25) + 0.125:
        T = np.eye(4)
        T[:3, :3] = Rotation.from_euler("x", a, degrees=True).as_matrix()
        T[:3, 3] = [0.0, 0.0, 700.0]
        steps.append(prof.view_points(K, T))
    jumps = []
    for p, q in zip(steps, steps[1:]):
        d = np.abs(p[:2] - q[:2]).max()
        for i in (2, 4):  # a pair is a set: either way round
            d = max(d, min(np.abs(p[i:i + 2] - q[i:i + 2]).max(), np.abs(p[i:i + 2] - q[i:i + 2][::-1]).max()))
        jumps.append(d)
    # 0.25 deg turns a point 17 mm from the centre by 0.075 mm: ~0.5 px at 5.7 px/mm
    assert max(jumps) < 0.6


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2 ** 31 - 1), head_far=st.booleans())
def test_the_pose_comes_back_exactly_from_exact_points(screw_class, seed, head_far):
    prof = axis_profile(screw_class)
    rng = np.random.default_rng(seed)
    K, T = _K(rng), _pose(rng, head_far=head_far)
    start = T.copy()
    start[:3, :3] = Rotation.from_rotvec(rng.normal(size=3) * 0.15).as_matrix() @ T[:3, :3]
    fit = solve_axis(K, prof, _maps(prof.view_points(K, T), rng), start)
    assert fit is not None and fit.matched == 6 and fit.residual_px < 1e-3
    assert fit.root == int(not head_far)  # 1: the tip farther from the source than the head
    np.testing.assert_allclose(prof.pose_points(fit.T_src_from_obj), prof.pose_points(T), atol=1e-6)
    # the axis is exact; the thread's helix makes a turn about it cost up to ~0.05 mm of ADD-S
    assert add_s(screw_class.points_mm, T, fit.T_src_from_obj) < 0.1
    # the turn about the axis is the start's: the least rotation that puts its axis on the fit's
    assert rotation_error_deg(fit.T_src_from_obj[:3, :3], start[:3, :3]) <= rotation_error_deg(
        T[:3, :3], start[:3, :3]) + 1e-6


@pytest.mark.parametrize("seed", range(4))
def test_points_with_a_networks_noise_give_the_pose_to_a_tenth_of_the_diameter(screw_class, seed):
    """0.05 px of noise, a point network's precision in source pixels where its window is 2-3 times finer than
    the source: all within 0.1d, and the depth root right."""
    prof = axis_profile(screw_class)
    rng = np.random.default_rng(100 + seed)
    good = 0
    for _ in range(25):
        K, T = _K(rng), _pose(rng)
        pts = prof.view_points(K, T) + rng.normal(0, 0.05, (6, 2))
        fit = solve_axis(K, prof, _maps(pts, rng), T)
        good += add_s(screw_class.points_mm, T, fit.T_src_from_obj) < 0.1 * screw_class.diameter_mm
    assert good == 25


@pytest.mark.parametrize("seed", range(3))
def test_two_peaks_on_one_edge_are_not_taken_for_a_width(screw_class, seed):
    """A second peak beside the first on the head's edge, scored above the other edge's: a width of 3 px would put
    the screw metres away. The pair is the one that straddles the axis' image and is as wide as its length allows."""
    prof = axis_profile(screw_class)
    rng = np.random.default_rng(40 + seed)
    K, T = _K(rng), _pose(rng, tilt_deg=(30.0, 60.0))
    pts = prof.view_points(K, T)
    maps = _maps(pts, rng)
    along = (pts[0] - pts[1]) / np.linalg.norm(pts[0] - pts[1])
    for kind, i in ((2, 2), (3, 4)):
        beside = pts[i] + 3.0 * along  # on the same edge, 3 px along it
        maps[kind] = (np.stack([pts[i], beside, pts[i + 1]]), np.array([0.9, 0.8, 0.5]))
    fit = solve_axis(K, prof, maps, T)
    assert fit is not None and fit.residual_px < 1e-3
    np.testing.assert_allclose(prof.pose_points(fit.T_src_from_obj), prof.pose_points(T), atol=1e-6)
    # with no peak on the head's other edge its width is gone, and the shaft's gives the pose; without either, none
    maps[2] = (maps[2][0][:2], maps[2][1][:2])
    shaft = solve_axis(K, prof, maps, T)
    assert shaft is not None and shaft.section == 3
    np.testing.assert_allclose(prof.pose_points(shaft.T_src_from_obj), prof.pose_points(T), atol=1e-5)
    maps[3] = (maps[3][0][:2], maps[3][1][:2])
    assert solve_axis(K, prof, maps, T) is None


def test_the_views_agree_on_one_pose_nearer_than_their_own(screw_class):
    """Fits from twelve windows with the point network's error (its width to ~0.7 %), and two that went astray (a
    pair at 3 times the distance, the other depth root): the pose the agreeing ones give is within 0.1d, nearer than
    most of them, and the strays leave it."""
    prof = axis_profile(screw_class)
    rng = np.random.default_rng(7)
    d = screw_class.diameter_mm
    together, alone = [], []
    for _ in range(10):
        K, T = _K(rng), _pose(rng)
        pts = prof.view_points(K, T)
        noise = 0.005 * np.linalg.norm(pts[2] - pts[3])  # a width read to ~0.7 %, as one window reads it
        fits = [solve_axis(K, prof, _maps(pts + rng.normal(0, noise, (6, 2)), rng), T) for _ in range(12)]
        far = T.copy()
        far[:3, 3] *= 3.0
        stray = solve_axis(K, prof, _maps(prof.view_points(K, far), rng), T)
        mirror = fits[0].T_other
        fits += [stray, solve_axis(K, prof, _maps(prof.view_points(K, mirror), rng), T)]
        one = consensus(fits, prof, T)
        errors = [add_s(screw_class.points_mm, T, f.T_src_from_obj) for f in fits[:12]]
        assert add_s(screw_class.points_mm, T, one.T_src_from_obj) < 0.1 * d
        assert add_s(screw_class.points_mm, T, one.T_src_from_obj) < np.median(errors)
        assert one.matched <= 12 * 6  # the strays are not in it
        together.append(add_s(screw_class.points_mm, T, one.T_src_from_obj))
        alone.append(np.median(errors))
    assert np.mean(together) < 0.5 * np.mean(alone)  # twelve independent errors average to ~0.3 of one
    assert consensus([], prof, T) is None


def test_distinct_keeps_one_fit_of_each_pose_lowest_residual_first(screw_class):
    prof = axis_profile(screw_class)
    rng = np.random.default_rng(11)
    K, T = _K(rng), _pose(rng, tilt_deg=(30.0, 60.0))
    pts = prof.view_points(K, T)
    exact = solve_axis(K, prof, _maps(pts, rng), T)
    noisy = solve_axis(K, prof, _maps(pts + rng.normal(0, 0.3, (6, 2)), rng), T)
    far = T.copy()
    far[:3, 3] *= 3.0
    stray = solve_axis(K, prof, _maps(prof.view_points(K, far) + rng.normal(0, 0.5, (6, 2)), rng), T)
    mirror = solve_axis(K, prof, _maps(prof.view_points(K, exact.T_other) + rng.normal(0, 0.3, (6, 2)), rng), T)
    kept = distinct([stray, noisy, mirror, exact], prof)
    assert len(kept) == 3 and kept[0] is exact and any(k is stray for k in kept) and any(k is mirror for k in kept)
    assert distinct([], prof) == []


def test_the_view_windows_turn_and_scale_about_the_box_centre(screw_class):
    stage = PointStage.__new__(PointStage)
    stage.img, stage.context = 256, 1.5
    rng = np.random.default_rng(2)
    K, T = _K(rng), _pose(rng)
    kp = project(K, T, screw_class.keypoints_mm)
    windows = stage.view_windows(kp, VIEWS)
    assert len(windows) == VIEWS
    plain = zoom_matrix(kp, 256, 1.5)
    centre = np.array([kp[0, 0], kp[0, 1], 1.0])
    turns = []
    for A in windows:
        np.testing.assert_allclose(A @ centre, [127.5, 127.5, 1.0], atol=1e-9)  # the box centre stays put
        L = A[:2, :2] @ np.linalg.inv(plain[:2, :2])
        scale = np.sqrt(abs(np.linalg.det(L)))
        assert min(abs(scale - 1 / s) for s in VIEW_SCALES) < 1e-9
        turns.append(np.degrees(np.arctan2(L[1, 0], L[0, 0])) % 360)
    step = 720.0 / VIEWS
    assert sorted(np.round(turns, 6)) == sorted(np.round(np.tile(np.arange(VIEWS // 2) * step, 2), 6))
    np.testing.assert_allclose(stage.view_windows(kp, 1)[0], plain)
    with pytest.raises(ConfigError, match="is 3; allowed: 1 or an even count"):
        stage.view_windows(kp, 3)


def test_without_a_width_or_either_end_there_is_no_pose(screw_class):
    prof = axis_profile(screw_class)
    rng = np.random.default_rng(3)
    K, T = _K(rng), _pose(rng)
    maps = _maps(prof.view_points(K, T), rng)
    empty = (np.zeros((0, 2)), np.zeros(0))
    assert solve_axis(K, prof, [maps[0], maps[1], empty, empty], T) is None
    assert solve_axis(K, prof, [maps[0], maps[1], (maps[2][0][:1], maps[2][1][:1]), empty], T) is None
    assert solve_axis(K, prof, [empty, empty, maps[2], maps[3]], T) is None
    one_end = solve_axis(K, prof, [empty, maps[1], maps[2], maps[3]], T)
    assert one_end is not None and one_end.section == 2
    assert add_s(screw_class.points_mm, T, one_end.T_src_from_obj) < 0.1


@pytest.mark.parametrize("seed", range(3))
def test_windows_solved_together_are_each_solved_as_alone(screw_class, seed):
    """One batch of a frame's windows (solve_axes) mixes fits that converge in a few steps with ones that take
    many, windows without a pose and a head cut off; each window's fit is the one it gets alone, and the exact
    windows' poses are the truth."""
    prof = axis_profile(screw_class)
    rng = np.random.default_rng(60 + seed)
    K, T = _K(rng), _pose(rng)
    pts = prof.view_points(K, T)
    empty = (np.zeros((0, 2)), np.zeros(0))
    exact = _maps(pts, rng)
    windows = [exact, _maps(pts + rng.normal(0, 0.3, (6, 2)), rng), [exact[0], exact[1], empty, empty],
               [exact[0], exact[1], empty, exact[3]], _maps(pts + rng.normal(0, 2.0, (6, 2)), rng), exact]
    together = solve_axes(K, prof, windows, T)
    assert together[2] is None and together[3].section == 3
    for fit, maps in zip(together, windows):
        alone = solve_axis(K, prof, maps, T)
        assert (fit is None) == (alone is None)
        if fit is not None:
            np.testing.assert_allclose(fit.T_src_from_obj, alone.T_src_from_obj, atol=1e-9)
            assert (fit.root, fit.matched, fit.section) == (alone.root, alone.matched, alone.section)
            assert fit.residual_px == pytest.approx(alone.residual_px, abs=1e-9)
    for fit in (together[0], together[5]):
        np.testing.assert_allclose(prof.pose_points(fit.T_src_from_obj), prof.pose_points(T), atol=1e-6)
    assert solve_axes(K, prof, [], T) == []


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 2 ** 31 - 1), head_far=st.booleans())
def test_a_head_cut_off_by_the_edge_leaves_the_shafts_width_to_give_the_depth(screw_class, seed, head_far):
    """No head pair (the image's edge cuts the head's section): the shaft's pair gives the depth. With the head's
    end and the tip the pose is exact; with the tip alone the mirror is open, and one of the two roots is it."""
    prof = axis_profile(screw_class)
    rng = np.random.default_rng(seed)
    K, T = _K(rng), _pose(rng, head_far=head_far)
    maps = _maps(prof.view_points(K, T), rng)
    empty = (np.zeros((0, 2)), np.zeros(0))
    both_ends = solve_axis(K, prof, [maps[0], maps[1], empty, maps[3]], T)
    assert both_ends is not None and both_ends.section == 3 and both_ends.residual_px < 1e-3
    np.testing.assert_allclose(prof.pose_points(both_ends.T_src_from_obj), prof.pose_points(T), atol=1e-5)
    tip = solve_axis(K, prof, [empty, maps[1], empty, maps[3]], T)
    assert tip is not None and tip.section == 3
    roots = [tip.T_src_from_obj] + ([tip.T_other] if tip.T_other is not None else [])
    assert min(add_s(screw_class.points_mm, T, P) for P in roots) < 0.1


def test_the_views_consensus_takes_the_heads_fits_over_the_shafts(screw_class):
    """A window whose head pair failed gives a shaft fit, half as precise in depth: where other windows have the
    head's, the consensus and the starts are theirs alone."""
    prof = axis_profile(screw_class)
    rng = np.random.default_rng(11)
    K, T = _K(rng), _pose(rng)
    pts = prof.view_points(K, T)
    empty = (np.zeros((0, 2)), np.zeros(0))
    head = [solve_axis(K, prof, _maps(pts + rng.normal(0, 0.05, pts.shape), rng), T) for _ in range(3)]
    far = pts.copy()
    far[4:] = pts[4] + 0.98 * (pts[4:] - pts[4])  # a shaft pair 2 % narrow: the shaft's fit 2 % farther
    shaft = solve_axis(K, prof, [_maps(far, rng)[0], _maps(far, rng)[1], empty, _maps(far, rng)[3]], T)
    assert shaft is not None and shaft.section == 3
    both = consensus(head + [shaft], prof, T)
    assert both.section == 2 and both.agreeing == 3
    np.testing.assert_allclose(both.T_src_from_obj, consensus(head, prof, T).T_src_from_obj)
    assert all(f.section == 2 for f in distinct(head + [shaft], prof))
    assert consensus([shaft], prof, T).section == 3


class _TrueScrewPoints(PointStage):
    """A point stage that finds the screw's six points where the truth puts them."""

    def __init__(self, K, T, prof):
        self.pts, self.axes = prof.view_points(K, T), {0: prof}
        self.rng = np.random.default_rng(0)
        self.img, self.context, self.views = 256, 1.5, VIEWS

    def __call__(self, image, kp_src, class_id):
        maps = _maps(self.pts, self.rng)
        return PointResult(maps[0][0], maps[0][1], np.eye(3), maps)

    def maps_in(self, image, windows, class_id):
        return [_maps(self.pts, self.rng) for _ in windows]


class _PartialScrewPoints(_TrueScrewPoints):
    """A point stage that sees the screw only in a window that holds its whole box: a smaller one reads the part
    it holds as a screw three times farther off, exactly in the first window and scattered (5 % of the width) in
    every other, as a window that cuts the screw reads it; a whole one reads the truth to 0.5 % of the width."""

    def __init__(self, K, T, prof, box_px):
        super().__init__(K, T, prof)
        far = T.copy()
        far[:3, 3] *= 3.0
        self.far, self.box_px, self.calls = prof.view_points(K, far), box_px, 0
        self.width = np.linalg.norm(self.pts[2] - self.pts[3])

    def maps_in(self, image, windows, class_id):
        out = []
        for A in windows:
            seen_px = self.img / np.sqrt(abs(np.linalg.det(A[:2, :2])))  # the window's side in source px
            if seen_px >= self.box_px:
                out.append(_maps(self.pts + self.rng.normal(0, 0.005 * self.width, (6, 2)), self.rng))
            else:
                noise = 0.0 if self.calls == 0 else 0.05 * self.width
                out.append(_maps(self.far + self.rng.normal(0, noise, (6, 2)), self.rng))
            self.calls += 1
        return out


def test_a_window_that_cuts_the_screw_loses_to_the_views_that_agree(screw_class):
    """A first stage that squashes the box (to 0.4 of its size) leaves a first window that holds part of the screw
    and reads it, exactly, three times farther off, where the two times larger window reads the truth with noise:
    the lowest residual is the wrong start, and the views around each start choose the true one."""
    prof = axis_profile(screw_class)
    d = screw_class.diameter_mm
    for seed in range(4):
        rng = np.random.default_rng(20 + seed)
        K, T = _K(rng), _pose(rng, tilt_deg=(30.0, 60.0))
        kp = project(K, T, screw_class.keypoints_mm)
        box_px = float(np.max(kp.max(axis=0) - kp.min(axis=0)))
        squashed = kp[0] + 0.4 * (kp - kp[0])
        stage = _PartialScrewPoints(K, T, prof, box_px)
        first = stage.maps_in(None, [zoom_matrix(squashed[0] + g * (squashed - squashed[0]), 256, 1.5)
                                     for g in (1.0, 2.0, 4.0)], 0)
        fits = [f for f in (solve_axis(K, prof, m, T) for m in first) if f is not None]
        stage.calls = 0
        lowest = min(fits, key=lambda f: f.residual_px)
        assert add_s(screw_class.points_mm, T, lowest.T_src_from_obj) > 1.5 * np.linalg.norm(T[:3, 3])
        fit = stage.axis(None, squashed, 0, K, screw_class.keypoints_mm, T)
        assert add_s(screw_class.points_mm, T, fit.T_src_from_obj) < 0.1 * d
        assert fit.agreeing > VIEWS // 2  # the whole windows, not the cut ones
        # with four views the probes are all of a start's windows, and none is left to read after them
        stage.calls = 1
        four = stage.axis(None, squashed, 0, K, screw_class.keypoints_mm, T, views=4)
        assert add_s(screw_class.points_mm, T, four.T_src_from_obj) < 0.1 * d


def test_detections_take_the_screws_pose_on_its_points(screw_class):
    rng = np.random.default_rng(5)
    K, T = _K(rng), _pose(rng)
    wrong = T.copy()
    wrong[:3, 3] *= 1.04  # the whole frame's depth, 4 % off
    kp = project(K, wrong, screw_class.keypoints_mm)[None]
    image = np.ones((742, 960), np.float32)
    prof = axis_profile(screw_class)
    d = detections(kp, np.array([0.9]), np.ones((1, 1)), K, np.eye(3), [screw_class], 0.0, image,
                   points=_TrueScrewPoints(K, T, prof))[0]
    assert d.points is not None and d.points.matched == 6 * VIEWS and d.points.refined
    np.testing.assert_allclose(prof.pose_points(d.T_src_from_obj), prof.pose_points(T), atol=1e-6)
    assert add_s(screw_class.points_mm, T, d.T_src_from_obj) < 0.1 and np.allclose(d.T_network, d.T_src_from_obj)
    np.testing.assert_allclose(d.keypoints_px, project(K, d.T_src_from_obj, screw_class.keypoints_mm), atol=1e-6)
    plain = detections(kp, np.array([0.9]), np.ones((1, 1)), K, np.eye(3), [screw_class], 0.0, image)[0]
    assert plain.points is None and add_s(screw_class.points_mm, T, plain.T_src_from_obj) > 20


def test_a_point_run_on_screw_frames_keeps_the_maps_layout_and_axis_in_its_checkpoint(tmp_path):
    data = make_sim_dataset(tmp_path / "screw", [ROOT / "fixtures/objects/screw.yaml"], 6, TINY_GEO, seed=4,
                            val_fraction=0.34)

    def opts(**kw):
        return TrainConfig(**{"data": str(data / "dataset.yaml"), "cfg": "n", "img": 96, "epochs": 1, "batch": 2,
                              "workers": 0, "project": str(tmp_path), **kw})

    first = train(opts(name="whole")).run_dir / "best.pt"
    run = train(opts(name="pts", points=64, first=str(first), val_views=2)).run_dir
    ck = load_checkpoint(run / "last.pt")
    assert ck["opts"]["val_views"] == 2
    prof = axis_profile(read_dataset(data).objects[0])
    assert ck["points"]["net"]["maps"] == MAPS and ck["points"]["layout"] == [[0, MAPS]]
    assert AxisProfile.from_record(ck["points"]["axes"]["0"]) == prof
    est = PoseEstimator(ck, "torch")
    assert est.points.layout == [(0, MAPS)] and est.points.axes == {0: prof}
    fr = read_dataset(data).split("val")[0]
    from xray6d.model.data import read_image

    found = est.points(read_image(fr.image_path, 1), fr.objects[0].keypoints_px, 0)
    assert len(found.maps) == MAPS and all(p.shape[1:] == (2,) for p, _ in found.maps)

    damaged = {**ck, "points": {**ck["points"], "layout": [[0, 3]]}}
    save_checkpoint(tmp_path / "bad.pt", damaged)
    with pytest.raises(ConfigError, match="points.layout"):
        load_checkpoint(tmp_path / "bad.pt")
    damaged = {**ck, "points": {**ck["points"], "axes": {"0": {"axis": [0, 0, 1]}}}}
    save_checkpoint(tmp_path / "bad2.pt", damaged)
    with pytest.raises(ConfigError, match="points.axes.0"):
        load_checkpoint(tmp_path / "bad2.pt")
