"""The truth oracle's labeling of a simulated session, through the ``sim-oracle`` command."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from xray6d.dataset.reader import read_dataset

ROOT = Path(__file__).resolve().parents[2]
ORACLE = str(Path(sys.executable).with_name("sim-oracle"))


def test_session_labeled_from_truth_keeps_dicom_valid_and_anonymous(tmp_path):
    """A simulated session exported with truth labels: the oracle `label project` will be measured against."""
    import shutil

    import pydicom

    session = tmp_path / "session"
    p = subprocess.run([str(Path(sys.executable).with_name("acquire")), "run", "--plan",
                        str(ROOT / "fixtures/plans/smoke.yaml"), "--out", str(session)], capture_output=True, text=True)
    assert p.returncode == 0, p.stderr
    # The same session again as the test split, as `label project --test` names a second session's frames.
    p = subprocess.run([str(Path(sys.executable).with_name("sim-oracle")), "--session", str(session),
                        "--test-session", str(session), "--out", str(tmp_path / "ds")], capture_output=True, text=True)
    assert p.returncode == 0 and p.stdout.strip() == f"{tmp_path / 'ds'}/dataset.yaml", p.stderr
    out = tmp_path / "ds"
    ds = read_dataset(out)
    frames = ds.splits["train"] + ds.splits["val"]
    assert len(frames) == 8
    assert sorted(f.frame for f in ds.splits["test"]) == sorted(f"test-{f.frame}" for f in frames)
    for fr in ds.splits["test"]:
        truth = json.loads((session / "truth" / f"{fr.frame[5:]}.json").read_text())
        np.testing.assert_allclose(fr.objects[0].T_src_from_obj, truth["T_src_from_obj"][0], atol=1e-6)
    for fr in frames:
        truth = json.loads((session / "truth" / f"{fr.frame}.json").read_text())
        np.testing.assert_allclose(fr.K, truth["K_xray"], rtol=1e-9)
        np.testing.assert_allclose(fr.objects[0].T_src_from_obj, truth["T_src_from_obj"][0], atol=1e-6)
    dcm = out / "dicom" / f"{frames[0].frame}.dcm"
    d = pydicom.dcmread(dcm)
    assert d.PatientIdentityRemoved == "YES" and str(d.PatientName) == ""
    if shutil.which("dciodvfy") is None:
        pytest.fail("dciodvfy (Debian package dicom3tools) is required; .ci/run installs it")
    r = subprocess.run(["dciodvfy", str(dcm)], capture_output=True, text=True)
    errors = [line for line in (r.stdout + r.stderr).splitlines() if line.startswith("Error")]
    assert not errors, errors


def test_a_session_without_truth_and_a_missing_object_are_one_line_and_exit_2(tmp_path):
    r = subprocess.run([ORACLE, "--out", str(tmp_path / "ds")], capture_output=True, text=True)
    assert r.returncode == 2 and "--object" in r.stderr and len(r.stderr.strip().splitlines()) == 1, r.stderr
    r = subprocess.run([ORACLE, "--session", str(tmp_path), "--out", str(tmp_path / "ds")], capture_output=True,
                       text=True)
    assert r.returncode == 2 and "not a session folder" in r.stderr, r.stderr
    assert not (tmp_path / "ds").exists()
