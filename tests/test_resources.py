"""Bundled plans, labs, boards and instruments by name, from any folder and from an installed wheel."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

ROOT = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent


def _run(args, cwd):
    return subprocess.run(args, cwd=cwd, capture_output=True, text=True, timeout=300)


def test_bundled_names_work_from_an_empty_folder_and_a_local_file_wins(tmp_path):
    r = _run([str(BIN / "acquire"), "plan", "--list"], tmp_path)
    assert r.returncode == 0 and "cube_sides.yaml" in r.stdout and "cube.yaml" in r.stdout, r.stderr
    r = _run([str(BIN / "acquire"), "plan", "smoke"], tmp_path)
    assert r.returncode == 0 and "frames:     8 " in r.stdout, r.stdout + r.stderr
    # a local smoke.yaml is taken instead of the bundled one
    plan = yaml.safe_load((ROOT / "fixtures" / "plans" / "smoke.yaml").read_text())
    plan["lab"] = str(ROOT / "fixtures" / "lab" / "default.yaml")
    plan["object"] = str(ROOT / "fixtures" / "objects" / "cube.yaml")
    plan["grid"]["rx"] = {"values": [-20]}
    (tmp_path / "smoke.yaml").write_text(yaml.safe_dump(plan))
    r = _run([str(BIN / "acquire"), "plan", "smoke.yaml"], tmp_path)
    assert r.returncode == 0 and "frames:     4 " in r.stdout, r.stdout + r.stderr
    r = _run([str(BIN / "acquire"), "plan", "nonesuch"], tmp_path)
    assert r.returncode == 2 and "bundled:" in r.stderr and "cube_sides.yaml" in r.stderr
    r = _run([str(BIN / "carm-sim"), "render", "--object", "screw", "--frames", "1", "--out", "f"], tmp_path)
    assert r.returncode == 0 and (tmp_path / "f" / "xray" / "000000.dcm").is_file(), r.stderr


@pytest.fixture(scope="module")
def wheel(tmp_path_factory) -> Path:
    """The wheel, built from a copy of the checkout's files (tracked, and untracked ones git does not ignore): a
    build/ folder left in the checkout by an older layout cannot slip stale modules into it, and the checkout gets
    none."""
    tmp = tmp_path_factory.mktemp("wheel")
    files = subprocess.run(["git", "ls-files", "-z", "--cached", "--others", "--exclude-standard"], cwd=ROOT,
                           capture_output=True, check=True).stdout
    src = tmp / "src"
    for rel in filter(None, files.decode().split("\0")):
        if (ROOT / rel).is_file():
            (src / rel).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(ROOT / rel, src / rel)
    r = _run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q", "-w",
              str(tmp / "dist"), str(src)], tmp)
    assert r.returncode == 0, r.stderr
    return next((tmp / "dist").glob("xray6d-*.whl"))


def test_an_installed_wheel_carries_the_bundle(tmp_path, wheel):
    r = _run([sys.executable, "-m", "pip", "install", "--no-deps", "-q", "--target", str(tmp_path / "site"),
              str(wheel)], tmp_path)
    assert r.returncode == 0, r.stderr
    empty = tmp_path / "empty"
    empty.mkdir()
    code = ("import sys; sys.path.insert(0, sys.argv[1]); "
            "from xray6d.resources import resolve, bundle_root; from xray6d.acquire.plan import load_plan; "
            "p = load_plan(resolve('cube_sides.yaml', 'plans')); "
            "print(len(p.frames), bundle_root(), p.object_path, p.instrument.name)")
    r = _run([sys.executable, "-c", code, str(tmp_path / "site")], empty)
    assert r.returncode == 0, r.stderr
    n, root, obj, name = r.stdout.split()
    assert n == "6000" and name == "cube" and root.startswith(str(tmp_path / "site"))
    assert obj.startswith(str(tmp_path / "site")) and Path(obj).is_file()
    shutil.rmtree(tmp_path / "site")


def test_the_wheel_installs_one_name_beside_a_distribution_that_ships_model(tmp_path, wheel):
    """Everything installs under ``xray6d``: another distribution's ``model/`` and a user's own ``model.py`` in the
    working folder neither replace ours nor break a command."""
    site = tmp_path / "site"
    import zipfile

    tops = {n.split("/")[0] for n in zipfile.ZipFile(wheel).namelist()}
    assert tops == {"xray6d", "xray6d-0.1.0.dist-info"}, tops
    other = tmp_path / "other"
    (other / "model").mkdir(parents=True)
    (other / "model" / "__init__.py").write_text("OTHER = True\n")
    (other / "pyproject.toml").write_text('[project]\nname = "other-model"\nversion = "1.0"\n'
                                          '[tool.setuptools]\npackages = ["model"]\n')
    for src in (str(wheel), str(other)):
        r = _run([sys.executable, "-m", "pip", "install", "--no-deps", "--no-build-isolation", "-q", "--target",
                  str(site), src], tmp_path)
        assert r.returncode == 0, r.stderr
    env = {**os.environ, "PYTHONPATH": str(site)}
    empty = tmp_path / "empty"
    empty.mkdir()
    code = ("import model, xray6d.model.checkpoint, xray6d.calibration.frames; "
            "print(model.OTHER, xray6d.model.checkpoint.__file__)")
    r = subprocess.run([sys.executable, "-c", code], cwd=empty, env=env, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    other_ok, ours = r.stdout.split()
    assert other_ok == "True" and ours.startswith(str(site / "xray6d" / "model"))
    user = tmp_path / "user"
    user.mkdir()
    (user / "model.py").write_text("raise SystemExit('the user model.py was imported')\n")
    for cmd in ([sys.executable, "-m", "xray6d.acquire.cli", "plan", "smoke"],
                [sys.executable, "-m", "xray6d.model.cli", "--help"]):
        r = subprocess.run(cmd, cwd=user, env=env, capture_output=True, text=True, timeout=300)
        assert r.returncode == 0 and "user model.py" not in r.stderr, r.stdout + r.stderr
