"""Training end to end: overfitting a tiny simulated dataset proves loss, decode, filtering and PnP together;
resume repeats an uninterrupted run; DDP runs on CPU with gloo; the commands behave."""

import csv
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
import yaml
from typer.testing import CliRunner

from xray6d.errors import ConfigError
from xray6d.dataset.reader import read_dataset
from xray6d.model.cli import eval_app, predict_app, train_app
from xray6d.model.checkpoint import load_checkpoint
from xray6d.model.metrics import add
from xray6d.model.config import HYP, TrainConfig
from xray6d.model.checkpoint import save_checkpoint
from xray6d.model.train import train
from xray6d.model.trainkit import Budget, lr_factor
from tests.browser import local_references, needs_chromium, render, share, tinted

ROOT = Path(__file__).resolve().parents[2]
runner = CliRunner()


@pytest.fixture(scope="module")
def overfit_run(overfit_data, tmp_path_factory):
    # Targets at the labeled pose: eight frames, unaugmented, can be memorised pose and all, which proves loss,
    # decode, filtering and PnP against the true pose without the zoom-in stage that the true pose needs otherwise.
    project = tmp_path_factory.mktemp("runs")
    opts = TrainConfig(data=str(overfit_data / "dataset.yaml"), cfg="n", img=160, epochs=350, batch=4, workers=0,
                       augment=False, cache=True, project=str(project), name="overfit", symmetric_targets="as-labeled",
                       hyp={"lr0": 3e-3, "lrf": 0.05, "warmup_epochs": 5, "bn_freeze": 0.25},
                       save_period_s=60.0)  # 350 epochs of two batches, never resumed: last.pt once a minute
    return train(opts).run_dir


def test_overfit_reaches_add_100_percent(overfit_run, overfit_data, tmp_path):
    out = tmp_path / "eval"
    # Eager fp32 named, as for predict below: on a CPU with AVX512-BF16 auto runs bf16, whose 0.1 px more keypoint
    # noise moved one memorised frame from 2.4 to 3.3 mm (0.1d is 3 mm); bf16's agreement is tested on its own.
    r = runner.invoke(eval_app, ["--weights", str(overfit_run / "best.pt"), "--data", str(overfit_data),
                                 "--split", "train", "--out", str(out), "--engine", "torch"])
    assert r.exit_code == 0, r.output
    s = json.loads((out / "metrics.json").read_text())["summary"]["cube"]
    assert s["frames"] == 8 and s["detected"] == 8
    assert s["add_0.1d"] == 100.0, s
    assert s["add_mm_mean"] < 1.5
    assert "ADD 0.1d" in r.output and "3D transl. err." in r.output
    rows = list(csv.DictReader(open(out / "frames.csv")))
    assert len(rows) == 8 and all(float(x["add_mm"]) < 3.0 for x in rows)
    assert (out / "errors.png").stat().st_size > 0


def test_run_folder_and_weights_only_checkpoints(overfit_run):
    for name in ("best.pt", "last.pt"):
        ck = torch.load(overfit_run / name, map_location="cpu", weights_only=True)
        assert ck["net"]["variant"] == "n" and ck["img"] == 160 and ck["objects"][0]["name"] == "cube"
    assert "train" in torch.load(overfit_run / "last.pt", weights_only=True)
    rows = list(csv.DictReader(open(overfit_run / "results.csv")))
    assert [int(r["epoch"]) for r in rows] == list(range(350))
    assert float(rows[-1]["loss_kp"]) < 0.2 * float(rows[0]["loss_kp"])
    opts = yaml.safe_load((overfit_run / "opts.yaml").read_text())
    assert opts["hyp"]["beta"] == 0.2 and len(opts["net"]["anchors"]) == 3
    assert (overfit_run / "results.png").stat().st_size > 0


def test_predict_dicom_folder_against_truth_and_onnx(overfit_run, overfit_data, tmp_path):
    weights = str(overfit_run / "best.pt")
    out = tmp_path / "pred"
    # Eager fp32 named: auto is bf16 on CPUs that multiply it natively, and the comparison below is fp32's.
    r = runner.invoke(predict_app, [str(overfit_data / "dicom"), "--weights", weights, "--out", str(out),
                                    "--engine", "torch"])
    assert r.exit_code == 0, r.output
    ds = read_dataset(overfit_data)
    pts = ds.objects[0].points_mm
    truth = {fr.frame: fr.objects[0].T_src_from_obj for fr in ds.split("train")}
    poses = {}
    for frame, T_gt in truth.items():
        rec = json.loads((out / f"{frame}.json").read_text())
        assert rec["engine"] == "torch"
        det = rec["detections"][0]
        T = np.array(det["T_src_from_obj"])
        poses[frame] = T
        assert add(pts, T_gt, T) < 3.0, frame  # K came from the DICOM header
        assert (out / f"{frame}.png").is_file()
    out2 = tmp_path / "pred-onnx"
    r = runner.invoke(predict_app, [str(overfit_data / "dicom"), "--weights", weights, "--out", str(out2),
                                    "--export", "onnx", "--engine", "onnxruntime"])
    assert r.exit_code == 0, r.output
    assert (out2 / "model.onnx").stat().st_size > 100_000
    for frame, T in poses.items():
        T2 = np.array(json.loads((out2 / f"{frame}.json").read_text())["detections"][0]["T_src_from_obj"])
        assert np.abs(T2[:3, 3] - T[:3, 3]).max() < 0.05


def test_predict_reads_a_vendor_folder_frame_by_frame_and_skips_what_it_cannot(overfit_run, overfit_data,
                                                                               tmp_path):
    """A cine run (one multi-frame file), a JPEG Lossless export, two files of one name in two subfolders and a
    broken file: every frame gets its pose, nothing overwrites anything, the broken file is listed and skipped."""
    import shutil

    import pydicom

    ds = read_dataset(overfit_data)
    frames = ds.split("train")
    src = tmp_path / "src"
    (src / "room1").mkdir(parents=True)
    (src / "room2").mkdir()
    one = pydicom.dcmread(overfit_data / "dicom" / f"{frames[0].frame}.dcm")
    cine = pydicom.dcmread(overfit_data / "dicom" / f"{frames[0].frame}.dcm")
    cine.set_pixel_data(np.stack([one.pixel_array, one.pixel_array]), "MONOCHROME2", bits_stored=int(one.BitsStored))
    cine.NumberOfFrames = 2
    cine.save_as(src / "cine.dcm")
    shutil.copy(overfit_data / "dicom" / f"{frames[0].frame}.dcm", src / "room1" / "a.dcm")
    shutil.copy(overfit_data / "dicom" / f"{frames[1].frame}.dcm", src / "room2" / "a.dcm")
    if shutil.which("dcmcjpeg"):
        subprocess.run(["dcmcjpeg", "+e1", str(src / "room1" / "a.dcm"), str(src / "sv1.dcm")], check=True)
    (src / "broken.dcm").write_bytes(b"")
    out = tmp_path / "pred"
    r = runner.invoke(predict_app, [str(src), "--weights", str(overfit_run / "best.pt"), "--out", str(out)])
    assert r.exit_code == 1, r.output
    assert "skipped" in r.output and "broken.dcm" in r.output and "Traceback" not in r.output
    pts = ds.objects[0].points_mm

    def pose(name):
        rec = json.loads((out / f"{name}.json").read_text())
        return np.array(rec["detections"][0]["T_src_from_obj"]), rec

    T1, rec = pose("cine_0001")
    T2, rec2 = pose("cine_0002")
    assert (rec["frame"], rec2["frame"], rec["frames"]) == (1, 2, 2)
    np.testing.assert_allclose(T1, T2)
    for name, fr in (("room1/a", frames[0]), ("room2/a", frames[1]), ("cine_0001", frames[0])):
        assert add(pts, fr.objects[0].T_src_from_obj, pose(name)[0]) < 3.0, name
    if (src / "sv1.dcm").exists():
        np.testing.assert_allclose(pose("sv1")[0], pose("room1/a")[0])  # lossless: the same pixels, the same pose


def _small_opts(data, project, **kw):
    return TrainConfig(**{"data": str(data / "dataset.yaml"), "cfg": "n", "img": 96, "epochs": 4, "batch": 2,
                          "workers": 0, "project": str(project), **kw})


def test_resume_repeats_an_uninterrupted_run(tiny_data, tmp_path):
    a = train(_small_opts(tiny_data, tmp_path, name="a")).run_dir

    class Stop(Exception):
        pass

    def stop_after_epoch_1(row):
        if row["epoch"] == 1:
            raise Stop

    with pytest.raises(Stop):
        train(_small_opts(tiny_data, tmp_path, name="b"), on_epoch=stop_after_epoch_1)
    b = tmp_path / "b"
    assert load_checkpoint(b / "last.pt")["epoch"] == 1
    # as if the run had gone on past its last checkpoint before it was killed: those rows are dropped on resume
    with open(b / "results.csv", "a") as fh:
        fh.write("2" + ",0" * 14 + "\n")
    train(TrainConfig(data="unused"), resume=b)
    rows = list(csv.DictReader(open(b / "results.csv")))
    assert [int(r["epoch"]) for r in rows] == [0, 1, 2, 3]
    wa, wb = load_checkpoint(a / "last.pt")["train"]["model"], load_checkpoint(b / "last.pt")["train"]["model"]
    for k in wa:
        torch.testing.assert_close(wa[k], wb[k], rtol=0, atol=1e-6, msg=k)


def test_the_schedule_reaches_its_floor_at_the_budget_whatever_the_epochs_speed():
    lrf = 0.01
    f = [lr_factor(s, lrf) for s in np.linspace(0, 1, 11)]
    assert f[0] == 1.0 and f[-1] == pytest.approx(lrf) and all(a > b for a, b in zip(f, f[1:]))
    assert Budget(10).share(5.0) == 0.5 and Budget(10).stop_after(3, 1e9) is None  # the epochs alone
    # half of a one-minute budget spent by epoch 2 of 10: epochs slower than planned, the clock sets the share
    b = Budget(10, 1.0, spent_s=30.0)
    assert b.share(2.0) == pytest.approx(0.5, abs=0.01)
    assert b.share(8.0) == 0.8  # epochs ahead of the clock set it
    assert b.stop_after(3, 20.0) is None  # the next epoch fits the ~30 s left
    assert "after epoch 4 of 10" in b.stop_after(3, 40.0) and "1-minute budget" in b.stop_after(3, 40.0)
    assert b.stop_after(9, 40.0) is None  # the epochs are done, not stopped
    assert Budget(10, 1.0, spent_s=90.0).share(1.0) == 1.0


def test_a_budget_ends_the_run_with_its_rate_at_the_floor_and_a_resume_keeps_its_clock(tiny_data, tmp_path):
    # 6 ms: the first epoch spends it. Unbudgeted, epoch 1 of 4 would end at a rate near lr0 (warm-up aside).
    res = train(_small_opts(tiny_data, tmp_path, name="b", budget_min=1e-4))
    assert res.stopped and "after epoch 1 of 4" in res.stopped
    rows = list(csv.DictReader(open(res.run_dir / "results.csv")))
    assert [r["epoch"] for r in rows] == ["0"] and float(rows[0]["lr"]) <= HYP["lr0"] * HYP["lrf"] * (1 + 1e-9)
    ck = load_checkpoint(res.run_dir / "last.pt")
    assert ck["epoch"] == 0 and ck["train"]["spent_s"] > 0
    # a resume counts the time spent before it: a run that had spent a day stops after its next epoch
    ck["train"]["spent_s"] = 86400.0
    ck["opts"]["budget_min"] = 600.0
    save_checkpoint(res.run_dir / "last.pt", ck)
    again = train(TrainConfig(), resume=res.run_dir)
    assert again.stopped and "after epoch 2 of 4" in again.stopped
    assert load_checkpoint(res.run_dir / "last.pt")["train"]["spent_s"] > 86400.0
    r = runner.invoke(train_app, ["--data", str(tiny_data / "dataset.yaml"), "--cfg", "n", "--img", "64", "--epochs",
                                  "3", "--batch", "2", "--workers", "0", "--project", str(tmp_path), "--name", "cli",
                                  "--budget-min", "0.0001"])
    assert r.exit_code == 0 and "stopped after epoch 1 of 3" in r.output, r.output


def test_ddp_two_processes_gloo(tiny_data, tmp_path):
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2",
           str(Path(sys.executable).with_name("train-pose")), "--data", str(tiny_data / "dataset.yaml"),
           "--cfg", "n", "--img", "64", "--epochs", "2", "--batch", "4", "--workers", "0",
           "--project", str(tmp_path), "--name", "ddp"]
    p = subprocess.run(cmd, capture_output=True, text=True, timeout=300, env=env)
    assert p.returncode == 0, p.stderr[-3000:]
    run = tmp_path / "ddp"
    opts = yaml.safe_load((run / "opts.yaml").read_text())
    assert opts["world_size"] == 2
    assert len(list(csv.DictReader(open(run / "results.csv")))) == 2
    ck = torch.load(run / "last.pt", weights_only=True)
    assert ck["epoch"] == 1 and not any(k.startswith("module.") for k in ck["model"])


def test_augmented_training_runs_and_backgrounds_are_used(tiny_data, tmp_path, monkeypatch):
    import xray6d.model.data as data
    from xray6d.hardware.sim.oracle import render_backgrounds

    from tests.model.conftest import TINY_GEO

    bg = render_backgrounds(tmp_path / "bg", 3, TINY_GEO)
    images = data.read_backgrounds(bg, 1)
    used = []
    real = data.replace_background

    def spy(img, mask, background, xray):
        used.append(background)
        out = real(img, mask, background, xray)
        assert not np.array_equal(out, img)  # the frame's surroundings did change
        return out

    monkeypatch.setattr(data, "replace_background", spy)
    (tmp_path / "hyp.yaml").write_text("aug: {background: 1.0}\n")  # every sample, so the count is exact
    r = runner.invoke(train_app, ["--data", str(tiny_data / "dataset.yaml"), "--cfg", "n", "--img", "64",
                                  "--epochs", "1", "--batch", "2", "--workers", "0", "--backgrounds", str(bg),
                                  "--project", str(tmp_path), "--name", "aug", "--hyp", str(tmp_path / "hyp.yaml")])
    assert r.exit_code == 0, r.output
    assert "kp " in r.output and "obj " in r.output and "cls " in r.output
    assert (tmp_path / "aug" / "best.pt").is_file()
    n_train = len(read_dataset(tiny_data).split("train"))
    assert len(used) == n_train  # one replacement per training sample of the epoch
    assert all(any(np.array_equal(u, b) for b in images) for u in used)  # and each from the user's folder


@pytest.mark.parametrize("app, args, words", [
    (train_app, ["--data", "{data}", "--cfg", "q"], "--cfg"),
    (train_app, ["--data", "{data}", "--img", "100"], "multiple of 32"),
    (train_app, ["--data", "{data}", "--budget-min", "0"], "--budget-min"),
    (train_app, ["--data", "/nonexistent/dataset.yaml"], "not found"),
    (train_app, ["--data", "{data}", "--hyp", "{hyp_bad_key}"], "allowed: lr0"),
    (train_app, ["--data", "{data}", "--hyp", "{hyp_bad_value}"], "aug.degrees"),
    (eval_app, ["--weights", "{junk}", "--data", "{data}"], "not a loadable checkpoint"),
    (eval_app, ["--weights", "{junk}", "--data", "{data}", "--split", "dev"], "allowed: train, val, test"),
    (predict_app, ["{png}", "--weights", "{junk}"], "not a loadable checkpoint"),
])
def test_bad_input_exits_2_with_one_line(tiny_data, tmp_path, app, args, words):
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"not a checkpoint")
    png = next((tiny_data / "images").iterdir())
    (tmp_path / "k.yaml").write_text("lr0: 0.01\nlearning_rate: 0.1\n")
    (tmp_path / "v.yaml").write_text("alpha: 2\naug: {degrees: fast}\n")
    args = [a.format(data=tiny_data / "dataset.yaml", junk=junk, png=png, hyp_bad_key=tmp_path / "k.yaml",
                     hyp_bad_value=tmp_path / "v.yaml") for a in args]
    r = runner.invoke(app, args + ["--project", str(tmp_path)] if app is train_app else args)
    assert r.exit_code == 2, r.output
    lines = [ln for ln in r.output.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: ") and words in lines[0], r.output
    assert not (tmp_path / "exp").exists()


def test_predict_image_needs_its_K(overfit_run, tiny_data, tmp_path):
    png = next((tiny_data / "images").iterdir())
    r = runner.invoke(predict_app, [str(png), "--weights", str(overfit_run / "best.pt"), "--out", str(tmp_path)])
    assert r.exit_code == 2 and "--k FILE" in r.output
    k = tmp_path / "k.yaml"
    k.write_text("K: [[1000, 0, 48], [0, 1000, 40], [0, 0, 1]]\n")
    r = runner.invoke(predict_app, [str(png), "--weights", str(overfit_run / "best.pt"), "--out", str(tmp_path),
                                    "--k", str(k)])
    assert r.exit_code == 0, r.output
    assert json.loads((tmp_path / f"{png.stem}.json").read_text())["K"][0][0] == 1000


def test_precise_bn_statistics_are_the_population_statistics(tiny_data):
    from xray6d.model.data import PoseDataset, collate
    from xray6d.model.network import NetConfig, YoloPose
    from xray6d.model.train import recalibrate_bn

    ds = read_dataset(tiny_data)
    frames = ds.split("train")
    model = YoloPose(NetConfig("n", 1, 1, (((20, 20),) * 3,) * 3)).eval()
    recalibrate_bn(model, frames, 1, 64, 100, 2, torch.device("cpu"))
    assert not model.training
    x, *_ = collate([PoseDataset(frames, 1, 64)[i] for i in range(len(frames))])
    with torch.no_grad():
        y = model.stem.conv(x)
    torch.testing.assert_close(model.stem.bn.running_mean, y.mean((0, 2, 3)), rtol=1e-4, atol=1e-5)
    # the average of per-batch unbiased variances, over equal batches of 2
    v = torch.stack([y[i:i + 2].var((0, 2, 3), unbiased=True) for i in range(0, len(y) - 1, 2)]).mean(0)
    torch.testing.assert_close(model.stem.bn.running_var, v, rtol=1e-4, atol=1e-6)


def test_bf16_engine_matches_fp32_on_a_trained_model(overfit_run, overfit_data):
    """The bf16 engine against eager fp32 on a trained model: keypoints within 0.3 px (issue 13's bar; 0.09 px
    median here with the fp32 head). ADD is bounded loosely: this model sees a 30 mm cube 54 px across at 224 mm,
    where 0.1 px of keypoint moves the depth by ~0.4 mm (0.15 mm median measured), so the issue's 0.05 mm is a
    figure for full-resolution frames, not for this 160x128 check. (Emulated bf16 on CPUs without it: slower, the
    same numbers.)"""
    from xray6d.model.data import read_image
    from xray6d.model.infer import PoseEstimator

    ckpt = load_checkpoint(overfit_run / "best.pt")
    ref, fast = PoseEstimator(ckpt, "torch"), PoseEstimator(ckpt, "bf16")
    assert fast.engine == "bf16" and PoseEstimator(ckpt, "auto").engine in ("bf16", "fast")
    ds = read_dataset(overfit_data)
    pts = ds.objects[0].points_mm
    d_add, d_kp = [], []
    for fr in ds.split("train"):
        image = read_image(fr.image_path, 1)
        a, b = ref.predict(image, fr.K)[0], fast.predict(image, fr.K)[0]
        d_add.append(add(pts, a.T_src_from_obj, b.T_src_from_obj))
        d_kp.append(np.abs(a.keypoints_px - b.keypoints_px).max())
    assert np.median(d_kp) < 0.3 and np.median(d_add) < 0.5, (d_add, d_kp)


def test_int8_engine_against_fp32_on_a_trained_model(overfit_run, overfit_data, tmp_path):
    """The int8 onnxruntime engine (``predict-pose --export onnx-int8``, head in fp32) against eager fp32 on a
    trained model, frame by frame; a frame of another size than it was calibrated at is refused; eval-pose
    measures it.

    Measured here: keypoints 1.4 px median (2.1 px max) from fp32, five times issue 13's 0.3 px bar, which is why
    ``--engine auto`` never chooses int8; with full 8-bit weights on a CPU without VNNI it was 127 px (saturation).
    The activation ranges are the 99.9999th percentiles, which do better on the trained models at a real input
    scale (2.4 px median at img 384 on the screw, ``bench/quant.py``) though not on this 160x128 check (0.86 px at
    the 99.999th); it runs at that size to stay small."""
    from xray6d.model.data import read_image
    from xray6d.model.infer import PoseEstimator

    ckpt = load_checkpoint(overfit_run / "best.pt")
    ds = read_dataset(overfit_data)
    frames = ds.split("train")
    from xray6d.model.quantize import export_onnx_int8

    q = export_onnx_int8(ckpt, tmp_path / "int8.onnx", [read_image(fr.image_path, 1) for fr in frames])
    ref, fast = PoseEstimator(ckpt, "torch"), PoseEstimator(ckpt, "onnxruntime", onnx=q)
    d_kp = []
    for fr in frames:
        image = read_image(fr.image_path, 1)
        a, b = ref.predict(image, fr.K)[0], fast.predict(image, fr.K)[0]
        d_kp.append(np.abs(a.keypoints_px - b.keypoints_px).max())
    assert np.median(d_kp) < 2.0 and np.max(d_kp) < 4.0, d_kp
    with pytest.raises(ConfigError, match="fixed-size"):
        fast.predict(np.zeros((image.shape[0] + 64, image.shape[1]), np.float32), fr.K)
    # eval-pose measures the same engine, frame by frame through the one-image export.
    out = tmp_path / "eval"
    r = runner.invoke(eval_app, ["--weights", str(overfit_run / "best.pt"), "--data", str(overfit_data),
                                 "--split", "train", "--out", str(out), "--engine", "onnxruntime", "--onnx", str(q),
                                 "--refine"])
    assert r.exit_code == 0, r.output
    meta = json.loads((out / "metrics.json").read_text())
    assert meta["engine"] == "onnxruntime" and meta["onnx"] == str(q)
    s = meta["summary"]["cube"]
    # The int8 keypoints' pixel (at 160 px) moves the network-alone depth past 0.1d on some frames; the ball reader,
    # seeded by them, recovers every one, and the summary keeps both figures.
    assert s["frames"] == 8 and s["detected"] == 8 and s["add_0.1d"] == 100.0, s
    assert s["network"]["frames"] == 8 and s["network"]["add_0.1d"] <= s["add_0.1d"], s


def test_bf16_training_keeps_fp32_master_weights_and_records_its_arithmetic(tiny_data, tmp_path):
    res = train(_small_opts(tiny_data, tmp_path, name="bf16", precision="bf16", epochs=2))
    ck = torch.load(res.run_dir / "last.pt", weights_only=True)
    assert all(v.dtype == torch.float32 for v in ck["train"]["model"].values() if v.is_floating_point())
    rows = list(csv.DictReader(open(res.run_dir / "results.csv")))
    assert len(rows) == 2 and all(np.isfinite(float(r["loss_kp"])) for r in rows)
    opts = yaml.safe_load((res.run_dir / "opts.yaml").read_text())
    assert opts["arithmetic"]["mode"] == "bf16" and opts["opts"]["precision"] == "bf16"


def test_a_symmetric_class_trains_on_the_keypoints_its_view_determines(tmp_path):
    """The screw's training targets are those of its canonical pose (model.geometry.canonical_pose) and of its
    mirror in depth, which casts the same shadow, unless the config asks for the labels as they are; the zoom-in
    stage's targets are the canonical pose alone."""
    from xray6d.hardware.sim.oracle import make_sim_dataset
    from xray6d.model.geometry import canonical_frames, view_keypoints
    from xray6d.model.train import Trainer

    from .conftest import ROOT, TINY_GEO

    data = make_sim_dataset(tmp_path / "screw", [ROOT / "fixtures/objects/screw.yaml"], 4, TINY_GEO, seed=5)
    ds = read_dataset(data)
    labeled = ds.split("train")
    canon = canonical_frames(labeled, ds.objects)
    moved = [np.abs(a.objects[0].keypoints_px - b.objects[0].keypoints_px).max() for a, b in zip(labeled, canon)]
    assert min(moved) > 0.5, moved
    for mode, groups in (("view", 2), ("as-labeled", 1)):
        t = Trainer(_small_opts(data, tmp_path / mode, epochs=1, symmetric_targets=mode, augment=False))
        assert t.dataset.groups == groups
        for i, fr in enumerate(labeled):
            tg = t.dataset[i][1][:, 2:].numpy().reshape(-1, groups, 9, 2)[0]
            A = t.dataset.size[0] / max(fr.image_size)
            if mode == "view":
                want = view_keypoints(fr.K, fr.objects[0].T_src_from_obj, ds.objects[0])
                np.testing.assert_allclose(want[0], canon[i].objects[0].keypoints_px, atol=1e-9)
            else:
                want = fr.objects[0].keypoints_px[None]
            np.testing.assert_allclose(tg, (want + 0.5) * A - 0.5, atol=1e-3)


def test_two_stages_train_save_in_one_checkpoint_and_run_alike_in_eval_and_predict(tiny_data, tmp_path):
    """The zoom-in stage trains after a whole-frame run (--zoom --first) into a checkpoint that holds both; its
    validation runs both; eval-pose and predict-pose run both by default and agree frame by frame; resume keeps
    the first stage."""
    res1 = train(_small_opts(tiny_data, tmp_path, name="whole", epochs=1))
    res2 = train(_small_opts(tiny_data, tmp_path, name="zoom", epochs=2, zoom=64, first=str(res1.run_dir / "best.pt")))
    ck = load_checkpoint(res2.run_dir / "last.pt")
    first = load_checkpoint(res1.run_dir / "best.pt")
    assert ck["zoom"]["img"] == 64 and ck["zoom"]["context"] == 1.5 and ck["img"] == first["img"]
    assert ck["zoom"]["net"]["extra_kp"] == 5 and first["net"]["extra_kp"] == 0  # the cube's five balls
    assert all(torch.equal(ck["model"][k], first["model"][k]) for k in first["model"])
    assert not all(torch.equal(ck["zoom"]["model"][k], ck["model"].get(k, torch.zeros(0)))
                   for k in ck["zoom"]["model"])
    rows = list(csv.DictReader(open(res2.run_dir / "results.csv")))
    assert len(rows) == 2 and all(r["add_0.1d_view"] != "" for r in rows)
    with pytest.raises(ConfigError, match="--first"):
        train(_small_opts(tiny_data, tmp_path, name="nofirst", zoom=64))

    from xray6d.model.data import read_image
    from xray6d.model.infer import PoseEstimator

    ds = read_dataset(tiny_data)
    frames = ds.split("train") + ds.split("val")
    both, whole = PoseEstimator(ck, "torch"), PoseEstimator(ck, "torch", zoom=False)
    assert both.zoom is not None and whole.zoom is None
    out = tmp_path / "eval"
    r = runner.invoke(eval_app, ["--weights", str(res2.run_dir / "last.pt"), "--data", str(tiny_data),
                                 "--split", "val", "--out", str(out), "--conf", "0", "--engine", "torch"])
    assert r.exit_code == 0, r.output
    assert "the network alone" in r.output
    evaluated = {row["frame"]: row for row in csv.DictReader(open(out / "frames.csv"))}
    pred = tmp_path / "pred"
    r = runner.invoke(predict_app, [str(tiny_data / "dicom"), "--weights", str(res2.run_dir / "last.pt"), "--out",
                                    str(pred), "--conf", "0", "--engine", "torch"])
    assert r.exit_code == 0, r.output
    for fr in frames:
        # predict-pose read the DICOM and its header's K: the same input here.
        rec = json.loads((pred / f"{fr.frame}.json").read_text())
        image, K = read_image(tiny_data / "dicom" / f"{fr.frame}.dcm", 1), np.array(rec["K"])
        a, b = both.predict(image, K, 0.0)[0], whole.predict(image, K, 0.0)[0]
        assert a.zoom_confidence is not None and b.zoom_confidence is None
        z = both.zoom(image, b.keypoints_px, 0)  # the second pass, on the window around the first's keypoints
        assert z.confidence == pytest.approx(a.zoom_confidence) and not np.allclose(z.keypoints_px, b.keypoints_px)
        assert z.keypoints_px.shape == (9, 2) and z.fiducials_px.shape == (5, 2)
        det = rec["detections"][0]
        np.testing.assert_allclose(det["keypoints_px"], a.keypoints_px, atol=0.05)
        assert det["zoom_confidence"] == pytest.approx(a.zoom_confidence, abs=1e-3)
        a = both.predict(image, fr.K, 0.0)[0]  # eval-pose reads the dataset's DICOM, with the label's K
        if fr.frame in evaluated and a.T_src_from_obj is None:  # PnP failed on an untrained network's keypoints
            assert float(evaluated[fr.frame]["add_mm"]) == float("inf")
        elif fr.frame in evaluated:
            assert float(evaluated[fr.frame]["add_mm"]) == pytest.approx(
                add(ds.objects[0].points_mm, fr.objects[0].T_src_from_obj, a.T_src_from_obj), rel=1e-3, abs=1e-3)
    resumed = train(TrainConfig(), resume=res2.run_dir / "last.pt")
    assert resumed.run_dir == res2.run_dir


def _detected_by_both(weights: Path, data: Path, split: str, tmp_path: Path, *conf: str) -> tuple[dict, dict]:
    """eval-pose's and predict-pose's verdicts per frame of ``split``, at their defaults or at ``conf``: frame ->
    (detected, score) from eval's frames.csv, and frame -> the detection's confidence or None from predict's JSON."""
    tag = "-".join(conf) or "default"
    r = runner.invoke(eval_app, ["--weights", str(weights), "--data", str(data), "--split", split,
                                 "--out", str(tmp_path / f"eval-{tag}"), *conf])
    assert r.exit_code == 0, r.output
    rows = {row["frame"]: (bool(int(row["detected"])), float(row["confidence"]))
            for row in csv.DictReader(open(tmp_path / f"eval-{tag}" / "frames.csv"))}
    r = runner.invoke(predict_app, [str(data / "dicom"), "--weights", str(weights), "--out",
                                    str(tmp_path / f"pred-{tag}"), *conf])
    assert r.exit_code == 0, r.output
    recs = {f: json.loads((tmp_path / f"pred-{tag}" / f"{f}.json").read_text()) for f in rows}
    found = {f: (rec["detections"][0]["confidence"] if rec["detections"] else None) for f, rec in recs.items()}
    n_pred = sum(json.loads(p.read_text())["detections"] != [] for p in (tmp_path / f"pred-{tag}").glob("*.json"))
    assert f"{n_pred} of " in r.output and "frames with a detection" in r.output
    return rows, found


def test_eval_and_predict_detect_the_same_frames(tiny_data, tmp_path):
    """One threshold policy: the frames eval-pose counts as detected are, frame by frame, those predict-pose writes
    a detection for, with the same score, at both commands' defaults and at a threshold between the frames'
    scores; an overlay without a detection says so on the image."""
    res = train(_small_opts(tiny_data, tmp_path, name="whole", epochs=2))
    weights = res.run_dir / "best.pt"
    rows, found = _detected_by_both(weights, tiny_data, "train", tmp_path)
    for f, (detected, score) in rows.items():
        assert detected == (found[f] is not None), (f, rows, found)
        if found[f] is not None:
            assert found[f] == pytest.approx(score, abs=1e-6)
    scores = sorted(s for _, s in rows.values())
    assert len(scores) == 4 and scores[1] < scores[2], scores
    cut = (scores[1] + scores[2]) / 2
    rows, found = _detected_by_both(weights, tiny_data, "train", tmp_path, "--conf", f"{cut:.8f}")
    assert sum(d for d, _ in rows.values()) == 2
    assert {f for f, (d, _) in rows.items() if d} == {f for f, c in found.items() if c is not None}

    from xray6d.model.predict import overlay

    image = np.full((80, 96), 0.5, np.float32)
    said = overlay(image, [], np.eye(3), [], 0.1)  # the bare frame would be 127 everywhere
    assert said.shape == (80, 96, 3) and (said != 127).any()


@needs_chromium
def test_eval_report_html_shows_the_table_the_histograms_and_the_worst_frames(tiny_data, tmp_path):
    res = train(_small_opts(tiny_data, tmp_path, name="whole", epochs=1))
    out = tmp_path / "eval"
    r = runner.invoke(eval_app, ["--weights", str(res.run_dir / "best.pt"), "--data", str(tiny_data), "--split",
                                 "train", "--out", str(out), "--conf", "0"])
    assert r.exit_code == 0, r.output
    page = out / "report.html"
    text = page.read_text()
    assert "The paper&#x27;s table" in text and "ADD(-S) 0.1d [%]" in text and "network alone" in text
    refs, missing = local_references(page)
    assert sum(ref.startswith("worst/") for ref in refs) >= 4 and not missing, (refs, missing)
    console, shot = render(page, tmp_path)
    assert console == [], console
    # the worst frames' red truth boxes and the histograms' blue bars are on the screen
    assert tinted(shot, 2) > 1e-4 and share(shot, (180, 119, 31), 30) > 1e-3
