"""``carm-sim serve`` as a separate process: the real wire path CI exercises (DESIGN §6)."""

import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from xray6d.calibration.xray import xray_from_dicom
from xray6d.hardware.images import StorageSCP
from xray6d.hardware.rig import Rig
from xray6d.hardware.scpi import ScpiCamera, ScpiCarm, ScpiLink, ScpiTable
from xray6d.hardware.state import RigState
from tests.conftest import FIXTURES, ROOT

CARM_SIM = [sys.executable, "-m", "xray6d.hardware.sim.cli"]


def _start(args, cwd=ROOT):
    proc = subprocess.Popen(CARM_SIM + ["serve", "--port", "0", *args], cwd=cwd, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    line = proc.stdout.readline()
    if not line.startswith("listening on "):
        proc.kill()
        raise AssertionError(f"serve did not start: {line!r} {proc.stderr.read()}")
    return proc, line.split()[-1]


@pytest.fixture()
def scp():
    s = StorageSCP(port=0)
    yield s
    s.close()


def test_serve_drives_exposes_and_stores_over_the_wire(lab, scp, tmp_path):
    faults = tmp_path / "faults.yaml"
    faults.write_text("seed: 4\nstall_s: 0.3\nrates: {garbled: 0.05, error: 0.05, disconnect: 0.05, "
                      "cstore_duplicate: 0.3}\n")
    proc, url = _start(["--dicom-dest", f"{scp.address[0]}:{scp.address[1]}", "--time-scale", "0.002",
                        "--faults", str(faults), "--seed", "2"])
    try:
        links = [ScpiLink(url, timeout_s=t) for t in (0.5, 0.5, 2.0)]
        rig = Rig(ScpiCarm(links[0], lab.carm), ScpiTable(links[1], lab.carm), scp, ScpiCamera(links[2]),
                  settle_s=0)
        cube = FIXTURES / "objects" / "cube.yaml"
        assert links[0].call("SIM:PLACE", str(cube), 137.5, 112.5, -15.0, 180.0, 0.0, 0.0).ok
        for st in [RigState(rx=15, ry=-10, rz=5, sid=1050, fov=300, tx=5, ty=-5, tz=700),
                   RigState(rx=-20, ry=30, rz=-60, sid=1220, fov=170, tx=-30, ty=20, tz=740)]:
            rig.move_to(st)
            cap = rig.capture()
            truth = __import__("json").loads(links[0].call("SIM:TRUTH?", cap.uid, block=True))
            ds = cap.dataset
            assert ds.SOPInstanceUID == cap.uid == truth["sop_instance_uid"]
            K = xray_from_dicom(ds).K
            np.testing.assert_array_equal(K, truth["K_xray"])
            np.testing.assert_allclose(K, lab.carm.xray_projection(st.sid, st.fov).K, rtol=1e-9)
            assert float(ds.DistanceSourceToDetector) == st.sid
            assert float(ds.PositionerPrimaryAngle) == pytest.approx(st.ry, abs=0.3)
            assert truth["state_commanded"] == st.to_dict()
            assert cap.optical.shape == (1024, 1280)
        assert scp.received == 2
        for ln in links:
            ln.close()
    finally:
        proc.send_signal(signal.SIGTERM)
        out, err = proc.communicate(timeout=20)
    assert proc.returncode == 0, err
    assert "2 exposures" in err and "sent by C-STORE" in err


def test_sigterm_stops_a_moving_server_cleanly():
    proc, url = _start(["--time-scale", "1"])
    link = ScpiLink(url)
    assert link.call("CARM:MOVE", 80.0, 0.0, 0.0, 1000.0, 300.0).ok
    assert link.query_numbers("CARM:MOV?", 1) == (1.0,)
    t0 = time.monotonic()
    proc.send_signal(signal.SIGTERM)
    proc.communicate(timeout=20)
    assert proc.returncode == 0 and time.monotonic() - t0 < 5
    link.close()


@pytest.mark.parametrize("args, message", [
    (["--dicom-dest", "nowhere"], "--dicom-dest: 'nowhere' is not HOST:PORT"),
    (["--faults", "missing.yaml"], "missing.yaml: <file>: file not found"),
])
def test_bad_options_exit_2_with_one_line(args, message, tmp_path):
    r = subprocess.run(CARM_SIM + ["serve", "--port", "0", *args], cwd=ROOT, capture_output=True, text=True,
                       timeout=60)
    assert r.returncode == 2 and message in r.stderr and r.stdout == ""


def test_a_fault_rate_out_of_range_names_the_field(tmp_path):
    bad = tmp_path / "f.yaml"
    bad.write_text("rates: {timeout: 1.5}\n")
    r = subprocess.run(CARM_SIM + ["serve", "--port", "0", "--faults", str(bad)], cwd=ROOT, capture_output=True,
                       text=True, timeout=60)
    assert r.returncode == 2 and "rates.timeout" in r.stderr and "1.5" in r.stderr
