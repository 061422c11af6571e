"""Registering the screw's mesh to simulated X-rays: poses as far off as the network's come back to the truth, a
fit that does not explain the pixels is refused, and the mesh travels in the checkpoint."""

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import yaml
from scipy.spatial.transform import Rotation

from xray6d.hardware.sim.oracle import SimGeometry, make_sim_dataset
from xray6d.calibration.xray import project
from xray6d.dataset.reader import read_dataset
from xray6d.model.data import read_image
from xray6d.model.infer import object_from_checkpoint, object_records
from xray6d.model.infer import detections
from xray6d.model.metrics import add_s
from xray6d.model.register import Mesh, _Problem, register

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def screw_frames(tmp_path_factory):
    """Full-size frames (960x742) of the screw over air, and two with the spine phantom behind it (test split)."""
    out = tmp_path_factory.mktemp("reg") / "screw"
    make_sim_dataset(out, [ROOT / "fixtures/objects/screw.yaml"], 4, SimGeometry(), seed=5, val_fraction=0.5,
                     test_frames=2)
    return read_dataset(out)


def _start(T, rng, deg, px_mm, depth):
    """``T`` turned by ``deg`` (rms over the axes) and by any angle about the screw's axis, shifted by ``px_mm``
    sideways and scaled in depth by ``depth`` nearer or further: a pose as far off as the network's."""
    out = T.copy()
    spin = Rotation.from_rotvec([0, 0, rng.uniform(0, 2 * np.pi)]).as_matrix()
    tilt = Rotation.from_rotvec(rng.normal(size=3) * np.deg2rad(deg) / np.sqrt(3)).as_matrix()
    out[:3, :3] = tilt @ T[:3, :3] @ spin
    out[:3, 3] = T[:3, 3] * np.exp(depth * rng.choice([-1, 1])) + np.r_[rng.normal(size=2) * px_mm, 0]
    return out


def test_the_mesh_of_a_class_is_closed_and_travels_in_the_checkpoint(screw_frames):
    info = screw_frames.objects[0]
    mesh = Mesh.of(info)
    assert mesh is not None and len(mesh.faces) == len(info.faces)
    np.testing.assert_allclose(mesh.axis, [0, 0, 1])
    rec = object_records(screw_frames.objects)[0]
    back = Mesh.from_record(rec["mesh"])
    np.testing.assert_allclose(back.vertices, mesh.vertices, atol=1e-4)  # float32 in the checkpoint: 0.1 um
    np.testing.assert_array_equal(back.faces, mesh.faces)
    # The class as inference rebuilds it from the checkpoint: its symmetry, recorded once, gives the mesh its axis.
    obj = object_from_checkpoint(rec)
    assert obj.symmetry.kind == "continuous" and "axis" not in rec["mesh"]
    np.testing.assert_allclose(Mesh.of(obj).axis, [0, 0, 1])
    np.testing.assert_array_equal(Mesh.of(obj).faces, mesh.faces)
    # Half of the surface gone: path lengths through it mean nothing, so there is nothing to register.
    open_half = replace(info, faces=info.faces[: len(info.faces) // 2])
    assert Mesh.of(open_half) is None


def test_poses_as_far_off_as_the_networks_come_back_to_the_truth(screw_frames):
    info = screw_frames.objects[0]
    mesh = Mesh.of(info)
    rng = np.random.default_rng(3)
    errors = []
    for fr in screw_frames.split("train") + screw_frames.split("val"):
        T = fr.objects[0].T_src_from_obj
        T0 = _start(T, rng, 4.0, 1.0, 0.08)
        reg = register(read_image(fr.image_path, 1), fr.K, T0, mesh)
        before, after = add_s(info.points_mm, T, T0), add_s(info.points_mm, T, reg.T_src_from_obj)
        assert before > 5.0, "the start must be off by more than the 0.1d threshold (3.4 mm)"
        assert reg.accepted and after < 1.0, (fr.frame, before, after)  # 0.1d is 3.4 mm
        assert reg.residual < 0.5 * reg.residual_before
        assert 0.3 < reg.sigma_px < 0.8  # the simulator's detector blurs by 0.5 px
        errors.append(after)
    assert np.median(errors) < 0.5


def test_an_image_without_the_screw_keeps_the_networks_pose(screw_frames):
    info = screw_frames.objects[0]
    fr = screw_frames.split("val")[0]
    image = read_image(fr.image_path, 1)
    air = np.full_like(image, np.median(image)) + np.random.default_rng(0).normal(0, 0.004, image.shape)
    T0 = _start(fr.objects[0].T_src_from_obj, np.random.default_rng(1), 3.0, 1.0, 0.05)
    reg = register(air.astype(np.float32), fr.K, T0, Mesh.of(info))
    assert not reg.accepted
    # Through the one post-processing path: keypoints at the start pose, PnP, no registration accepted.
    kp = project(fr.K, T0, info.keypoints_mm)[None]
    dets = detections(kp, np.ones(1), np.ones((1, 1)), fr.K, np.eye(3), [info], image=air.astype(np.float32),
                      registration="on")
    assert dets[0].registration is not None and not dets[0].registration.accepted
    assert np.abs(dets[0].T_src_from_obj[:3, 3] - T0[:3, 3]).max() < 0.5


def test_detections_register_only_when_asked(screw_frames):
    info = screw_frames.objects[0]
    fr = screw_frames.split("train")[0]
    T = fr.objects[0].T_src_from_obj
    T0 = _start(T, np.random.default_rng(7), 3.0, 1.0, 0.06)
    kp = project(fr.K, T0, info.keypoints_mm)[None]
    image = read_image(fr.image_path, 1)
    args = (kp, np.ones(1), np.ones((1, 1)), fr.K, np.eye(3), [info])
    off = detections(*args, image=image, registration="off")[0]
    on = detections(*args, image=image, registration="on")[0]
    assert off.registration is None and add_s(info.points_mm, T, off.T_src_from_obj) > 5.0
    assert on.registration.accepted and add_s(info.points_mm, T, on.T_src_from_obj) < 1.0
    with pytest.raises(ValueError, match="allowed: on, off"):
        detections(*args, image=image, registration="guess")


def test_over_the_phantom_a_near_start_comes_back_and_a_far_one_never_gets_worse(screw_frames):
    """Vertebrae crossing behind the screw are no quadratic: the background inpainted under its shadow carries them
    across, where a quadratic left them in the residual to pull the pose (ADD-S up to 5.5 mm from 2 deg starts on
    the phantom test before; bench/RESULTS.md). From further off, where the fit may follow the spine, an accepted
    fit is never worse than its start."""
    info = screw_frames.objects[0]
    mesh = Mesh.of(info)
    rng = np.random.default_rng(12)
    for fr in screw_frames.split("test"):
        T = fr.objects[0].T_src_from_obj
        image = read_image(fr.image_path, 1)
        near = register(image, fr.K, _start(T, rng, 3.0, 1.0, 0.04), mesh)
        assert near.accepted and add_s(info.points_mm, T, near.T_src_from_obj) < 1.0, fr.frame
        T0 = _start(T, rng, 4.0, 1.0, 0.08)
        far = register(image, fr.K, T0, mesh)
        if far.accepted:
            assert add_s(info.points_mm, T, far.T_src_from_obj) < add_s(info.points_mm, T, T0), fr.frame


def test_over_the_phantom_the_depth_is_not_pulled_near_by_dark_anatomy(screw_frames):
    """From the poses trained networks gave on six phantom frames (their depth 0.77 to 2.5 times the truth's, their
    axis 2-22 deg off), the fit comes back to the truth. There a near depth's large shadow explains the spine:
    judged by the residual over the region alone the search took it (94, 28), judged beside the far pick's fit it
    won over the object's own small dark shadow (104), and on 107 both judges picked near depths. From 19 deg off
    (127) the last stage needs more than 15 iterations; from 22 deg off (145) the depth searched at the network's
    rotation stays wrong after the fit has turned the rotation right, and is searched again from the fit
    (phantom_frames/frames.yaml)."""
    here = Path(__file__).parent / "phantom_frames"
    info = screw_frames.objects[0]
    mesh = Mesh.of(info)
    for name, fr in yaml.safe_load((here / "frames.yaml").read_text()).items():
        T = np.array(fr["T_src_from_obj"])
        r = register(read_image(here / fr["image"], 1), np.array(fr["K"]), np.array(fr["T_network"]), mesh)
        assert r.accepted and add_s(info.points_mm, T, r.T_src_from_obj) < 1.0, name


def test_the_held_background_needs_pixels_around_the_shadow(screw_frames):
    """Held under its own shadow the background is the frame's pixels off it; a shadow that fills the region (a
    start far too near) leaves nothing to carry across, and the quadratic stands alone."""
    import trimesh

    fr = screw_frames.split("test")[0]
    image = read_image(fr.image_path, 1)
    box = trimesh.creation.box(extents=(20.0, 20.0, 20.0))
    mesh = Mesh(np.asarray(box.vertices, float), np.asarray(box.faces, np.int64))
    T = np.eye(4)
    T[:3, 3] = np.linalg.solve(fr.K, [480.0, 371.0, 1.0]) * 700.0  # at the frame's centre, 700 mm from the source
    prob = _Problem(image, fr.K, T, mesh, 1.0, 0.7)
    prob.hold_background([T])
    off = prob.path_lengths(T).ravel() == 0
    assert prob.background is not None and off.any()
    near = T.copy()
    near[:3, 3] *= 0.3  # its shadow three times as wide as the region's object
    prob.hold_background([T, near])
    assert prob.background is None


def test_a_colour_image_is_refused(screw_frames):
    info = screw_frames.objects[0]
    fr = screw_frames.split("val")[0]
    with pytest.raises(ValueError, match="grey X-ray"):
        register(np.zeros((742, 960, 3), np.float32), fr.K, fr.objects[0].T_src_from_obj, Mesh.of(info))



def test_a_pose_off_the_image_or_behind_the_source_is_left_alone(screw_frames):
    """A network can place a missed screw anywhere (on the phantom it did); there is nothing to fit there."""
    info = screw_frames.objects[0]
    fr = screw_frames.split("val")[0]
    image = read_image(fr.image_path, 1)
    for shift in ([5000.0, 0, 0], [0, 0, -5000.0]):
        T0 = fr.objects[0].T_src_from_obj.copy()
        T0[:3, 3] += shift
        reg = register(image, fr.K, T0, Mesh.of(info))
        assert not reg.accepted and np.array_equal(reg.T_src_from_obj, T0)


class _MirrorPoints:
    """A point stage whose fit took the X-ray's other depth root, the right one a close second: what registration
    must be started from both for."""

    def __init__(self, fit):
        self.fit = fit

    def axis(self, image, kp_src, class_id, K, keypoints_mm, T_start):
        return self.fit


def test_where_the_points_leave_the_depth_mirror_open_both_roots_are_registered(screw_frames):
    from xray6d.model.axis import AxisFit, axis_profile, solve_axis
    from xray6d.model.axis import KINDS

    info = screw_frames.objects[0]
    prof = axis_profile(info)

    def exact(fr):
        pts = prof.view_points(fr.K, fr.objects[0].T_src_from_obj)
        return solve_axis(fr.K, prof, [(pts[[i for i, k in enumerate(KINDS) if k == m]], np.ones(2))
                                       for m in range(4)], fr.objects[0].T_src_from_obj)

    # the frame whose mirror is farthest from the truth (a screw tilted towards the ray)
    fr = max(screw_frames.split("train") + screw_frames.split("val"),
             key=lambda f: add_s(info.points_mm, f.objects[0].T_src_from_obj, exact(f).T_other))
    T, fit = fr.objects[0].T_src_from_obj, exact(fr)
    mirror = fit.T_other
    assert add_s(info.points_mm, T, mirror) > 5.0
    image = read_image(fr.image_path, 1)
    alone = register(image, fr.K, mirror, Mesh.of(info))
    # registration trusts the start's rotation to 30 deg: from the mirror it cannot come back
    assert add_s(info.points_mm, T, alone.T_src_from_obj if alone.accepted else mirror) > 3.43
    kp = project(fr.K, mirror, info.keypoints_mm)[None]
    args = (kp, np.ones(1), np.ones((1, 1)), fr.K, np.eye(3), [info])
    near = _start(T, np.random.default_rng(11), 2.0, 0.5, 0.02)  # the right root, as far off as points put it
    stage = _MirrorPoints(AxisFit(mirror, 0.30, 6, 1 - fit.root, 0.33, near))
    d = detections(*args, image=image, registration="on", points=stage)[0]
    assert np.allclose(d.T_network, mirror)  # the network's pose is the root the points chose
    assert d.registration.accepted and add_s(info.points_mm, T, d.T_src_from_obj) < 1.0
    # with a clear margin only the chosen root is registered
    clear = _MirrorPoints(AxisFit(mirror, 0.30, 6, 1 - fit.root, 3.0, near))
    d = detections(*args, image=image, registration="on", points=clear)[0]
    assert add_s(info.points_mm, T, d.T_src_from_obj) > 3.43


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_the_linear_fit_is_the_least_squares_of_the_free_pixels(screw_frames, seed):
    """The image model solves contrast and background from normal equations kept between evaluations; they must
    give what a least-squares solve of the region's free pixels gives, with and without a held background."""
    info = screw_frames.objects[0]
    fr = screw_frames.split("test")[0]  # over the phantom: saturated pixels and anatomy behind the screw
    rng = np.random.default_rng(seed)
    T = _start(fr.objects[0].T_src_from_obj, rng, 3.0, 0.5, 0.03)
    prob = _Problem(read_image(fr.image_path, 1), fr.K, T, Mesh.of(info), 1.0, 0.7)
    assert 0 < prob.free.sum() < prob.free.size  # the phantom frame has pixels at the floor
    for held in (False, True):
        if held:
            prob.hold_background([T])
            assert prob.background is not None
        P = prob.attenuation(rng.normal(size=7) * 0.5).ravel()
        m = prob.image_model(P.reshape(prob.shape))
        A = np.concatenate([-P[:, None], prob.basis], 1)[prob.free]
        target = prob.image.ravel()[prob.free] - (0 if prob.background is None else prob.background[prob.free])
        coef = np.linalg.lstsq(A, target, rcond=None)[0]
        assert prob.contrast == pytest.approx(coef[0], rel=1e-6, abs=1e-9)
        want = np.concatenate([-P[:, None], prob.basis], 1) @ coef
        if prob.background is not None:
            want = want + prob.background
        np.testing.assert_allclose(m, np.maximum(want, 0), atol=1e-7)
