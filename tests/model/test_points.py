"""The point stage (model.points): its targets and decoding invert each other, its loss prefers the true points, a
small network learns to find dark discs to a fraction of a pixel, the pose solved on the points is the true one
among the 48 a cube's X-ray allows, and a point run trains after a whole-frame run into one checkpoint that
eval-pose and predict-pose run."""

import csv
import json

import numpy as np
import pytest
import torch
from hypothesis import given, settings, strategies as st
from scipy.spatial.transform import Rotation
from typer.testing import CliRunner

from xray6d.calibration.xray import project
from xray6d.dataset.reader import read_dataset
from xray6d.errors import ConfigError
from xray6d.model.checkpoint import load_checkpoint, save_checkpoint
from xray6d.model.cli import eval_app, predict_app
from xray6d.model.config import HYP, TrainConfig
from xray6d.model.fiducials import resolve
from xray6d.model.geometry import view_poses
from xray6d.model.infer import PoseEstimator, detections
from xray6d.model.metrics import add
from xray6d.model.points import (PointConfig, PointNet, PointResult, PointStage, _max3, decode_points, point_loss,
                                 point_targets)
from xray6d.model.train import train

runner = CliRunner()


def _apart(rng, n, lo, hi, gap):
    """``n`` points (n, 2) uniform in [lo, hi)^2, at least ``gap`` apart."""
    out = []
    while len(out) < n:
        p = rng.uniform(lo, hi, 2)
        if all(np.linalg.norm(p - q) >= gap for q in out):
            out.append(p)
    return np.array(out)


def _perfect_output(heat, offset):
    """The raw output (B, 3 M, h, w) a network would give that matched the targets exactly."""
    B, M, h, w = heat.shape
    out = torch.zeros(B, M, 3, h, w)
    out[:, :, 0] = torch.logit(heat.clamp(1e-4, 1 - 1e-4))
    out[:, :, 1:] = offset
    return out.view(B, 3 * M, h, w)


@settings(max_examples=40, deadline=None)
@given(st.integers(0, 2**31 - 1), st.integers(1, 6), st.integers(0, 1))
def test_targets_decode_back_to_their_points_to_a_fraction_of_a_pixel(seed, n, m):
    rng = np.random.default_rng(seed)
    pts = _apart(rng, n, 0.0, 63.0, 8.0)  # window px of a 64 px window: 32 x 32 maps, 4 output px apart
    heat, off, mask = point_targets(torch.tensor(pts)[None], torch.tensor([1]), torch.tensor([m]), (2, 2, 32, 32))
    assert heat[0].max() == 0 and heat[1, 1 - m].max() == 0  # another image, another class: nothing
    assert int(heat[1, m].eq(1).sum()) == n and mask[1, m].sum() <= 9 * n
    got, scores = decode_points(_perfect_output(heat, off))[1][m]
    assert len(got) == n and np.all(scores > 0.99)
    d = np.linalg.norm(pts[:, None] - got[None], axis=2)
    assert d.min(1).max() < 1e-4


@settings(max_examples=30, deadline=None)
@given(st.integers(0, 2**31 - 1), st.integers(1, 9), st.integers(1, 9), st.booleans())
def test_the_peaks_neighbourhood_maximum_is_max_poolings_bit_for_bit(seed, h, w, ties):
    """decode_points' 3 x 3 maximum (two 3-tap passes, 20 times faster on CPU) against PyTorch's pooling, on maps
    of any size down to one pixel, with ties (a plateau's pixels are all peaks in both) and infinities."""
    g = torch.Generator().manual_seed(seed)
    p = torch.randn(2, 3, h, w, generator=g)
    if ties:
        p = torch.round(p)
        p[0, 0, 0, 0] = float("inf")
        p[1, 2, -1, -1] = float("-inf")
    assert torch.equal(_max3(p), torch.nn.functional.max_pool2d(p, 3, 1, 1))


def test_the_loss_is_least_at_the_true_points():
    rng = np.random.default_rng(3)
    pts = _apart(rng, 4, 4.0, 60.0, 10.0)
    heat, off, mask = point_targets(torch.tensor(pts)[None], torch.tensor([0]), torch.tensor([0]), (1, 1, 32, 32))
    best, parts = point_loss(_perfect_output(heat, off), heat, off, mask)
    assert parts[1] == 0
    moved = torch.tensor(pts + [2.0, 0.0])[None]  # every point 2 window px (one output px) off
    h2, o2, _ = point_targets(moved, torch.tensor([0]), torch.tensor([0]), (1, 1, 32, 32))
    worse, _ = point_loss(_perfect_output(h2, o2), heat, off, mask)
    sub, _ = point_loss(_perfect_output(heat, off + 0.25 * mask[:, :, None]), heat, off, mask)
    assert worse > 10 * best and sub > best


def _discs(rng, n_img, size=64, n=3, r=(2.0, 3.5)):
    """Images (B, 1, size, size) of ``n`` dark discs on a noisy bright field, and their centres (B, n, 2) px,
    rendered at 4x and averaged down (sub-pixel edges, as a detector's)."""
    imgs, centres = [], []
    s = 4
    yy, xx = np.mgrid[0:size * s, 0:size * s]
    fine_x, fine_y = (xx + 0.5) / s - 0.5, (yy + 0.5) / s - 0.5
    for _ in range(n_img):
        c = _apart(rng, n, 6.0, size - 7.0, 10.0)
        img = np.full((size * s, size * s), rng.uniform(0.6, 0.9))
        for (x, y) in c:
            img[(fine_x - x) ** 2 + (fine_y - y) ** 2 <= rng.uniform(*r) ** 2] -= rng.uniform(0.3, 0.5)
        img = img.reshape(size, s, size, s).mean((1, 3)) + rng.normal(0, 0.02, (size, size))
        imgs.append(np.clip(img, 0, 1)[None])
        centres.append(c)
    return torch.tensor(np.array(imgs), dtype=torch.float32), np.array(centres)


def test_a_small_point_network_learns_to_find_dark_discs_to_a_fraction_of_a_pixel():
    torch.manual_seed(0)
    rng = np.random.default_rng(0)
    net = PointNet(PointConfig(1, 1, width=8))
    opt = torch.optim.Adam(net.parameters(), 3e-3)
    net.train()
    for step in range(300):
        x, c = _discs(rng, 8)
        heat, off, mask = point_targets(torch.tensor(c), torch.arange(8).repeat_interleave(1), torch.zeros(8),
                                        (8, 1, 32, 32))
        loss, _ = point_loss(net(x), heat, off, mask)
        opt.zero_grad()
        loss.backward()
        opt.step()
    net.eval()
    x, c = _discs(np.random.default_rng(99), 16)
    with torch.no_grad():
        dec = decode_points(net(x))
    near, stray = [], 0
    for b in range(16):
        pts, _ = dec[b][0]
        d = np.linalg.norm(c[b][:, None] - pts[None], axis=2) if len(pts) else np.full((3, 1), np.inf)
        near += list(d.min(1))
        stray += int((d.min(0) > 2).sum()) if len(pts) else 0
    near = np.array(near)
    assert np.mean(near < 1.0) >= 0.9, near
    assert np.median(near[near < 1.0]) < 0.35, np.median(near)
    assert stray <= 2


def _angle_deg(Ra, Rb):
    return float(np.degrees(Rotation.from_matrix(Ra.T @ Rb).magnitude()))


@pytest.mark.parametrize("precision", [None, 0.18])
@pytest.mark.parametrize("seed", range(6))
def test_the_pose_on_the_points_is_the_true_one_among_the_48(tiny_data, seed, precision):
    """Points at the balls' projections (shuffled, with 0.05 px of noise), from any of the 48 poses a
    whole-frame network predicts, 15 degrees and 5 mm off: the true pose, to what the noise allows, whether the
    candidates are fitted first (the image's blobs) or the balls searched first (a network's points)."""
    o = read_dataset(tiny_data).objects[0]
    rng = np.random.default_rng(seed)
    f = rng.uniform(2500, 5000)
    K = np.array([[f, 0, rng.uniform(400, 560)], [0, f * rng.uniform(0.98, 1.02), rng.uniform(300, 440)], [0, 0, 1]])
    T = np.eye(4)
    T[:3, :3] = Rotation.random(random_state=seed).as_matrix()
    T[:3, 3] = [rng.uniform(-30, 30), rng.uniform(-30, 30), rng.uniform(600, 800)]
    start = view_poses(T, o)[rng.integers(48)].copy()
    axis = rng.normal(size=3)
    start[:3, :3] = Rotation.from_rotvec(axis / np.linalg.norm(axis) * np.deg2rad(15)).as_matrix() @ start[:3, :3]
    start[:3, 3] += rng.normal(size=3) * 5 / np.sqrt(3)
    pts = project(K, T, o.fiducials.centres_mm) + rng.normal(0, 0.05, (5, 2))
    got = resolve(np.zeros((1000, 1000), np.float32), K, start, o.fiducials, refine=True,
                  blobs=pts[rng.permutation(5)], precision_px=precision)
    assert got.refined and got.matched == 5
    assert _angle_deg(got.T_src_from_obj[:3, :3], T[:3, :3]) < 0.5
    assert add(o.points_mm, T, got.T_src_from_obj) < 0.02 * o.diameter_mm


class _TruePoints(PointStage):
    """A point stage that finds the fiducials exactly where the truth projects them: the geometry after the
    network, tested on its own."""

    def __init__(self, K, T, fid):
        self.pts = project(K, T, fid.centres_mm)

    def __call__(self, image, kp_src, class_id):
        return PointResult(self.pts[::-1].copy(), np.ones(len(self.pts)), np.eye(3))


def test_detections_take_the_pose_on_the_points_and_report_its_keypoints(tiny_data):
    ds = read_dataset(tiny_data)
    fr, o = ds.split("train")[0], ds.objects[0]
    T = fr.objects[0].T_src_from_obj
    wrong = view_poses(T, o)[30]  # a mirrored member, as the whole frame may give
    kp = project(fr.K, wrong, o.keypoints_mm)[None]
    image = np.ones(tuple(fr.image_size[::-1]), np.float32)
    d = detections(kp, np.array([0.9]), np.ones((1, 1)), fr.K, np.eye(3), ds.objects, 0.0, image,
                   points=_TruePoints(fr.K, T, o.fiducials))[0]
    assert d.points is not None and d.points.matched == 5
    assert add(o.points_mm, T, d.T_src_from_obj) < 1e-3 and np.allclose(d.T_network, d.T_src_from_obj)
    np.testing.assert_allclose(d.keypoints_px, project(fr.K, T, o.keypoints_mm), atol=1e-3)
    plain = detections(kp, np.array([0.9]), np.ones((1, 1)), fr.K, np.eye(3), ds.objects, 0.0, image)[0]
    assert plain.points is None and add(o.points_mm, T, plain.T_src_from_obj) > 1.0


def test_a_point_run_trains_after_the_first_stage_into_one_checkpoint_that_both_commands_run(tiny_data, tmp_path):
    def opts(**kw):
        return TrainConfig(**{"data": str(tiny_data / "dataset.yaml"), "cfg": "n", "img": 96, "epochs": 1,
                              "batch": 2, "workers": 0, "project": str(tmp_path), **kw})

    first = train(opts(name="whole")).run_dir / "best.pt"
    run = train(opts(name="pts", epochs=2, points=64, first=str(first))).run_dir
    ck, one = load_checkpoint(run / "last.pt"), load_checkpoint(first)
    assert ck["points"]["img"] == 64 and ck["points"]["net"] == {"channels": 1, "maps": 1, "width": 16,
                                                                "relevel": True}
    assert all(torch.equal(ck["model"][k], one["model"][k]) for k in one["model"]) and "zoom" not in ck
    rows = list(csv.DictReader(open(run / "results.csv")))
    assert [r["epoch"] for r in rows] == ["0", "1"] and all(r["points_found_1px"] != "" for r in rows)
    assert (run / "results.png").stat().st_size > 0 and (run / "best.pt").is_file()

    est = PoseEstimator(ck, "torch")
    assert est.points is not None and PoseEstimator(ck, "torch", points=False).points is None
    out = tmp_path / "eval"
    r = runner.invoke(eval_app, ["--weights", str(run / "last.pt"), "--data", str(tiny_data), "--split", "val",
                                 "--out", str(out), "--conf", "0"])
    assert r.exit_code == 0, r.output
    pred = tmp_path / "pred"
    r = runner.invoke(predict_app, [str(tiny_data / "dicom"), "--weights", str(run / "last.pt"), "--out",
                                    str(pred), "--conf", "0"])
    assert r.exit_code == 0, r.output
    evaluated = {row["frame"]: row for row in csv.DictReader(open(out / "frames.csv"))}
    for name, row in evaluated.items():
        det = json.loads((pred / f"{name}.json").read_text())["detections"]
        assert det, name
        if det[0]["T_src_from_obj"] is not None and np.isfinite(float(row["add_mm"])):
            gt = next(f for f in read_dataset(tiny_data).split("val") if f.frame == name).objects[0].T_src_from_obj
            assert float(row["add_mm"]) == pytest.approx(add(est.objects[0].points_mm, gt,
                                                             np.array(det[0]["T_src_from_obj"])), rel=1e-3, abs=1e-3)

    resumed = train(TrainConfig(), resume=run)  # both epochs are done: it ends where it was
    assert resumed.run_dir == run and len(list(csv.DictReader(open(run / "results.csv")))) == 2

    # A budget the first epoch spends (6 ms) ends the run there, its rate at the floor (unbudgeted: ~points_lr0);
    # a narrower network is what its checkpoint holds and what predict-pose builds from it.
    short = train(opts(name="pts-budget", epochs=3, points=64, points_width=8, first=str(first), budget_min=1e-4))
    assert short.stopped and "after epoch 1 of 3" in short.stopped
    rows = list(csv.DictReader(open(short.run_dir / "results.csv")))
    assert len(rows) == 1 and float(rows[0]["lr"]) == pytest.approx(HYP["points_lr0"] * HYP["lrf"])
    narrow = load_checkpoint(short.run_dir / "last.pt")
    assert narrow["train"]["spent_s"] > 0 and narrow["points"]["net"]["width"] == 8
    assert PoseEstimator(narrow, "torch").points.model.e0[0].conv.out_channels == 8

    damaged = dict(ck)
    damaged["points"] = {**ck["points"], "model": {k: v for k, v in ck["points"]["model"].items()
                                                   if not k.startswith("out.")}}
    save_checkpoint(tmp_path / "bad.pt", damaged)
    with pytest.raises(ConfigError, match="points.model"):
        load_checkpoint(tmp_path / "bad.pt")


def test_a_point_run_says_what_it_needs(tiny_data, tmp_path):
    base = {"data": str(tiny_data / "dataset.yaml"), "cfg": "n", "img": 96, "epochs": 1, "batch": 2, "workers": 0,
            "project": str(tmp_path)}
    with pytest.raises(ConfigError, match="--first"):
        train(TrainConfig(**base, points=64))
    with pytest.raises(ConfigError, match="--zoom"):
        train(TrainConfig(**base, points=64, zoom=64, first="x.pt"))
    with pytest.raises(ValueError, match="multiple of 32"):
        TrainConfig(**base, points=70)
    with pytest.raises(ValueError, match="1 or an even count"):
        TrainConfig(**base, points=64, val_views=3)


def test_a_point_stage_reads_no_windows_as_no_maps():
    """PointStage.axis asks for the views left after its probes, none where the probes were all of them."""
    stage = PointStage(PointNet(PointConfig(1, 4, width=8)).eval(), 64, layout=[(0, 4)])
    image = np.random.default_rng(0).random((120, 160), dtype=np.float32)
    assert stage.maps_in(image, [], 0) == []
    (maps,) = stage.maps_in(image, [np.eye(3)], 0)
    assert len(maps) == 4 and all(p.shape[1] == 2 and len(p) == len(sc) for p, sc in maps)


@pytest.mark.parametrize("level", [False, True])
def test_a_relevelling_point_stage_sees_the_same_window_behind_a_uniform_slab(level):
    """Behind a slab of even thickness, a re-levelling point network gets the very windows it gets over air, so
    its points cannot move; one from before re-levelling (its checkpoint without the key) gets them lowered."""
    cfg = PointConfig.from_dict({"channels": 1, "maps": 4, "width": 8, **({"relevel": True} if level else {})})
    assert cfg.relevel is level and PointConfig.from_dict(cfg.to_dict()) == cfg
    stage = PointStage(PointNet(cfg).eval(), 64, layout=[(0, 4)])
    seen = []
    forward = stage.forward
    stage.forward = lambda x: seen.append(x.copy()) or forward(x)
    rng = np.random.default_rng(4)
    air = rng.uniform(0.5, 0.9, (120, 160)).astype(np.float32)
    A = [np.array([[1, 0, -30.0], [0, 1, -20.0], [0, 0, 1]]),
         np.array([[0.9, 0.2, -10.0], [-0.2, 0.9, 5.0], [0, 0, 1]])]
    over_air = stage.maps_in(air, A, 0)
    behind = stage.maps_in(air - np.float32(0.26), A, 0)
    if level:
        np.testing.assert_allclose(seen[1], seen[0], atol=1e-6)
        for a, b in zip(over_air, behind):
            for (pa, sa), (pb, sb) in zip(a, b):
                np.testing.assert_allclose(pb, pa, atol=1e-4)
                np.testing.assert_allclose(sb, sa, atol=1e-5)
    else:
        np.testing.assert_allclose(seen[1], seen[0] - 0.26, atol=1e-6)
