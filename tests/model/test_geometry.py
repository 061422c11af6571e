"""Letterbox and every geometric augmentation keep keypoints equal to the projection of the rigid box under the
transformed K; PnP recovers the pose under such a K."""

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from xray6d.dataset.labels import FrameLabel, ObjectLabel
from xray6d.calibration.xray import project
from xray6d.model.data import DEFAULT_AUG, prepare, random_affine
from xray6d.model.geometry import letterbox_matrix, solve_pnp


def _pose(rng, z=(500, 900)):
    T = np.eye(4)
    T[:3, :3] = Rotation.random(random_state=rng).as_matrix()
    T[:3, 3] = [rng.uniform(-20, 20), rng.uniform(-20, 20), rng.uniform(*z)]
    return T


def _K(rng, w, h):
    f = rng.uniform(2000, 5000)
    return np.array([[f * rng.uniform(0.98, 1.02), 0, (w - 1) / 2 + rng.uniform(-20, 20)],
                     [0, f, (h - 1) / 2 + rng.uniform(-20, 20)], [0, 0, 1.0]])


def _frame(tmp_path, cube, rng, w=320, h=248, z=(500, 900)):
    K = _K(rng, w, h)
    T = _pose(rng, z)
    img = rng.uniform(0, 1, (h, w)).astype(np.float32)
    path = tmp_path / "f.png"
    cv2.imwrite(str(path), (img * 255).astype(np.uint8))
    kp = project(K, T, cube.keypoints)
    return FrameLabel("f", path, (w, h), K, (1.0, 1.0), (ObjectLabel(0, T, kp),)), img


@pytest.mark.parametrize("seed", range(6))
@pytest.mark.parametrize("kind", ["letterbox", "rotate", "scale", "shear", "translate", "all"])
def test_transformed_keypoints_are_the_projection_under_transformed_K(tmp_path, cube, seed, kind):
    rng = np.random.default_rng(seed)
    fr, img = _frame(tmp_path, cube, rng)
    off = {"degrees": 0.0, "translate": 0.0, "scale": 0.0, "shear": 0.0}
    on = {"rotate": {"degrees": 180.0}, "scale": {"scale": 0.3}, "shear": {"shear": 2.0},
          "translate": {"translate": 0.3}, "all": {"degrees": 180.0, "scale": 0.3, "shear": 2.0, "translate": 0.3},
          "letterbox": {}}[kind]
    aug = None if kind == "letterbox" else {**DEFAULT_AUG, **off, **on, "background": 0.0, "occlusion": 0.0}
    s = prepare(fr, 1, (256, 256), aug, np.random.default_rng(seed + 100), image=img)
    T = fr.objects[0].T_src_from_obj
    expected = project(s.K, T, cube.keypoints)
    if len(s.keypoints):
        np.testing.assert_allclose(s.keypoints[0], expected, atol=1e-6)
    np.testing.assert_allclose(s.K[2], [0, 0, 1], atol=1e-12)
    # and PnP through the transformed K gives back the pose
    T_hat = solve_pnp(cube.keypoints, expected, s.K)
    np.testing.assert_allclose(T_hat[:3, 3], T[:3, 3], atol=1e-3)
    np.testing.assert_allclose(T_hat[:3, :3], T[:3, :3], atol=1e-6)


def test_letterbox_maps_image_edges_to_the_input_edges():
    A, (nw, nh) = letterbox_matrix((960, 742), (640, 640))
    r = 640 / 960
    assert (nw, nh) == (640, round(742 * r))
    # the outer pixel edges (-0.5 and w - 0.5) land on the input's top-left edge and r * size beyond it
    np.testing.assert_allclose((A @ [-0.5, -0.5, 1.0])[:2], [-0.5, -0.5], atol=1e-12)
    np.testing.assert_allclose((A @ [959.5, 741.5, 1.0])[:2], [639.5, -0.5 + 742 * r], atol=1e-9)
    # square (training) and rectangular (inference) inputs place every pixel identically
    B, _ = letterbox_matrix((960, 742), (640, 512))
    np.testing.assert_array_equal(A, B)


def test_warped_image_moves_with_its_keypoints(tmp_path):
    """A bright dot drawn at a keypoint is found, after an augmentation warp, at the transformed keypoint."""
    rng = np.random.default_rng(3)
    img = np.zeros((200, 300), np.float32)
    cv2.circle(img, (120, 90), 4, 1.0, -1)
    A = random_affine((300, 200), {**DEFAULT_AUG, "translate": 0.1, "scale": 0.2}, rng)
    out = cv2.warpAffine(img, A[:2], (300, 200))
    ys, xs = np.nonzero(out > 0.5)
    dot = A[:2, :2] @ [120, 90] + A[:2, 2]
    np.testing.assert_allclose([xs.mean(), ys.mean()], dot, atol=0.6)


@settings(max_examples=60, deadline=None)
@given(st.floats(-180, 180), st.floats(0.6, 1.4), st.floats(-3, 3), st.floats(-3, 3), st.integers(0, 2**31))
def test_pnp_under_any_rotated_sheared_K(deg, scale, shx, shy, seed):
    rng = np.random.default_rng(seed)
    K = _K(rng, 960, 742)
    a = np.deg2rad(deg)
    A = np.array([[scale * np.cos(a), -scale * np.sin(a), 10], [scale * np.sin(a), scale * np.cos(a), -5],
                  [0, 0, 1]]) @ np.array([[1, np.tan(np.deg2rad(shx)), 0], [np.tan(np.deg2rad(shy)), 1, 0],
                                          [0, 0, 1]])
    K2 = A @ K
    pts = rng.uniform(-15, 15, (9, 3))
    T = _pose(rng)
    uv = project(K2, T, pts)
    T_hat = solve_pnp(pts, uv, K2)
    np.testing.assert_allclose(T_hat[:3, 3], T[:3, 3], atol=1e-3)


def test_pnp_through_a_mirrored_image():
    rng = np.random.default_rng(5)
    K = np.diag([-1000.0, 1000.0, 1.0]) @ _K(rng, 960, 742)
    pts = rng.uniform(-15, 15, (9, 3))
    T = _pose(rng)
    T_hat = solve_pnp(pts, project(K, T, pts), K)
    np.testing.assert_allclose(T_hat, T, atol=1e-4)


@pytest.mark.parametrize("seed", range(6))
@pytest.mark.parametrize("augment", [False, True])
def test_crops_keep_K_exact_the_object_inside_and_the_inference_scale(tmp_path, cube, seed, augment, monkeypatch):
    """A training crop is a translation of the frame letterboxed to the inference size: keypoints are the
    projection under the crop's K, the object's box lies inside the window, and the pixel scale is the one a
    whole-frame inference input at that size has."""
    import xray6d.model.data as data
    from xray6d.model.infer import preprocess

    monkeypatch.setattr(data, "CROP_ANYWHERE", 0.0)  # object-centred windows only (the others: below)
    rng = np.random.default_rng(seed)
    fr, img = _frame(tmp_path, cube, rng, w=640, h=496, z=(2000, 3000))  # the cube 50-130 px across
    aug = None if not augment else {**DEFAULT_AUG, "background": 0.0, "occlusion": 0.0, "translate": 0.0,
                                    "scale": 0.1}
    s = prepare(fr, 1, (128, 128), aug, np.random.default_rng(seed + 7), image=img, crop_from=640)
    T = fr.objects[0].T_src_from_obj
    assert s.image.shape == (1, 128, 128)
    np.testing.assert_allclose(s.keypoints[0], project(s.K, T, cube.keypoints), atol=1e-6)
    assert s.keypoints[0].min() >= 0 and s.keypoints[0].max() <= 127
    if not augment:
        # Same focal length in pixels as the whole frame's inference input at 640: one scale for train and test.
        _, A = preprocess(img, 640)
        np.testing.assert_allclose(s.K[0, 0], (A @ fr.K)[0, 0], rtol=1e-12)
        # and the window is that input shifted by whole pixels (nothing resampled twice)
        shift = s.A @ np.linalg.inv(A)
        np.testing.assert_allclose(shift[:2, :2], np.eye(2), atol=1e-12)
        np.testing.assert_allclose(shift[:2, 2], np.round(shift[:2, 2]), atol=1e-9)


def test_some_training_crops_fall_anywhere_in_the_frame(tmp_path, cube):
    """About CROP_ANYWHERE of the windows are placed over the whole frame (the background the network must learn to
    reject); K stays exact in every one, and an object that left the window is no target."""
    from xray6d.model.data import CROP_ANYWHERE

    rng = np.random.default_rng(0)
    fr, img = _frame(tmp_path, cube, rng, w=640, h=496, z=(2000, 3000))
    aug = {**DEFAULT_AUG, "background": 0.0, "occlusion": 0.0, "translate": 0.0, "scale": 0.0, "degrees": 0.0,
           "shear": 0.0}
    T = fr.objects[0].T_src_from_obj
    away = 0
    for k in range(200):
        s = prepare(fr, 1, (128, 128), aug, np.random.default_rng(k), image=img, crop_from=640)
        kp = project(s.K, T, cube.keypoints)
        if len(s.keypoints):
            np.testing.assert_allclose(s.keypoints[0], kp, atol=1e-6)
        else:
            away += 1
            assert not (0 <= kp[0, 0] <= 127 and 0 <= kp[0, 1] <= 127)  # its centroid is outside the window
    assert 0.5 * CROP_ANYWHERE * 200 < away < 1.2 * CROP_ANYWHERE * 200


@settings(max_examples=80, deadline=None)
@given(st.integers(0, 2**31), st.floats(-np.pi, np.pi), st.sampled_from([(0, 0, 1), (1, 0, 0), (0.3, -0.5, 0.8)]))
def test_canonical_pose_is_one_per_symmetric_family_and_points_along_the_ray(seed, theta, axis):
    """Every member T R(axis, θ) of a family gives the same canonical pose; it is a member itself (it differs from T
    by a rotation about the axis only), and its reference direction is the family's most nearly along the ray."""
    from xray6d.model.geometry import canonical_pose

    rng = np.random.default_rng(seed)
    a = np.asarray(axis, float) / np.linalg.norm(axis)
    T = _pose(rng, (600, 800))
    spun = T.copy()
    spun[:3, :3] = T[:3, :3] @ Rotation.from_rotvec(a * theta).as_matrix()
    c1, c2 = canonical_pose(T, axis), canonical_pose(spun, axis)
    np.testing.assert_allclose(c1, c2, atol=1e-9)
    np.testing.assert_allclose(c1[:3, 3], T[:3, 3])
    rel = Rotation.from_matrix(T[:3, :3].T @ c1[:3, :3]).as_rotvec()
    assert np.linalg.norm(np.cross(rel, a)) < 1e-9  # a rotation about the axis
    np.testing.assert_allclose(canonical_pose(c1, axis), c1, atol=1e-9)
    e = np.eye(3)[int(np.argmin(np.abs(a)))]
    e1 = (e - (e @ a) * a) / np.linalg.norm(e - (e @ a) * a)
    d = T[:3, 3] / np.linalg.norm(T[:3, 3])
    best = d @ (c1[:3, :3] @ e1)
    for phi in np.linspace(-np.pi, np.pi, 73):
        R = T[:3, :3] @ Rotation.from_rotvec(a * phi).as_matrix()
        assert d @ (R @ e1) <= best + 1e-9


def test_canonical_frames_relabel_symmetric_classes_only(tmp_path):
    """A symmetric class's keypoints become those of the canonical pose, projected with the frame's K, and keep
    ADD-S; an asymmetric class's label is left as it is."""
    from xray6d.calibration.instrument import ObjectModel, Symmetry
    from xray6d.model.geometry import canonical_frames, canonical_pose
    from xray6d.model.metrics import add_s

    rng = np.random.default_rng(3)
    kp3 = np.vstack([[0, 0, 0], [[x, y, z] for x in (-3.4, 3.4) for y in (-3.4, 3.4) for z in (-17, 17)]])
    ring = np.array([[3.4 * np.cos(a), 3.4 * np.sin(a), z] for a in np.linspace(0, 2 * np.pi, 360, endpoint=False)
                     for z in (-17, 0, 17)])
    objects = (ObjectModel("screw", 34.3, ring, kp3, Symmetry("continuous", (0.0, 0.0, 1.0))),
               ObjectModel("cube", 30.0, kp3, kp3))
    K = np.array([[1800.0, 0, 480], [0, 1800.0, 371], [0, 0, 1]])
    T0, T1 = _pose(rng, (600, 800)), _pose(rng, (600, 800))
    fr = FrameLabel("f", tmp_path / "f.png", (960, 742), K, (300.0, 232.0),
                    (ObjectLabel(0, T0, project(K, T0, kp3)),
                     ObjectLabel(1, T1, project(K, T1, kp3))))
    out = canonical_frames([fr], objects)[0]
    Tc = canonical_pose(T0, (0, 0, 1))
    np.testing.assert_allclose(out.objects[0].T_src_from_obj, Tc)
    np.testing.assert_allclose(out.objects[0].keypoints_px, project(K, Tc, kp3))
    assert add_s(ring, T0, out.objects[0].T_src_from_obj) < 0.05  # the ring's points are 0.06 mm apart
    assert out.objects[1] is fr.objects[1]


def _cube_class(cube):
    from xray6d.calibration.instrument import object_model

    return object_model(cube)  # the cube's class: its fiducials carry the body's 24 rotations and its point symmetry


def _set_distance(a: np.ndarray, b: np.ndarray) -> float:
    """Hausdorff distance (px) between two sets of keypoint arrangements (G, 9, 2), each arrangement a point."""
    d = np.abs(a[:, None] - b[None]).max(axis=(2, 3))
    return float(max(d.min(1).max(), d.min(0).max()))


@settings(max_examples=60, deadline=None)
@given(st.integers(0, 2**31), st.integers(0, 23))
def test_cube_view_poses_are_its_24_and_their_depth_mirrors(cube, seed, member):
    """The whole frame's view of the cube: the 24 rotations of its body and their mirrors in depth, 48 proper poses.
    Each mirror casts the pose's shadow (its box corners within the perspective's few pixels of the pose's, as a
    set) yet is not one of the 24; and every member T S of the family gives the same set, so the targets are a
    function of the image, not of which member was labeled."""
    obj = _cube_class(cube)
    rng = np.random.default_rng(seed)
    T = _pose(rng, (600, 800))
    K = _K(rng, 960, 742)
    from xray6d.model.geometry import view_keypoints, view_poses
    from xray6d.model.metrics import add

    P = view_poses(T, obj)
    assert P.shape == (48, 4, 4)
    assert np.allclose(np.linalg.det(P[:, :3, :3]), 1.0)
    np.testing.assert_allclose(P[0], T, atol=1e-12)
    kp = view_keypoints(K, T, obj)
    # The mirror is the body turned 180 degrees about the ray; where the ray runs along one of the cube's 2-fold
    # axes (3 face normals, 6 edge midpoints) that turn is one of the 24 and the view is unambiguous after all.
    d = T[:3, :3].T @ T[:3, 3] / np.linalg.norm(T[:3, 3])
    twofold = np.array([*np.eye(3), *[(np.eye(3)[i] + s * np.eye(3)[j]) / np.sqrt(2)
                                      for i in range(3) for j in range(i + 1, 3) for s in (1, -1)]])
    off_axis = np.degrees(np.arccos(np.abs(twofold @ d).max()))
    for g in range(24, 48):
        # a set of corners nearly the pose's own: each mirrored corner lies next to one of the pose's
        near = np.linalg.norm(kp[g][:, None] - kp[0][None], axis=2).min(axis=1)
        assert near.max() < 0.05 * np.ptp(kp[0], axis=0).max(), near
        if off_axis > 5.0:
            assert min(add(cube.keypoints, P[h], P[g]) for h in range(24)) > 1.0  # but not a rotation of the body
    other = T.copy()
    other[:3, :3] = T[:3, :3] @ obj.fiducials.body_symmetries[member]
    assert _set_distance(view_keypoints(K, other, obj), kp) < 1e-6


def test_view_targets_never_jump_over_a_sweep_of_orientations(cube):
    """Turned 0.25 degrees at a time through 120 degrees about random axes, the set of targets moves as little as
    the object does (every arrangement has a neighbour in the next step's set), for the cube and for a body of
    revolution; the canonical member among the 24 that the targets used to be jumped by tens of pixels."""
    from xray6d.calibration.instrument import ObjectModel, Symmetry
    from xray6d.model.geometry import view_keypoints

    kp3 = np.vstack([[0, 0, 0], [[x, y, z] for x in (-3.4, 3.4) for y in (-3.4, 3.4) for z in (-17, 17)]])
    screw = ObjectModel("screw", 34.3, kp3, kp3, Symmetry("continuous", (0.0, 0.0, 1.0)))
    K = np.array([[1800.0, 0, 480], [0, 1800.0, 371], [0, 0, 1]])
    rng = np.random.default_rng(11)
    for obj in (_cube_class(cube), screw):
        for _ in range(4):
            T = _pose(rng, (600, 800))
            axis = rng.normal(size=3)
            axis /= np.linalg.norm(axis)
            prev, worst, step_px = None, 0.0, 0.0
            for ang in np.deg2rad(np.arange(0, 120, 0.25)):
                Tk = T.copy()
                Tk[:3, :3] = Rotation.from_rotvec(axis * ang).as_matrix() @ T[:3, :3]
                # A body of revolution's canonical turn is undefined with its axis along the ray: skip those views.
                a = Tk[:3, :3] @ np.array([0, 0, 1.0])
                if obj is screw and abs(a @ Tk[:3, 3]) / np.linalg.norm(Tk[:3, 3]) > 0.97:
                    prev = None
                    continue
                cur = view_keypoints(K, Tk, obj)
                if prev is not None:
                    worst = max(worst, _set_distance(prev, cur))
                    step_px = max(step_px, np.abs(prev[0] - cur[0]).max())
                prev = cur
            # A 0.25 degree turn moves a corner of this box by at most ~0.7 px here; the set moves as much.
            assert worst <= 1.5 * step_px + 1e-6, (obj.name, worst, step_px)


def test_zoom_window_is_an_affine_map_with_exact_K(tmp_path, cube):
    """The zoom-in window puts the object's centroid at its centre and its extent at size / context, jittered within
    the ranges asked for; PnP on the window's keypoints under its K gives back the pose."""
    from xray6d.model.geometry import zoom_matrix

    rng = np.random.default_rng(4)
    for k in range(8):
        fr, img = _frame(tmp_path, cube, rng, 960, 742, (600, 800))
        kp = fr.objects[0].keypoints_px
        A = zoom_matrix(kp, 256, 1.5)
        w = apply_affine(A, kp)
        np.testing.assert_allclose(w[0], [127.5, 127.5], atol=1e-9)
        assert abs(np.ptp(w, axis=0).max() - 256 / 1.5) < 1e-6
        J = zoom_matrix(kp, 256, 1.5, np.random.default_rng(k), shift=0.1, scale=0.2, degrees=180, shear=2)
        wj = apply_affine(J, kp)
        assert np.abs(wj[0] - 127.5).max() <= 0.1 * 256 * np.exp(0.2) * 1.05
        T_hat = solve_pnp(cube.keypoints, wj, J @ fr.K)
        np.testing.assert_allclose(T_hat[:3, 3], fr.objects[0].T_src_from_obj[:3, 3], atol=1e-3)


def apply_affine(A, pts):
    return pts @ A[:2, :2].T + A[:2, 2]


def test_cube_targets_hold_every_view_pose_whichever_member_was_labeled(tmp_path, cube):
    """Labels at T and at T S (a rotation only the markers tell apart) give the same set of training targets under
    the same augmentation draw: the keypoints of each of the 48 view poses under the augmented K. The zoom-in
    stage's targets are the labeled pose (its fiducials are read there) and then the same 48, beside which the
    loss weighs it."""
    from dataclasses import replace

    from xray6d.model.data import STAGES, target_count
    from xray6d.model.geometry import view_keypoints

    obj = _cube_class(cube)
    G = obj.fiducials.body_symmetries
    rng = np.random.default_rng(5)
    fr, img = _frame(tmp_path, cube, rng)
    T = fr.objects[0].T_src_from_obj
    T2 = T.copy()
    T2[:3, :3] = T[:3, :3] @ G[7]
    fr2 = replace(fr, objects=(replace(fr.objects[0], T_src_from_obj=T2,
                                       keypoints_px=project(fr.K, T2, cube.keypoints)),))
    assert target_count((obj,), "whole") == 48 and target_count((obj,), "zoom") == 49
    aug = {**DEFAULT_AUG, "background": 0.0, "occlusion": 0.0}
    seen = 0
    for k in range(20):
        s1 = prepare(fr, 1, (256, 256), aug, np.random.default_rng(k), image=img, objects=(obj,), groups=48)
        s2 = prepare(fr2, 1, (256, 256), aug, np.random.default_rng(k), image=img, objects=(obj,), groups=48)
        if not len(s1.classes):
            continue
        seen += 1
        assert _set_distance(s1.targets[0], s2.targets[0]) < 1e-6
        np.testing.assert_allclose(s1.targets[0], view_keypoints(s1.K, T, obj, **STAGES["whole"]), atol=1e-6)
        z = prepare(fr2, 1, (256, 256), aug, np.random.default_rng(k), image=img, objects=(obj,), stage="zoom",
                    zoom=(128, 1.5), groups=49)
        np.testing.assert_allclose(z.targets[0, 0], project(z.K, T2, cube.keypoints), atol=1e-6)
        assert _set_distance(z.targets[0, 1:], view_keypoints(z.K, T, obj, **STAGES["whole"])) < 1e-6
    assert seen > 5


def test_zoom_fiducial_targets_are_the_true_balls_under_the_windows_K(tmp_path, cube):
    """The zoom-in stage's extra targets: the true projections of the cube's balls under the window's K, whichever
    member of the body's 24 was labeled, jittered, turned and sheared; NaN past the class's count."""
    obj = _cube_class(cube)
    rng = np.random.default_rng(8)
    aug = {**DEFAULT_AUG, "background": 0.0, "occlusion": 0.0}
    for k in range(10):
        fr, img = _frame(tmp_path, cube, rng, 960, 742, (600, 800))
        z = prepare(fr, 1, (256, 256), aug, np.random.default_rng(k), image=img, objects=(obj,), stage="zoom",
                    zoom=(256, 1.5), groups=49, hyp={"zoom_shift": 0.06, "zoom_scale": 0.19}, fiducials=6)
        assert z.fiducials.shape == (1, 6, 2) and np.isnan(z.fiducials[0, 5]).all()
        np.testing.assert_allclose(z.fiducials[0, :5], project(z.K, fr.objects[0].T_src_from_obj,
                                                              obj.fiducials.centres_mm), atol=1e-6)


@pytest.mark.parametrize("seed", range(4))
def test_fiducial_points_choose_the_true_pose_among_the_48_whichever_the_box_keypoints_gave(cube, seed):
    """Box keypoints of any of the 48 view poses and the balls' projections in a shuffled order give back the true
    pose exactly (several K, seeds); with a pixel of noise on every point, the true member still (within 8 degrees,
    4 % of depth). A class without fiducials keeps the pose it is given."""
    from xray6d.calibration.pose_error import rotation_error_deg
    from xray6d.model.geometry import fiducial_pose, view_poses

    obj = _cube_class(cube)
    rng = np.random.default_rng(seed)
    for _ in range(6):
        T = _pose(rng, (600, 800))
        K = _K(rng, 256, 256) * np.array([[0.5], [0.5], [1]])  # a window's scale: the cube ~200 px across
        P = view_poses(T, obj)
        g = int(rng.integers(len(P)))
        balls = project(K, T, obj.fiducials.centres_mm)[rng.permutation(len(obj.fiducials.centres_mm))]
        got, cost = fiducial_pose(P[g], K, obj, project(K, P[g], obj.keypoints_mm), balls)
        assert cost < 1e-6
        np.testing.assert_allclose(got, T, atol=1e-6)
        noisy, _ = fiducial_pose(P[g], K, obj, project(K, P[g], obj.keypoints_mm) + rng.normal(0, 1, (9, 2)),
                                 balls + rng.normal(0, 1, balls.shape))
        # the body's other rotations are 90 degrees or more off
        assert rotation_error_deg(T[:3, :3], noisy[:3, :3]) < 8.0
        assert abs(noisy[2, 3] / T[2, 3] - 1) < 0.04  # depth shows only as a change of scale
    bare = replace_fiducials(obj)
    kept, cost = fiducial_pose(P[g], K, bare, project(K, P[g], obj.keypoints_mm), balls)
    assert np.isnan(cost) and np.array_equal(kept, P[g])


def replace_fiducials(obj):
    from dataclasses import replace

    return replace(obj, fiducials=None)


@settings(max_examples=60, deadline=None)
@given(st.integers(0, 2**31), st.floats(0.0, 1e-3))
def test_view_rotation_error_is_the_smallest_angle_over_the_poses(seed, tiny):
    """The vectorised angle over G poses equals the smallest of rotation_error_deg's, at large angles and at
    angles under a millidegree (where arccos alone loses precision)."""
    from xray6d.calibration.pose_error import rotation_error_deg
    from xray6d.model.geometry import view_rotation_error_deg

    rng = np.random.default_rng(seed)
    P = np.repeat(np.eye(4)[None], 6, axis=0)
    P[:, :3, :3] = Rotation.random(6, random_state=rng).as_matrix()
    for R in (Rotation.random(random_state=rng).as_matrix(),
              P[3, :3, :3] @ Rotation.from_rotvec(rng.normal(size=3) * np.deg2rad(tiny)).as_matrix()):
        want = min(rotation_error_deg(p[:3, :3], R) for p in P)
        assert abs(view_rotation_error_deg(R, P) - want) < 1e-6
