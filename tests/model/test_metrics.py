"""Metrics against analytic cases."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from xray6d.calibration.instrument import Symmetry
from xray6d.model.metrics import add, add_s, frame_errors, proj_2d, rotation_error_deg, summarise


def _T(R=np.eye(3), t=(0, 0, 700.0)):
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = t
    return T


def test_add_of_a_pure_offset_is_its_length(cube):
    pts = cube.vertices
    assert add(pts, _T(), _T(t=(3, 4, 700))) == pytest.approx(5.0)
    assert add_s(pts, _T(), _T(t=(3, 4, 700))) <= 5.0


def test_add_of_a_rotation_about_the_centre_is_the_mean_chord():
    rng = np.random.default_rng(0)
    pts = rng.normal(size=(500, 3)) * 10
    theta = np.deg2rad(10)
    R = Rotation.from_rotvec([0, 0, theta]).as_matrix()
    # a point at radius r about z moves 2 r sin(theta / 2)
    r = np.linalg.norm(pts[:, :2], axis=1)
    assert add(pts, _T(), _T(R)) == pytest.approx(np.mean(2 * r * np.sin(theta / 2)), rel=1e-9)
    assert rotation_error_deg(np.eye(3), R) == pytest.approx(10.0)


def test_symmetric_object_rotated_about_its_axis_has_add_s_zero():
    # a 40-fold symmetric set of rings about z: rotating by a multiple of 9 degrees maps it onto itself
    n = 40
    phi = np.arange(n) * 2 * np.pi / n
    rings = [np.c_[r * np.cos(phi), r * np.sin(phi), np.full(n, z)] for r, z in ((3.0, -15), (2.0, 0), (3.4, 15))]
    pts = np.vstack(rings)
    R = Rotation.from_rotvec([0, 0, 2 * np.pi / n * 7]).as_matrix()
    T_gt, T_pred = _T(), _T(R)
    assert add_s(pts, T_gt, T_pred) == pytest.approx(0.0, abs=1e-9)
    assert add(pts, T_gt, T_pred) > 1.0
    # the continuous-symmetry angle error ignores the spin about the axis, the plain one does not
    e = frame_errors(pts, np.eye(3), T_gt, T_pred, Symmetry("continuous", (0, 0, 1)))
    assert e["rot_deg"] == pytest.approx(0.0, abs=1e-6) and e["add_mm"] == pytest.approx(0.0, abs=1e-9)
    assert frame_errors(pts, np.eye(3), T_gt, T_pred, Symmetry())["rot_deg"] == pytest.approx(63.0)


def test_screw_spun_about_its_axis_is_near_zero_under_add_s(screw):
    pts = screw.vertices
    R = Rotation.from_rotvec([0, 0, np.deg2rad(37)]).as_matrix()
    assert add_s(pts, _T(), _T(R)) < 0.1 * add(pts, _T(), _T(R))


def test_add_s_is_a_true_nearest_neighbour():
    rng = np.random.default_rng(1)
    pts = rng.normal(size=(300, 3))
    T_pred = _T(Rotation.random(random_state=rng).as_matrix(), (0.2, 0, 700))
    gt = pts + [0, 0, 700]
    pred = pts @ T_pred[:3, :3].T + T_pred[:3, 3]
    brute = np.sqrt(((gt[:, None] - pred[None]) ** 2).sum(-1)).min(1).mean()
    assert add_s(pts, _T(), T_pred) == pytest.approx(brute, rel=1e-12)


@pytest.mark.parametrize("deg, mm", [(0.3, 0.2), (5.0, 5.0), (30.0, 50.0), (170.0, 300.0)])
def test_add_s_on_the_screw_is_the_brute_force_mean(screw, deg, mm):
    """The screw's dense shell, from a near pose to one far off, where the tree is searched longest: the mean of
    the nearest distances, each found by brute force."""
    rng = np.random.default_rng(int(deg))
    pts = screw.vertices[::3]
    T_gt = _T(Rotation.random(random_state=rng).as_matrix(), (10, -20, 800))
    axis = rng.normal(size=3)
    turn = Rotation.from_rotvec(np.deg2rad(deg) * axis / np.linalg.norm(axis)).as_matrix()
    T_pred = _T(turn @ T_gt[:3, :3], T_gt[:3, 3] + mm * rng.normal(size=3) / np.sqrt(3))
    gt = pts @ T_gt[:3, :3].T + T_gt[:3, 3]
    pred = pts @ T_pred[:3, :3].T + T_pred[:3, 3]
    brute = np.concatenate([np.sqrt(((g[:, None] - pred[None]) ** 2).sum(-1)).min(1)
                            for g in np.array_split(gt, 20)]).mean()
    assert add_s(pts, T_gt, T_pred) == pytest.approx(brute, rel=1e-9)


def test_proj_2d_of_a_lateral_shift():
    K = np.array([[1000.0, 0, 480], [0, 1000.0, 371], [0, 0, 1]])
    pts = np.zeros((5, 3))
    # 1 mm lateral at 500 mm depth under f = 1000 px is 2 px
    assert proj_2d(pts, K, _T(t=(0, 0, 500)), _T(t=(1, 0, 500))) == pytest.approx(2.0)


def test_summary_thresholds_and_misses():
    rows = [{"detected": True, "add_mm": a, "proj_px": 1.0, "trans_mm": a, "rot_deg": 0.5} for a in (0.5, 1.2, 2.0)]
    rows.append(frame_errors(np.zeros((1, 3)), np.eye(3), _T(), None, Symmetry()))
    s = summarise(rows, 30.0, False)
    assert s["frames"] == 4 and s["detected"] == 3
    assert s["add_0.1d"] == 75.0  # 3 mm: the three detected frames; the miss fails
    assert s["add_0.05d"] == 50.0  # 1.5 mm
    assert s["add_1mm"] == 25.0
    assert s["add_0.02d"] == 25.0  # 0.6 mm
    assert s["trans_mm_mean"] == pytest.approx(np.mean([0.5, 1.2, 2.0]))


def test_fitness_prefers_accuracy_then_smaller_distance():
    from xray6d.model.metrics import fitness

    base = {"diameter_mm": 30.0, "add_0.1d": 0.0}
    far, near = fitness({**base, "add_mm_mean": 900.0}), fitness({**base, "add_mm_mean": 100.0})
    assert near > far  # no saturation at distances many times d
    one_frame = fitness({**base, "add_0.1d": 0.01, "add_mm_mean": 1e9})
    assert one_frame > fitness({**base, "add_mm_mean": 0.0})


def test_library_plots_leave_the_callers_matplotlib_backend_alone(tmp_path):
    import csv

    import matplotlib

    from xray6d.model.train import plot_results

    matplotlib.use("svg")  # a notebook's or a GUI's choice
    p = tmp_path / "results.csv"
    with open(p, "w", newline="") as fh:
        keys = ["epoch", "loss_kp", "loss_obj", "loss_cls", "lr", "add_0.1d", "add_0.05d", "add_0.02d", "add_1mm",
                "trans_mm_mean", "rot_deg_mean", "kp_px_mean", "centre_px_mean"]
        w = csv.DictWriter(fh, keys)
        w.writeheader()
        w.writerow({k: 1 for k in keys})
    plot_results(p, tmp_path / "results.png")
    assert (tmp_path / "results.png").read_bytes()[:4] == b"\x89PNG"
    assert matplotlib.get_backend().lower() == "svg"


def test_bop_mssd_and_mspd_against_hand_computed_cases(cube, screw):
    from xray6d.model.metrics import extreme_points, frame_errors, mssd_mspd

    K = np.array([[5000.0, 0, 480], [0, 5000.0, 370], [0, 0, 1]])
    T = np.eye(4)
    T[2, 3] = 700.0
    # A pure offset: every vertex moves by it, so MSSD is its length; MSPD is its image, f * 0.5 / z at the centre
    # and a little more for the nearest vertex.
    T2 = T.copy()
    T2[0, 3] += 0.5
    pts = cube.parts[0].mesh.vertices
    s, p = mssd_mspd(extreme_points(pts), K, T, T2, Symmetry().rotations())
    assert np.isclose(s, 0.5)
    z_near = 700.0 + pts[:, 2].min()
    assert 5000 * 0.5 / 700.0 < p <= 5000 * 0.5 / z_near + 1e-9
    # A spin about the screw's own axis is no error under its symmetry, and a large one without it.
    spin = np.eye(4)
    spin[:3, :3] = Symmetry("continuous", screw.symmetry.axis).rotations(37.0)[1]
    pts = np.vstack([q.mesh.vertices for q in screw.parts])
    e_sym = frame_errors(pts, K, T, T @ spin, Symmetry("continuous", screw.symmetry.axis), 960)
    e_none = frame_errors(pts, K, T, T @ spin, Symmetry(), 960)
    assert e_sym["mssd_mm"] < 0.05 and e_none["mssd_mm"] > 1.0
    # The MSSD over the hull equals the MSSD over every vertex (the displacement is convex in the vertex).
    R = np.eye(4)
    R[:3, :3] = Symmetry("continuous", [1.0, 0.3, 0.2]).rotations(3.0)[1]
    full = max(np.linalg.norm(pts @ (T @ R)[:3, :3].T + (T @ R)[:3, 3] - (pts + T[:3, 3]), axis=1))
    assert np.isclose(mssd_mspd(extreme_points(pts), K, T, T @ R, Symmetry().rotations())[0], full)


@pytest.mark.parametrize("scale", [0.985, 0.999, 1.0, 1.012])
def test_depth_error_is_signed_along_the_ray_and_its_median_shows_a_shared_bias(scale):
    # The object slid along its ray by `scale` of its distance from the source: that much depth error, signed; a
    # lateral shift of the same size is almost none (second order).
    pts = np.random.default_rng(3).normal(size=(50, 3)) * 10
    t = np.array([40.0, -25.0, 760.0])
    e = frame_errors(pts, np.eye(3), _T(t=t), _T(t=scale * t), Symmetry())
    assert e["depth_pct"] == pytest.approx(100 * (scale - 1), abs=1e-9)
    side = np.cross(t, [0, 1, 0])
    side *= abs(scale - 1) * np.linalg.norm(t) / np.linalg.norm(side)
    lateral = frame_errors(pts, np.eye(3), _T(t=t), _T(t=t + side), Symmetry())["depth_pct"]
    assert lateral == pytest.approx(100 * (np.hypot(1, scale - 1) - 1), abs=1e-9)
    # a split whose frames share the bias, with their own errors about it: the signed median finds it, and a miss
    # (no depth) and a pose metres off do not move it
    own = np.random.default_rng(4).normal(scale=0.2, size=41)
    rows = [frame_errors(pts, np.eye(3), _T(t=t), _T(t=(scale + o / 100) * t), Symmetry()) for o in own]
    rows += [frame_errors(pts, np.eye(3), _T(t=t), None, Symmetry()),
             frame_errors(pts, np.eye(3), _T(t=t), _T(t=3 * t), Symmetry())]
    s = summarise(rows, 30.0, False)
    assert s["depth_pct_median"] == pytest.approx(100 * (scale - 1) + np.median(own), abs=0.02)
    assert s["depth_abs_pct_median"] >= abs(s["depth_pct_median"]) - 1e-9
