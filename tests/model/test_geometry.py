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


@settings(max_examples=80, deadline=None)
@given(st.integers(0, 2**31), st.integers(0, 23), st.floats(-np.pi, np.pi))
def test_canonical_cube_pose_is_one_per_family_and_turns_with_the_image(seed, member, turn):
    """Every member T S of a cube's 24-fold family gives the same canonical pose, itself a member and the one whose
    axes lie nearest the view's frame; an image turned in-plane by Q picks what a camera seeing the scene turned by
    Q picks (so the target is a function of the augmented image, not of the frame it came from)."""
    from xray6d.calibration.instrument import axis_rotations
    from xray6d.model.geometry import canonical_pose_discrete, image_rotation

    G = axis_rotations()
    rng = np.random.default_rng(seed)
    T = _pose(rng, (600, 800))
    other = T.copy()
    other[:3, :3] = T[:3, :3] @ G[member]
    c = canonical_pose_discrete(T, G)
    np.testing.assert_allclose(canonical_pose_discrete(other, G), c, atol=1e-12)
    rel = T[:3, :3].T @ c[:3, :3]
    assert np.min(np.abs(G - rel).reshape(24, -1).max(axis=1)) < 1e-9  # a member of the family
    z = T[:3, 3] / np.linalg.norm(T[:3, 3])
    x = np.array([1.0, 0, 0]) - z[0] * z
    V = np.stack([x / np.linalg.norm(x), np.cross(z, x / np.linalg.norm(x)), z], axis=1)
    assert all(np.trace(V.T @ T[:3, :3] @ S) <= np.trace(V.T @ c[:3, :3]) + 1e-9 for S in G)

    A = np.array([[np.cos(turn), -np.sin(turn), 40.0], [np.sin(turn), np.cos(turn), -25.0], [0, 0, 1]])
    K = _K(rng, 960, 742)
    Q = image_rotation(A @ K)
    # The turn itself, up to what K's 2 % pixel aspect shears.
    assert abs((np.arctan2(Q[1, 0], Q[0, 0]) - turn + np.pi) % (2 * np.pi) - np.pi) < 0.03
    QT = T.copy()
    QT[:3] = Q @ T[:3]
    turned = canonical_pose_discrete(QT, G)
    np.testing.assert_allclose(Q @ canonical_pose_discrete(T, G, Q)[:3], turned[:3], atol=1e-9)


def test_augmented_cube_targets_do_not_depend_on_which_member_was_labeled(tmp_path, cube):
    """Labels at T and at T S (a rotation only the markers tell apart) give the same training targets under the same
    augmentation draw, and they are the canonical pose's keypoints under the augmented K."""
    from dataclasses import replace

    from xray6d.model.geometry import canonical_pose_discrete, image_rotation

    G = cube.body_symmetries
    assert len(G) == 24
    rng = np.random.default_rng(5)
    fr, img = _frame(tmp_path, cube, rng)
    T = fr.objects[0].T_src_from_obj
    T2 = T.copy()
    T2[:3, :3] = T[:3, :3] @ G[7]
    fr2 = replace(fr, objects=(replace(fr.objects[0], T_src_from_obj=T2,
                                       keypoints_px=project(fr.K, T2, cube.keypoints)),))
    from xray6d.calibration.instrument import object_model

    canonical = (object_model(cube),)  # the cube's class: its fiducials carry the body's symmetries G
    aug = {**DEFAULT_AUG, "background": 0.0, "occlusion": 0.0}
    differs = 0
    for k in range(20):
        s1 = prepare(fr, 1, (256, 256), aug, np.random.default_rng(k), image=img, canonical=canonical)
        s2 = prepare(fr2, 1, (256, 256), aug, np.random.default_rng(k), image=img, canonical=canonical)
        plain = prepare(fr, 1, (256, 256), aug, np.random.default_rng(k), image=img)
        if not len(s1.keypoints):
            continue
        np.testing.assert_allclose(s1.keypoints, s2.keypoints, atol=1e-9)
        Tc = canonical_pose_discrete(T, G, image_rotation(s1.K))
        np.testing.assert_allclose(s1.keypoints[0], project(s1.K, Tc, cube.keypoints), atol=1e-6)
        differs += not np.allclose(s1.keypoints, plain.keypoints)
    assert differs > 0  # the labeled corner order is not already the canonical one for every draw
