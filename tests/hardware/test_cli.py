import json
import shutil
import subprocess
import sys

import numpy as np
import pydicom

from xray6d.calibration.xray import xray_from_dicom
from tests.conftest import FIXTURES, ROOT


def carm_sim(*args, cwd=ROOT):
    exe = shutil.which("carm-sim") or shutil.which("carm-sim", path=str(ROOT / ".venv" / "bin"))
    cmd = [exe] if exe else [sys.executable, "-m", "xray6d.hardware.sim.cli"]
    return subprocess.run(cmd + list(args), capture_output=True, text=True, cwd=cwd)


def test_render_writes_frames_and_truth(tmp_path):
    out = tmp_path / "run"
    r = carm_sim("render", "--frames", "2", "--seed", "3", "--out", str(out), "--object",
                 str(FIXTURES / "objects" / "cube.yaml"), "--lab", str(FIXTURES / "lab" / "default.yaml"))
    assert r.returncode == 0, r.stderr
    assert sorted(p.name for p in (out / "xray").iterdir()) == ["000000.dcm", "000001.dcm"]
    rig = json.loads((out / "truth" / "rig.json").read_text())
    assert np.array(rig["camera"]["K"]).shape == (3, 3) and np.array(rig["T_det_from_cam"]).shape == (4, 4)
    truth = json.loads((out / "truth" / "000001.json").read_text())
    ds = pydicom.dcmread(out / "xray" / "000001.dcm")
    assert np.array_equal(xray_from_dicom(ds).K, np.array(truth["K_xray"]))
    assert float(ds.DistanceSourceToDetector) == truth["state_true"]["sid"]
    assert (out / "optical" / "000000.png").stat().st_size > 10_000


def test_bad_input_exits_2_and_writes_nothing(tmp_path):
    out = tmp_path / "run"
    r = carm_sim("render", "--out", str(out), "--object", str(tmp_path / "missing.yaml"))
    assert r.returncode == 2
    assert "missing.yaml" in r.stderr and "file not found" in r.stderr
    assert not out.exists()
    r = carm_sim("render", "--out", str(out), "--side", "top")
    assert r.returncode == 2 and "--side" in r.stderr and not out.exists()
    out.mkdir()
    (out / "keep.txt").write_text("x")
    r = carm_sim("render", "--out", str(out))
    assert r.returncode == 2 and "not empty" in r.stderr
    assert [p.name for p in out.iterdir()] == ["keep.txt"]
