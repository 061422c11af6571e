"""``acquire run``: sessions equal their plan exactly, through kills, Ctrl-C, limits, faults and the real wire."""

import json
import shutil
import signal
import socket
import subprocess
import sys
import time

import cv2
import numpy as np
import pydicom
import pytest

from xray6d.acquire.backends import Backend, WireSimScene
from xray6d.acquire.plan import load_plan
from xray6d.acquire.run import RunAborted, run_plan
from xray6d.acquire.session import SessionReader, SessionWriter
from xray6d.calibration.xray import xray_from_dicom
from xray6d.hardware.images import StorageSCP
from xray6d.hardware.rig import Rig
from xray6d.hardware.scpi import ScpiCamera, ScpiCarm, ScpiLink, ScpiTable
from xray6d.hardware.sim.cstore import CStoreSender
from xray6d.hardware.sim.device import SimRig
from xray6d.hardware.sim.faults import FaultInjector, FaultSpec
from xray6d.hardware.sim.lab import SimulatedLab
from xray6d.hardware.sim.server import ProtocolServer
from tests.conftest import FIXTURES, ROOT

SMOKE = FIXTURES / "plans" / "smoke.yaml"
ACQUIRE = [sys.executable, "-m", "xray6d.acquire.cli", "run"]


@pytest.fixture(scope="module")
def smoke():
    return load_plan(SMOKE)


def check_session(folder, plan):
    """The session holds exactly the plan's frames, once each, with complete, readable files."""
    s = SessionReader.open(folder)
    ids = [r["frame"] for r in s.frames]
    assert sorted(ids) == sorted(f.id for f in plan.frames), "journal differs from the plan"
    assert len(ids) == len(set(ids)), "a frame is journaled twice"
    by_id = {f.id: f for f in plan.frames}
    for r in s.frames:
        assert r["status"] == "ok", r
        assert r["commanded"] == by_id[r["frame"]].state.to_dict()
        ds = pydicom.dcmread(s.path(r, "xray"))
        assert ds.SOPInstanceUID == r["sop_instance_uid"] and ds.pixel_array.shape == (742, 960)
        img = cv2.imread(str(s.path(r, "optical")), cv2.IMREAD_UNCHANGED)
        assert img is not None and img.shape == (1024, 1280)
        truth = json.loads(s.path(r, "truth").read_text())
        np.testing.assert_array_equal(xray_from_dicom(ds).K, truth["K_xray"])
        assert truth["state_commanded"] == r["commanded"] and truth["sop_instance_uid"] == r["sop_instance_uid"]
    assert not (folder / "session.lock").exists(), "a session no run is writing keeps its lock file"
    for sub in ("xray", "optical", "truth"):
        names = {p.stem for p in (folder / sub).iterdir()}
        assert names - {"rig"} == set(ids), f"{sub}/ holds other files than the journal's"
    return s


def test_smoke_run_in_process(smoke, tmp_path):
    r = subprocess.run(ACQUIRE + ["--plan", str(SMOKE), "--out", str(tmp_path / "s")], cwd=ROOT,
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    s = check_session(tmp_path / "s", smoke)
    assert "8 frames ok" in r.stdout and "frames/s" in r.stderr
    assert s.meta["runs"][0]["devices"]["carm"].startswith("XRAY6D,CARM-SIM")
    assert json.loads((tmp_path / "s" / "truth" / "rig.json").read_text())["camera"]["image_size"] == [1280, 1024]
    # The instrument is in the beam where the truth says: its centre projects onto dark (attenuating) pixels.
    rec = s.frames[0]
    truth = json.loads(s.path(rec, "truth").read_text())
    T, K = np.array(truth["T_src_from_obj"][0]), np.array(truth["K_xray"])
    u, v, w = K @ T[:3, 3]
    img = pydicom.dcmread(s.path(rec, "xray")).pixel_array
    assert img[int(v / w), int(u / w)] < np.median(img) - 200


def test_sigkill_at_random_points_then_resume_gives_exactly_the_plan(smoke, tmp_path):
    rng = np.random.default_rng(7)
    straight = tmp_path / "straight"
    subprocess.run(ACQUIRE + ["--plan", str(SMOKE), "--out", str(straight)], cwd=ROOT, check=True,
                   capture_output=True, timeout=300)
    folder = tmp_path / "killed"
    journal = folder / "frames.jsonl"

    def lines() -> int:
        return journal.read_bytes().count(b"\n") if journal.exists() else 0

    kills = 0
    for trial in range(5):
        args = ["--resume", str(folder)] if (folder / "session.json").exists() else ["--plan", str(SMOKE), "--out",
                                                                                       str(folder)]
        target = lines() + int(rng.integers(0, 2))
        proc = subprocess.Popen(ACQUIRE + args, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        deadline = time.monotonic() + 120
        # Kill at a random moment around a frame boundary: while files are being written or the journal appended.
        while proc.poll() is None and lines() < target and time.monotonic() < deadline:
            time.sleep(0.005)
        time.sleep(rng.uniform(0.0, 0.1))
        if proc.poll() is None:
            proc.kill()
            kills += 1
        proc.wait(30)
    assert kills >= 3 and 0 < lines() < len(smoke.frames), "the kills did not land inside the run"
    r = subprocess.run(ACQUIRE + ["--resume", str(folder)], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    s = check_session(folder, smoke)
    assert not list(folder.rglob(".*.tmp"))
    # Frames render from a per-frame seed: a killed-and-resumed session has the straight run's pixels.
    ref = SessionReader.open(straight)
    for rec in s.frames:
        a = pydicom.dcmread(s.path(rec, "xray")).pixel_array
        b = pydicom.dcmread(ref.path(next(x for x in ref.frames if x["frame"] == rec["frame"]), "xray")).pixel_array
        np.testing.assert_array_equal(a, b)


def test_ctrl_c_stops_after_the_current_frame_and_limit_stops_early(smoke, tmp_path):
    folder = tmp_path / "s"
    r = subprocess.run(ACQUIRE + ["--plan", str(SMOKE), "--out", str(folder), "--frames", "3"], cwd=ROOT,
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0 and "stopped (limit)" in r.stdout
    assert len(SessionReader.open(folder).frames) == 3
    proc = subprocess.Popen(ACQUIRE + ["--resume", str(folder), "--time-scale", "0.05"], cwd=ROOT,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    journal = folder / "frames.jsonl"
    deadline = time.monotonic() + 120
    while journal.read_bytes().count(b"\n") < 4 and time.monotonic() < deadline:  # the resumed run is under way
        time.sleep(0.01)
    proc.send_signal(signal.SIGINT)
    out, err = proc.communicate(timeout=60)
    assert proc.returncode == 130, err
    assert "stopping after this frame" in err
    n = len(SessionReader.open(folder).frames)
    assert 4 <= n < 8
    r = subprocess.run(ACQUIRE + ["--resume", str(folder)], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    check_session(folder, smoke)


@pytest.mark.parametrize("args, words", [
    (["--out", "{out}"], "--out: "),
    (["--resume", "{other}", "--plan", str(FIXTURES / "plans" / "cube_sides.yaml")], "differs from the plan"),
    (["--backend", "vacuum", "--out", "{new}"], "--backend: 'vacuum' is not one of sim, scpi"),
    (["--backend", "scpi", "--out", "{new}"], "--carm: the scpi backend needs"),
])
def test_bad_run_arguments_exit_2_and_write_nothing(tmp_path, args, words):
    out = tmp_path / "full"
    out.mkdir()
    (out / "x").write_text("")
    other = tmp_path / "other"
    subprocess.run(ACQUIRE + ["--plan", str(SMOKE), "--out", str(other), "--frames", "1"], cwd=ROOT, check=True,
                   capture_output=True, timeout=300)
    before = sorted(p.name for p in tmp_path.rglob("*"))
    args = [a.format(out=out, other=other, new=tmp_path / "new") for a in args]
    if "--resume" not in args:
        args = ["--plan", str(SMOKE), *args]
    r = subprocess.run(ACQUIRE + args, cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and words in r.stderr, r.stderr
    assert sorted(p.name for p in tmp_path.rglob("*")) == before


def _served(lab, spec):
    sim = SimRig(lab, seed=5, time_scale=0.001)
    scp = StorageSCP(port=0)
    server = ProtocolServer(sim, FaultInjector(spec), CStoreSender(*scp.address))
    host, port = server.serve_tcp()
    url = f"socket://{host}:{port}"
    links = [ScpiLink(url, timeout_s=t, backoff_s=0.005) for t in (0.3, 0.3, 2.0, 2.0)]
    rig = Rig(ScpiCarm(links[0], lab.carm), ScpiTable(links[1], lab.carm), scp, ScpiCamera(links[2]), settle_s=0,
              image_timeout_s=0.8)
    return server, sim, Backend(rig, WireSimScene(links[3]))


def test_failed_captures_are_retried_or_journaled_never_dropped(smoke, tmp_path):
    lab = SimulatedLab.from_file(smoke.lab_path)
    server, sim, be = _served(lab, FaultSpec(seed=3, rates={"cstore_lost": 0.6}))
    session = SessionWriter.create(tmp_path / "s", smoke.resolved(), smoke.digest, len(smoke.frames))
    try:
        summary = run_plan(smoke, session, be, retries=1, max_consecutive_failures=99)
    finally:
        session.close()
        be.close()
        server.shutdown()
    recs = SessionReader.open(tmp_path / "s").frames
    assert sorted(r["frame"] for r in recs) == sorted(f.id for f in smoke.frames)
    failed = [r for r in recs if r["status"] == "failed"]
    assert failed and summary.failed == len(failed) and all("ImageNotReceived" in r["error"] for r in failed)
    assert any(r["status"] == "ok" and r["attempts"] == 2 for r in recs)
    assert sum(r["attempts"] for r in recs) == len(sim.exposures)  # every exposure fired is accounted for


def test_a_dead_device_aborts_the_run_and_leaves_it_resumable(smoke, tmp_path):
    lab = SimulatedLab.from_file(smoke.lab_path)
    server, sim, be = _served(lab, FaultSpec(rates={"cstore_lost": 1.0}))
    session = SessionWriter.create(tmp_path / "s", smoke.resolved(), smoke.digest, len(smoke.frames))
    try:
        with pytest.raises(RunAborted, match="--resume"):
            run_plan(smoke, session, be, retries=0, max_consecutive_failures=3)
    finally:
        session.close()
        be.close()
        server.shutdown()
    assert len(SessionReader.open(tmp_path / "s").frames) == 3


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_smoke_over_scpi_against_carm_sim_serve_with_faults(smoke, tmp_path):
    faults = tmp_path / "faults.yaml"
    faults.write_text("seed: 9\nstall_s: 0.5\nrates: {timeout: 0.02, garbled: 0.03, error: 0.03, disconnect: 0.02, "
                      "stall: 0.01, cstore_duplicate: 0.2}\n")
    scp_port = _free_port()
    serve = subprocess.Popen([sys.executable, "-m", "xray6d.hardware.sim.cli", "serve",
                              "--port", "0", "--time-scale", "0.002",
                              "--dicom-dest", f"127.0.0.1:{scp_port}", "--faults", str(faults)], cwd=ROOT,
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        url = serve.stdout.readline().split()[-1]
        r = subprocess.run(ACQUIRE + ["--plan", str(SMOKE), "--out", str(tmp_path / "s"), "--backend", "scpi",
                                      "--carm", url, "--scp-port", str(scp_port)],
                           cwd=ROOT, capture_output=True, text=True, timeout=300)
        assert r.returncode == 0, r.stderr
    finally:
        serve.send_signal(signal.SIGTERM)
        _, err = serve.communicate(timeout=30)
    s = check_session(tmp_path / "s", smoke)
    assert s.meta["runs"][0]["backend"] == "scpi"
    assert "faults injected" in err
    # What arrived by C-STORE and was written by the session is still a valid XA file.
    if shutil.which("dciodvfy") is None:
        pytest.fail("dciodvfy (Debian package dicom3tools) is required; .ci/run installs it")
    out = subprocess.run(["dciodvfy", str(s.path(s.frames[0], "xray"))], capture_output=True, text=True)
    text = out.stdout + out.stderr
    assert "XAImage" in text and [ln for ln in text.splitlines() if "Error" in ln] == []
    # label project works from the session folder alone, whichever backend wrote it
    from xray6d.labeling.project import label_session
    from tests.calibration.calib_sessions import truth_calibration

    res = label_session(tmp_path / "s", truth_calibration(tmp_path / "s", tmp_path / "calib"), tmp_path / "ds",
                        jobs=1)
    rep = json.loads((res.out / "report.json").read_text())
    assert rep["counts"]["labeled"] == 8 and rep["truth_error"]["add_mm_max"] < 0.2, rep["truth_error"]


def test_dome_plan_with_its_cbct_over_scpi(tmp_path):
    """The dome plan on the wire: the CBCT sweep's slices arrive by C-STORE, the session holds the series, and the
    CT reads back with the truth's tie to the C-arm."""
    import yaml

    from xray6d.calibration.ct import read_ct_series

    plan = yaml.safe_load((FIXTURES / "plans" / "calib_dome.yaml").read_text())
    for key in ("lab", "object"):
        plan[key] = str((FIXTURES / "plans" / plan[key]).resolve())
    plan["grid"]["rx"] = {"values": [0]}
    plan["grid"]["ry"] = {"values": [-20, 20]}
    plan["grid"]["rz"] = {"values": [10]}
    (tmp_path / "dome.yaml").write_text(yaml.safe_dump(plan))
    scp_port = _free_port()
    faults = tmp_path / "faults.yaml"
    faults.write_text("seed: 3\nrates: {cstore_duplicate: 0.1}\n")
    serve = subprocess.Popen([sys.executable, "-m", "xray6d.hardware.sim.cli", "serve",
                              "--port", "0", "--time-scale", "0.002",
                              "--dicom-dest", f"127.0.0.1:{scp_port}", "--faults", str(faults)], cwd=ROOT,
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        url = serve.stdout.readline().split()[-1]
        r = subprocess.run(ACQUIRE + ["--plan", str(tmp_path / "dome.yaml"), "--out", str(tmp_path / "s"),
                                      "--backend", "scpi", "--carm", url, "--scp-port", str(scp_port)],
                           cwd=ROOT, capture_output=True, text=True, timeout=300)
        assert r.returncode == 0, r.stderr
    finally:
        serve.send_signal(signal.SIGTERM)
        serve.communicate(timeout=30)
    s = SessionReader.open(tmp_path / "s")
    assert len(s.frames) == 2 and all(f["status"] == "ok" for f in s.frames)
    vol = read_ct_series(s.ct_folder)
    truth = json.loads((tmp_path / "s" / "truth" / "cbct.json").read_text())
    assert vol.hu.shape == (256, 256, 256) and truth["series_uid"] == s.ct_record()["series_uid"]
    np.testing.assert_allclose(vol.T_iso_from_patient, truth["T_iso_from_patient"], atol=1e-9)


def _acquire(argv, capsys):
    from xray6d.acquire.cli import app
    from xray6d.cli_errors import run_app

    with pytest.raises(SystemExit) as e:
        run_app(app, ["run", *argv])
    out = capsys.readouterr()
    return e.value.code, out.out + out.err


def test_resume_verifies_files_and_redoes_what_is_damaged(smoke, tmp_path, capsys):
    folder = tmp_path / "s"
    assert _acquire(["--plan", str(SMOKE), "--out", str(folder)], capsys)[0] == 0
    recs = SessionReader.open(folder).frames
    (folder / recs[0]["files"]["optical"]).unlink()  # deleted
    dcm = folder / recs[1]["files"]["xray"]
    dcm.write_bytes(dcm.read_bytes()[:-100])  # truncated
    # Another image of the same size: its SOP Instance UID differs in one digit.
    other = folder / recs[2]["files"]["xray"]
    uid = recs[2]["sop_instance_uid"].encode()
    swapped = uid[:-1] + (b"1" if uid[-1:] != b"1" else b"2")
    other.write_bytes(other.read_bytes().replace(uid, swapped))
    (folder / ".session.json.k1ll3d.tmp").write_bytes(b"{")  # a killed write of session.json
    code, text = _acquire(["--resume", str(folder)], capsys)
    assert code == 0, text
    assert "3 journaled frame(s) redone" in text and "missing" in text and "another image" in text
    assert "5 of 8 frames already done, 3 to go" in text
    s = check_session(folder, smoke)  # last record per frame: every frame complete and its own
    assert not list(folder.glob(".*.tmp"))
    assert all(r["sizes"]["xray"] == (folder / r["files"]["xray"]).stat().st_size for r in s.frames)


@pytest.mark.parametrize("line, words", [
    ({"frame": "p9-99999", "status": "ok"}, "the plan does not have"),
    ({"frame": "p0-00000", "status": "great"}, "allowed: ok, failed"),
])
def test_resume_refuses_a_journal_that_is_not_this_plans(tmp_path, capsys, line, words):
    folder = tmp_path / "s"
    assert _acquire(["--plan", str(SMOKE), "--out", str(folder), "--frames", "2"], capsys)[0] == 0
    with open(folder / "frames.jsonl", "a") as fh:
        fh.write(json.dumps(line) + "\n")
    code, text = _acquire(["--resume", str(folder)], capsys)
    assert code == 2 and words in text, text
    assert "Traceback" not in text


def test_retry_failed_redoes_frames_journaled_as_failed(smoke, tmp_path, capsys):
    folder = tmp_path / "s"
    assert _acquire(["--plan", str(SMOKE), "--out", str(folder), "--frames", "3"], capsys)[0] == 0
    journal = folder / "frames.jsonl"
    lines = journal.read_text().splitlines()
    first = json.loads(lines[0])
    failed = {k: first[k] for k in ("frame", "placement", "commanded")} | {"status": "failed", "error": "timeout",
                                                                            "attempts": 3}
    journal.write_text("\n".join([json.dumps(failed)] + lines[1:]) + "\n")
    code, text = _acquire(["--resume", str(folder)], capsys)
    assert code == 0 and "3 of 8 frames already done" in text, text
    assert next(r for r in SessionReader.open(folder).frames if r["frame"] == first["frame"])["status"] == "failed"
    code, text = _acquire(["--resume", str(folder), "--retry-failed"], capsys)
    assert code == 0 and "1 journaled frame(s) redone" in text, text
    check_session(folder, smoke)


def test_a_session_killed_while_being_created_leaves_nothing_half_made(tmp_path, capsys):
    folder = tmp_path / "s"
    stale = tmp_path / ".s.4242.creating"  # what a kill during creation leaves: a hidden sibling, not the session
    (stale / "xray").mkdir(parents=True)
    folder.mkdir()  # an empty folder the user made for it is fine too
    assert _acquire(["--plan", str(SMOKE), "--out", str(folder), "--frames", "1"], capsys)[0] == 0
    assert not stale.exists() and (folder / "session.json").is_file()


def test_resume_of_an_scpi_session_reuses_its_recorded_links(tmp_path, capsys):
    folder = tmp_path / "s"
    assert _acquire(["--plan", str(SMOKE), "--out", str(folder), "--frames", "1"], capsys)[0] == 0
    meta = json.loads((folder / "session.json").read_text())
    # As an scpi run records it; port 9 (discard) is closed on loopback, so the resume fails on the link it read.
    meta["runs"][-1] = {"backend": "scpi", "options": {"carm": "socket://127.0.0.1:9", "table": None,
                                                       "camera": "scpi", "scp_host": "127.0.0.1", "scp_port": 0,
                                                       "export_folder": None}}
    (folder / "session.json").write_text(json.dumps(meta))
    code, text = _acquire(["--resume", str(folder)], capsys)
    assert code in (1, 2) and "socket://127.0.0.1:9" in text, text
    assert "Traceback" not in text
