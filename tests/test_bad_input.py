"""Every class of bad input, one test each, through the console-script entry point (``run_app``) as a user meets
it: exit code 2, one line starting ``error:`` (no traceback, no Typer panel, no echo of the input), the words that
say what is wrong, and nothing half-written.

The table is the record issue 12 asks for; ``tests/test_bad_input.py::CASES`` lists the classes.
"""

from __future__ import annotations

import errno
import json
import pickle
import shutil
import zipfile
from pathlib import Path

import pytest
import yaml

import xray6d.cli_errors as cli_errors
from xray6d.cli_errors import run_app

ROOT = Path(__file__).resolve().parents[1]
FIX = ROOT / "fixtures"


def _apps():
    from xray6d.acquire.cli import app as acquire
    from xray6d.calibration.cli import app as calibrate
    from xray6d.hardware.sim.cli import app as carm_sim
    from xray6d.labeling.cli import app as label
    from xray6d.model.cli import eval_app, predict_app, train_app

    return {"acquire": acquire, "calibrate": calibrate, "carm-sim": carm_sim, "label": label,
            "train-pose": train_app, "eval-pose": eval_app, "predict-pose": predict_app}


# ---------------------------------------------------------------------------------------------------- fixtures

class Env:
    """Valid inputs built once (a session, a dataset, a checkpoint, calibrations), and helpers to spoil copies."""

    def __init__(self, root: Path):
        self.root = root
        self.n = 0

    def tmp(self, name: str = "x") -> Path:
        self.n += 1
        p = self.root / f"case{self.n}" / name
        p.parent.mkdir(parents=True, exist_ok=True)
        return p

    def file(self, data: bytes | str, name: str = "f.yaml") -> Path:
        p = self.tmp(name)
        p.write_bytes(data.encode() if isinstance(data, str) else data)
        return p

    def plan(self, edit=None, lab: Path | None = None, **top) -> Path:
        spec = yaml.safe_load((FIX / "plans/smoke.yaml").read_text())
        spec["lab"] = str(lab or FIX / "lab/default.yaml")
        spec["object"] = str(FIX / "objects/cube.yaml")
        spec.update(top)
        if edit:
            edit(spec)
        return self.file(yaml.safe_dump(spec), "plan.yaml")

    def lab(self, edit) -> Path:
        spec = yaml.safe_load((FIX / "lab/default.yaml").read_text())
        for k in ("carm", "board", "knobs"):
            spec[k] = str((FIX / "lab" / spec[k]).resolve())
        edit(spec)
        return self.file(yaml.safe_dump(spec), "lab.yaml")

    def dataset(self, edit_yaml=None, edit_files=None) -> Path:
        d = self.tmp("data")
        shutil.copytree(self.data, d)
        if edit_yaml:
            y = yaml.safe_load((d / "dataset.yaml").read_text())
            edit_yaml(y)
            (d / "dataset.yaml").write_text(yaml.safe_dump(y))
        if edit_files:
            edit_files(d)
        return d / "dataset.yaml"

    def label_edit(self, col: int, value: float) -> Path:
        def f(d):
            lab = sorted((d / "labels").glob("*.txt"))[0]
            vals = lab.read_text().split()
            vals[col] = repr(value)
            lab.write_text(" ".join(vals) + "\n")
        return self.dataset(edit_files=f)

    def ckpt(self, edit) -> Path:
        import torch

        ck = torch.load(self.weights, map_location="cpu", weights_only=True)
        edit(ck)
        p = self.tmp("w.pt")
        torch.save(ck, p)
        return p


@pytest.fixture(scope="module")
def env(tmp_path_factory):
    from xray6d.hardware.sim.oracle import SimGeometry, make_sim_dataset
    from xray6d.model.config import TrainConfig
    from xray6d.model.train import train
    from tests.calibration.calib_sessions import acquire, truth_calibration

    root = tmp_path_factory.mktemp("bad")
    e = Env(root)
    e.data = make_sim_dataset(root / "data", [FIX / "objects/cube.yaml"], 6,
                              SimGeometry(image_size=(96, 80), sid_mm=(950, 1050), fov_mm=(480, 520),
                                          depth_mm=(220, 260), margin=0.05), seed=2, val_fraction=0.34, dicom=True)
    e.weights = train(TrainConfig(data=str(e.data / "dataset.yaml"), cfg="n", img=64, epochs=1, batch=2, workers=0,
                                  augment=False, project=str(root / "runs"), name="w")).run_dir / "best.pt"
    e.session = acquire(FIX / "plans/smoke.yaml", root / "smoke")
    e.calib = truth_calibration(e.session, root / "calib")
    e.plate = acquire(FIX / "plans/calib_camera.yaml", root / "plate", limit=12)
    e.dcm = sorted((e.data / "dicom").glob("*.dcm"))[0]
    e.afile = e.file("I am a file, not a folder\n", "afile")
    return e


def _no_tmp_left(root: Path) -> bool:
    return not [p for p in root.rglob(".*.tmp")]


# ---------------------------------------------------------------------------------------------------- the table

def _malicious(env):
    class Boom:
        def __reduce__(self):
            return (print, ("pwned",))
    p = env.tmp("evil.pt")
    with zipfile.ZipFile(p, "w") as z:
        z.writestr("archive/data.pkl", pickle.dumps({"format": 1, "x": Boom()}))
        z.writestr("archive/version", "3\n")
    return p


def _dcm_edit(env, edit):
    import pydicom

    ds = pydicom.dcmread(env.dcm)
    edit(ds)
    p = env.tmp("x.dcm")
    ds.save_as(p)
    return p


def _ct(ds):
    ds.Modality = "CT"
    ds.SOPClassUID = "1.2.840.10008.5.1.4.1.1.2"
    del ds.DistanceSourceToDetector


W = "{weights}"
CASES = {
    # -- acquire plan / run: plans and labs
    "plan not UTF-8": ("acquire", lambda e: ["plan", str(e.file(b"name: \xff\xfe smoke\n"))], "not UTF-8"),
    "plan binary": ("acquire", lambda e: ["plan", str(e.file(b"\x00\x01\x02\x7f\x00"))], "not valid YAML"),
    "plan not a mapping": ("acquire", lambda e: ["plan", str(e.file("- a\n- b\n"))], "expected a mapping"),
    "plan missing": ("acquire", lambda e: ["plan", str(e.root / "nope.yaml")], "not found"),
    "plan unknown key": ("acquire", lambda e: ["plan", str(e.plan(speed="fast"))], "unknown key"),
    "plan stop .inf": ("acquire", lambda e: ["plan", str(e.plan(
        lambda s: s["grid"].update(rx={"start": 0, "stop": float("inf"), "step": 1})))], "finite"),
    "plan samples 1e12": ("acquire", lambda e: ["plan", str(e.plan(
        lambda s: s["grid"].update(samples=int(1e12))))], "at most 1,000,000"),
    "plan step 1e-9": ("acquire", lambda e: ["plan", str(e.plan(
        lambda s: s["grid"].update(rx={"start": -20, "stop": 20, "step": 1e-9})))], "at most 1,000,000"),
    "plan axis out of C-arm range": ("acquire", lambda e: ["plan", str(e.plan(
        lambda s: s["grid"].update(sid={"values": [5000]})))], "outside the"),
    "plan placement 5 m off the board": ("acquire", lambda e: ["plan", str(e.plan(
        placements=[{"side_up": "+z", "offset_mm": [5000, 0]}]))], "off the board"),
    "plan object 100 m below the board": ("acquire", lambda e: ["plan", str(e.plan(
        placements=[{"T_board_from_obj": {"translation_mm": [137.5, 112.5, 100000.0]}}]))], "board plane"),
    "plan object outside the field of view": ("acquire", lambda e: ["plan", str(e.plan(
        lambda s: s["grid"].update(tx={"values": [-300]}, ty={"values": [300]}, fov={"values": [156]})))],
        "field of view"),
    "plan side_up unknown": ("acquire", lambda e: ["plan", str(e.plan(placements=[{"side_up": "up"}]))],
                             "allowed"),
    "lab camera K zero": ("acquire", lambda e: ["plan", str(e.plan(lab=e.lab(
        lambda s: s["camera"].update(K=[[0, 0, 640], [0, 0, 512], [0, 0, 1]]))))], "positive fx, fy"),
    "lab camera K NaN": ("acquire", lambda e: ["plan", str(e.plan(lab=e.lab(
        lambda s: s["camera"].update(K=[[float("nan"), 0, 640], [0, 1000, 512], [0, 0, 1]]))))], "finite"),
    "lab 20 distortion coefficients": ("acquire", lambda e: ["plan", str(e.plan(lab=e.lab(
        lambda s: s["camera"].update(dist=[0.0] * 20))))], "coefficients, got 20"),
    "lab negative image size": ("acquire", lambda e: ["plan", str(e.plan(lab=e.lab(
        lambda s: s["camera"].update(image_size=[-1280, 1024]))))], "image_size"),
    "lab Euler order qqq": ("acquire", lambda e: ["plan", str(e.plan(lab=e.lab(
        lambda s: s["T_det_from_cam"].update(order="qqq"))))], "order 'qqq' unknown"),
    "plan neither path nor --list": ("acquire", lambda e: ["plan"], "give a plan"),
    "run --limit 0": ("acquire", lambda e: ["run", "--plan", "smoke.yaml", "--frames", "0", "--out",
                                            str(e.tmp())], "--frames"),
    "run --backend unknown": ("acquire", lambda e: ["run", "--plan", "smoke.yaml", "--backend", "usb",
                                                    "--out", str(e.tmp())], "backend"),
    "run bundled plan unknown": ("acquire", lambda e: ["run", "--plan", "nosuch.yaml", "--out", str(e.tmp())],
                                 "nosuch"),
    "run --out under a file": ("acquire", lambda e: ["run", "--plan", "smoke.yaml", "--out",
                                                     str(e.afile / "s")], "not a folder"),
    "run --out not empty": ("acquire", lambda e: ["run", "--plan", "smoke.yaml", "--out", str(e.session)],
                            "not empty"),
    "run --resume not a session": ("acquire", lambda e: ["run", "--resume", str(e.tmp("d").parent)],
                                   "not a session folder"),
    "run --resume garbage session.json": ("acquire", lambda e: ["run", "--resume", str(_spoiled_session(
        e, lambda d: (d / "session.json").write_bytes(b"\x00garbage{")))], "session.json"),
    # -- calibrate
    "calibrate a folder that is no session": ("calibrate", lambda e: ["camera", str(e.tmp("d").parent), "--out",
                                                                     str(e.tmp("c.yaml"))], "session"),
    "calibrate camera from a cube session": ("calibrate", lambda e: ["camera", str(e.session), "--out",
                                                                    str(e.tmp("c.yaml"))], "plate"),
    "calibrate dome without its camera file": ("calibrate", lambda e: ["dome", str(e.session), "--camera",
                                                                      str(e.root / "no.yaml"), "--out",
                                                                      str(e.tmp("d.yaml"))], "not found"),
    "calibrate xray from a cube session": ("calibrate", lambda e: ["xray", str(e.session), "--out",
                                                                  str(e.tmp("x.yaml"))], "allowed: circle_plate, dome"),
    # -- label project
    "label with an xray.yaml calibrate did not write": ("label", lambda e: [
        "project", str(e.session), "--calib", str(_calib_with(e, "xray.yaml", "views: [{rx: 0}]\n")), "--out",
        str(e.tmp("o"))], "views.0"),
    "label without calibration files": ("label", lambda e: ["project", str(e.session), "--calib",
                                                            str(e.tmp("d").parent), "--out", str(e.tmp("o"))],
                                        "camera.yaml"),
    "label a folder that is no session": ("label", lambda e: ["project", str(e.tmp("d").parent), "--calib",
                                                              str(e.calib), "--out", str(e.tmp("o"))], "session"),
    "label --board not UTF-8": ("label", lambda e: ["project", str(e.session), "--calib", str(e.calib), "--out",
                                                    str(e.tmp("o")), "--board", str(e.file(b"\xff\xfe"))],
                                "not UTF-8"),
    "label --val 1.5": ("label", lambda e: ["project", str(e.session), "--calib", str(e.calib), "--out",
                                            str(e.tmp("o")), "--val", "1.5"], "--val"),
    # -- carm-sim
    "render --frames 0": ("carm-sim", lambda e: ["render", "--frames", "0", "--out", str(e.tmp())], "--frames"),
    "render --side +q": ("carm-sim", lambda e: ["render", "--side", "+q", "--out", str(e.tmp())], "+q"),
    "render object diameter abc": ("carm-sim", lambda e: ["render", "--object", str(e.file(
        (FIX / "objects/cube.yaml").read_text().replace("threshold_diameter_mm: 30.0", "threshold_diameter_mm: abc")
        .replace("meshes/", str(FIX / "objects/meshes") + "/"), "cube.yaml")), "--out", str(e.tmp())],
        "threshold_diameter_mm"),
    "render --lab not UTF-8": ("carm-sim", lambda e: ["render", "--lab", str(e.file(b"\xc3\x28")), "--out",
                                                      str(e.tmp())], "not UTF-8"),
    "render --out under a file": ("carm-sim", lambda e: ["render", "--frames", "1", "--out", str(e.afile / "r")],
                                  "not a folder"),
    # -- train-pose
    "train --img 0": ("train-pose", lambda e: ["--data", str(e.data / "dataset.yaml"), "--img", "0"], "--img"),
    "train --img 100": ("train-pose", lambda e: ["--data", str(e.data / "dataset.yaml"), "--img", "100"],
                        "multiple of 32"),
    "train --epochs 0": ("train-pose", lambda e: ["--data", str(e.data / "dataset.yaml"), "--epochs", "0"],
                         "--epochs"),
    "train --cfg q": ("train-pose", lambda e: ["--data", str(e.data / "dataset.yaml"), "--cfg", "q"], "--cfg"),
    "train --device tpu9": ("train-pose", lambda e: ["--data", str(e.data / "dataset.yaml"), "--device", "tpu9"],
                            "allowed: cpu, cuda"),
    "train --device cuda without CUDA": ("train-pose", lambda e: ["--data", str(e.data / "dataset.yaml"),
                                                                  "--device", "cuda"], "no CUDA"),
    "train --project a file": ("train-pose", lambda e: ["--data", str(e.data / "dataset.yaml"), "--project",
                                                        str(e.afile)], "is a file"),
    "train --backgrounds missing": ("train-pose", lambda e: ["--data", str(e.data / "dataset.yaml"),
                                                             "--backgrounds", str(e.root / "nobg")], "--backgrounds"),
    "train --data missing": ("train-pose", lambda e: ["--data", str(e.root / "none/dataset.yaml")], "not found"),
    "train --hyp not UTF-8": ("train-pose", lambda e: ["--data", str(e.data / "dataset.yaml"), "--hyp",
                                                       str(e.file(b"lr0: \xff"))], "not UTF-8"),
    "train --hyp unknown key": ("train-pose", lambda e: ["--data", str(e.data / "dataset.yaml"), "--hyp",
                                                         str(e.file("learning_rate: 0.1\n"))], "allowed: lr0"),
    "train --config unknown key": ("train-pose", lambda e: ["--data", str(e.data / "dataset.yaml"), "--config",
                                                            str(e.file("hyp: {aug: {blur: 1}}\n"))],
                                   "hyp.aug.blur: unknown key; allowed: background"),
    "train --config NaN": ("train-pose", lambda e: ["--config", str(e.file(f"data: {e.data / 'dataset.yaml'}\n"
                                                                             "hyp: {lr0: .nan}\n"))], "hyp.lr0"),
    "train --config no data": ("train-pose", lambda e: ["--config", str(e.file("epochs: 3\n"))], "--data"),
    "dataset.yaml not UTF-8": ("train-pose", lambda e: ["--data", str(e.dataset(edit_files=lambda d: (
        d / "dataset.yaml").write_bytes(b"names: [\xff]\n")))], "not UTF-8"),
    "dataset.yaml unknown key": ("train-pose", lambda e: ["--data", str(e.dataset(
        lambda y: y.update(classes=3)))], "unknown key"),
    "dataset.yaml diameter abc": ("train-pose", lambda e: ["--data", str(e.dataset(
        lambda y: y.update(diameter_mm=["abc"])))], "diameter_mm"),
    "dataset.yaml fiducials a mirror": ("train-pose", lambda e: ["--data", str(e.dataset(
        lambda y: y["fiducials"][0]["body_symmetries"].__setitem__(1, [1, 0, 0, 0, 1, 0, 0, 0, -1])))],
        "body_symmetries[1] is not a rotation"),
    "split file empty": ("train-pose", lambda e: ["--data", str(e.dataset(edit_files=lambda d: (
        d / "val.txt").write_text("")))], "lists no image"),
    "split lists an image twice": ("train-pose", lambda e: ["--data", str(e.dataset(edit_files=lambda d: (
        d / "train.txt").write_text((d / "train.txt").read_text() * 2)))], "again"),
    "val equal to train": ("train-pose", lambda e: ["--data", str(e.dataset(lambda y: y.update(val=y["train"])))],
                           "disjoint"),
    "label negative range": ("train-pose", lambda e: ["--data", str(e.label_edit(19, -0.2))], "ranges"),
    "label negative sensor size": ("train-pose", lambda e: ["--data", str(e.label_edit(23, -30.0))], "sensor"),
    "label u0 99999": ("train-pose", lambda e: ["--data", str(e.label_edit(25, 99999.0))], "principal point"),
    "label NaN": ("train-pose", lambda e: ["--data", str(e.label_edit(30, float("nan")))], "NaN"),
    "truncated PNG": ("train-pose", lambda e: ["--data", str(e.dataset(edit_files=lambda d: _truncate(
        sorted((d / "images").glob("*.png"))[0])))], "truncated PNG"),
    # -- eval-pose
    "eval junk checkpoint": ("eval-pose", lambda e: ["--weights", str(e.file(b"junk", "j.pt")), "--data",
                                                     str(e.data)], "not a loadable checkpoint"),
    "eval malicious checkpoint": ("eval-pose", lambda e: ["--weights", str(_malicious(e)), "--data", str(e.data)],
                                  "never unpickled"),
    "eval checkpoint missing keys": ("eval-pose", lambda e: ["--weights", str(e.ckpt(lambda c: c.pop("model"))),
                                                             "--data", str(e.data)], "lacks model"),
    "eval checkpoint wrong shapes": ("eval-pose", lambda e: ["--weights", str(e.ckpt(
        lambda c: c["model"].update({k: v[:1] for k, v in list(c["model"].items())[:3]}))), "--data", str(e.data)],
        "of another shape"),
    "eval --split dev": ("eval-pose", lambda e: ["--weights", str(e.weights), "--data", str(e.data), "--split",
                                                 "dev"], "allowed: train, val, test"),
    "eval --device tpu9": ("eval-pose", lambda e: ["--weights", str(e.weights), "--data", str(e.data), "--device",
                                                   "tpu9"], "allowed: cpu, cuda"),
    "eval --fiducials guess": ("eval-pose", lambda e: ["--weights", str(e.weights), "--data", str(e.data),
                                                       "--fiducials", "guess"], "allowed: refine, choose, off"),
    "eval --register maybe": ("eval-pose", lambda e: ["--weights", str(e.weights), "--data", str(e.data),
                                                      "--register", "maybe"], "allowed: on, off"),
    "eval --views 3": ("eval-pose", lambda e: ["--weights", str(e.weights), "--data", str(e.data), "--views", "3"],
                       "allowed: 1 or an even count"),
    "eval --conf 2": ("eval-pose", lambda e: ["--weights", str(e.weights), "--data", str(e.data), "--conf", "2"],
                      "--conf"),
    "eval --engine warp": ("eval-pose", lambda e: ["--weights", str(e.weights), "--data", str(e.data), "--engine",
                                                   "warp"], "allowed: auto, torch, fast, bf16, onnxruntime"),
    "eval onnxruntime without --onnx": ("eval-pose", lambda e: ["--weights", str(e.weights), "--data", str(e.data),
                                                                "--engine", "onnxruntime"], "needs an ONNX model"),
    # -- predict-pose
    "predict --onnx garbage": ("predict-pose", lambda e: [str(e.dcm), "--weights", str(e.weights), "--engine",
                                                          "onnxruntime", "--onnx", str(e.file(b"\x08garbage",
                                                                                              "m.onnx"))],
                               "not a loadable ONNX model"),
    "predict --device cuda without CUDA": ("predict-pose", lambda e: [str(e.dcm), "--weights", str(e.weights),
                                                                      "--device", "cuda"], "no CUDA"),
    "predict --engine bogus": ("predict-pose", lambda e: [str(e.dcm), "--weights", str(e.weights), "--engine",
                                                          "tensorrt"], "allowed: auto, torch"),
    "predict --fiducials guess": ("predict-pose", lambda e: [str(e.dcm), "--weights", str(e.weights),
                                                             "--fiducials", "guess"], "allowed: refine, choose, off"),
    "predict --register maybe": ("predict-pose", lambda e: [str(e.dcm), "--weights", str(e.weights),
                                                            "--register", "maybe"], "allowed: on, off"),
    "predict --views 0": ("predict-pose", lambda e: [str(e.dcm), "--weights", str(e.weights), "--views", "0"],
                          "allowed: 1 or an even count"),
    "predict --conf nan": ("predict-pose", lambda e: [str(e.dcm), "--weights", str(e.weights), "--conf", "nan"],
                           "--conf"),
    "predict --pixel-spacing abc": ("predict-pose", lambda e: [str(e.dcm), "--weights", str(e.weights),
                                                               "--pixel-spacing", "abc"], "--pixel-spacing"),
    "predict --sid nan": ("predict-pose", lambda e: [str(e.dcm), "--weights", str(e.weights), "--sid", "nan"],
                          "--sid"),
    "predict K file NaN": ("predict-pose", lambda e: [str(sorted((e.data / "images").glob("*.png"))[0]),
                                                      "--weights", str(e.weights), "--k", str(e.file(
                                                          "K: [[.nan, 0, 48], [0, 1000, 40], [0, 0, 1]]\n"))],
                           "finite 3x3"),
    "predict K file 20 values": ("predict-pose", lambda e: [str(sorted((e.data / "images").glob("*.png"))[0]),
                                                            "--weights", str(e.weights), "--k",
                                                            str(e.file(json.dumps({"K": list(range(20))})))],
                                 "3x3"),
    "predict zero-byte DICOM": ("predict-pose", lambda e: [str(e.file(b"", "z.dcm")), "--weights", str(e.weights)],
                                "empty (0 bytes)"),
    "predict text file named .dcm": ("predict-pose", lambda e: [str(e.file("hello\n" * 50, "t.dcm")), "--weights",
                                                                str(e.weights)], "not a DICOM file"),
    "predict CT slice": ("predict-pose", lambda e: [str(_dcm_edit(e, _ct)), "--weights", str(e.weights)],
                         "CT slice"),
    "predict SID 1e308": ("predict-pose", lambda e: [str(_dcm_edit(e, lambda d: setattr(
        d, "DistanceSourceToDetector", "1e308"))), "--weights", str(e.weights)], "allowed: 300 to 2500"),
    "predict spacing 1e-30": ("predict-pose", lambda e: [str(_dcm_edit(e, lambda d: setattr(
        d, "ImagerPixelSpacing", ["1e-30", "1e-30"]))), "--weights", str(e.weights)], "allowed: 0.01 to 5"),
    "predict source missing": ("predict-pose", lambda e: [str(e.root / "nothing"), "--weights", str(e.weights)],
                               "not found"),
    "predict weights missing": ("predict-pose", lambda e: [str(e.dcm), "--weights", str(e.root / "no.pt")],
                                "not found"),
    "predict --export onnx-int8 without frames": ("predict-pose", lambda e: [
        "--weights", str(e.weights), "--export", "onnx-int8", "--out", str(e.tmp("q8"))], "calibrates on frames"),
    "predict --export tflite": ("predict-pose", lambda e: ["--weights", str(e.weights), "--export", "tflite"],
                                "allowed: onnx"),
    "an input a megabyte long is not echoed": ("predict-pose", lambda e: [str(e.dcm), "--weights", str(e.weights),
                                                                          "--engine", "x" * 1_000_000],
                                               "allowed: auto, torch"),
}


def _truncate(p: Path) -> None:
    data = p.read_bytes()
    p.write_bytes(data[: len(data) // 2])


def _calib_with(env, name: str, text: str) -> Path:
    """A copy of the valid calibration folder with ``name`` written into it."""
    d = env.tmp("calib")
    shutil.copytree(env.calib, d)
    (d / name).write_text(text)
    return d


def _spoiled_session(env, spoil) -> Path:
    d = env.tmp("s")
    shutil.copytree(env.session, d)
    spoil(d)
    return d


def _invoke(app, argv, capsys):
    cli_errors._pending = False
    with pytest.raises(SystemExit) as exc:
        run_app(app, argv)
    out = capsys.readouterr()
    return exc.value.code, out.out, out.err


@pytest.mark.parametrize("case", sorted(CASES))
def test_bad_input_is_one_line_and_exit_2(env, case, capsys):
    cli, build, words = CASES[case]
    argv = build(env)
    code, out, err = _invoke(_apps()[cli], argv, capsys)
    lines = [ln for ln in err.splitlines() if ln.strip()]
    errors = [ln for ln in lines if ln.startswith("error:")]
    assert code == 2, (case, code, err[-2000:])
    assert len(errors) == 1 and lines[-1] == errors[0], (case, err[-2000:])
    assert "Traceback" not in err and "╭" not in err
    assert words in errors[0], (case, errors[0])
    assert len(errors[0]) <= cli_errors.MAX_CHARS + 10
    assert "weights_only=False" not in err
    assert _no_tmp_left(env.root)


def test_the_table_has_sixty_classes():
    assert len(CASES) >= 60


# ---------------------------------------------------------------------------------------- a full disk in every CLI

def _disk_full(monkeypatch):
    def fsync(fd):
        raise OSError(errno.ENOSPC, "No space left on device")
    monkeypatch.setattr("xray6d.atomic.os.fsync", fsync)


FULL = {
    "acquire": lambda e: ["run", "--plan", "smoke.yaml", "--frames", "1", "--out", str(e.tmp("s"))],
    "carm-sim": lambda e: ["render", "--frames", "1", "--out", str(e.tmp("r"))],
    "calibrate": lambda e: ["camera", str(e.plate), "--out", str(e.tmp("c") / "camera.yaml")],
    "label": lambda e: ["project", str(e.session), "--calib", str(e.calib), "--out", str(e.tmp("o")), "--jobs",
                        "1"],
    "train-pose": lambda e: ["--data", str(e.data / "dataset.yaml"), "--img", "64", "--epochs", "1", "--workers",
                             "0", "--project", str(e.tmp("runs"))],
    "predict-pose": lambda e: [str(e.dcm), "--weights", str(e.weights), "--out", str(e.tmp("p"))],
}


@pytest.mark.parametrize("cli", sorted(FULL))
def test_a_full_disk_is_one_line_and_leaves_no_temporary(env, cli, capsys, monkeypatch):
    argv = FULL[cli](env)
    _disk_full(monkeypatch)
    code, out, err = _invoke(_apps()[cli], argv, capsys)
    errors = [ln for ln in err.splitlines() if ln.startswith(("error:", "device error:"))]
    assert code in (1, 2), (cli, code, err[-2000:])
    assert len(errors) == 1 and "No space left on device" in errors[0], (cli, err[-2000:])
    assert str(env.root) in errors[0] and ".tmp" not in errors[0]  # names the file being written
    assert "Traceback" not in err
    assert _no_tmp_left(env.root)


@pytest.mark.parametrize("cli", ["acquire", "carm-sim", "predict-pose", "train-pose"])
def test_a_read_only_out_is_one_line_naming_the_file(env, cli, capsys, monkeypatch):
    import os

    argv = FULL[cli](env)
    real_open = os.open

    def read_only(path, flags, mode=0o777, *a, **kw):
        if flags & os.O_CREAT:
            raise OSError(errno.EROFS, "Read-only file system", str(path))
        return real_open(path, flags, mode, *a, **kw)

    monkeypatch.setattr("xray6d.atomic.os.open", read_only)
    code, out, err = _invoke(_apps()[cli], argv, capsys)
    errors = [ln for ln in err.splitlines() if ln.startswith("error:")]
    assert code == 2 and len(errors) == 1, (cli, err[-2000:])
    assert "Read-only file system" in errors[0] and "choose another --out" in errors[0]
    assert ".tmp" not in errors[0]  # the file the user asked for, not the temporary


def test_a_failed_predict_pose_leaves_no_empty_run_folder(env, capsys):
    out = env.tmp("predictions")
    image = str(sorted((env.data / "images").glob("*.png"))[0])
    k = env.file("K: [[.nan, 0, 48], [0, 1000, 40], [0, 0, 1]]\n")
    code, _, err = _invoke(_apps()["predict-pose"], [image, "--weights", str(env.weights), "--k", str(k), "--out",
                                                     str(out)], capsys)
    assert code == 2 and "finite 3x3" in err
    assert not out.exists()
