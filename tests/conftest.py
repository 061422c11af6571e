import json
import os
from pathlib import Path

import pytest
import yaml

# Under pytest-xdist (make test runs one worker per core) each worker computes on one thread: two workers with
# torch's and OpenCV's default of one thread per core would put four busy threads on two cores. Set before torch
# is imported, so that the processes the tests start inherit it too.
if os.environ.get("PYTEST_XDIST_WORKER"):
    for var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
        os.environ.setdefault(var, "1")
    import cv2

    cv2.setNumThreads(1)  # OpenCV's own pool does not read OMP_NUM_THREADS

ROOT = Path(__file__).resolve().parents[1]
FIXTURES = ROOT / "fixtures"


@pytest.fixture(scope="session")
def lab():
    from xray6d.hardware.sim.lab import SimulatedLab

    return SimulatedLab.from_file(FIXTURES / "lab" / "default.yaml")


@pytest.fixture(scope="session")
def cube():
    from xray6d.calibration.instrument import load_instrument

    return load_instrument(FIXTURES / "objects" / "cube.yaml")


@pytest.fixture(scope="session")
def screw():
    from xray6d.calibration.instrument import load_instrument

    return load_instrument(FIXTURES / "objects" / "screw.yaml")


@pytest.fixture(scope="session")
def sessions(tmp_path_factory):
    """The calibration plans acquired at default noise and with every knob at zero: (root, {(noise, plan): session}).
    Shared by the calibration and the labeling tests."""
    from tests.calibration.calib_sessions import acquire, noiseless_plan

    root = tmp_path_factory.mktemp("calib")
    out = {}
    for noise in ("default", "zero"):
        # The dome's quick plan (18 views; the bundled calib_dome.yaml takes 50, 2.8 times as long): the tests judge
        # the chain against truth at the quick plan's precision.
        for name, plan_name in (("calib_camera", "calib_camera"), ("calib_dome", "calib_dome_quick")):
            plan = (FIXTURES / "plans" / f"{plan_name}.yaml" if noise == "default"
                    else noiseless_plan(plan_name, root / "nl"))
            out[noise, name] = acquire(plan, root / f"{noise}-{name}")
    out["default", "calib_board"] = acquire(FIXTURES / "plans" / "calib_board.yaml", root / "default-calib_board")
    return root, out


@pytest.fixture(scope="session")
def calibrated(sessions):
    """`calibrate camera` and `calibrate dome` on :func:`sessions`: {noise: (camera.yaml, dome.yaml, truth/rig.json)}
    as dicts; the files are in ``root/<noise>-cal/``."""
    from typer.testing import CliRunner

    from xray6d.calibration.cli import app

    def _invoke(*args):
        return CliRunner().invoke(app, [str(a) for a in args])

    root, s = sessions
    res = {}
    for noise in ("default", "zero"):
        cam = root / f"{noise}-cal" / "camera.yaml"
        r = _invoke("camera", s[noise, "calib_camera"], "--out", cam)
        assert r.exit_code == 0, r.output
        dome = root / f"{noise}-cal" / "dome.yaml"
        r = _invoke("dome", s[noise, "calib_dome"], "--camera", cam, "--out", dome)
        assert r.exit_code == 0, r.output
        if noise == "default":  # the print's scale, which the labeling tests take from here
            r = _invoke("board", s[noise, "calib_board"], "--camera", cam, "--out", root / f"{noise}-cal" / "board.yaml")
            assert r.exit_code == 0, r.output
        res[noise] = (yaml.safe_load(cam.read_text()), yaml.safe_load(dome.read_text()),
                      json.loads((s[noise, "calib_dome"] / "truth" / "rig.json").read_text()))
    return res
