"""Bundled plans, labs, boards and instruments by name, from any folder and from an installed wheel."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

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


def test_an_installed_wheel_carries_the_bundle(tmp_path):
    r = _run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q", "-w",
              str(tmp_path / "dist"), str(ROOT)], tmp_path)
    assert r.returncode == 0, r.stderr
    wheel = next((tmp_path / "dist").glob("xray6d-*.whl"))
    r = _run([sys.executable, "-m", "pip", "install", "--no-deps", "-q", "--target", str(tmp_path / "site"),
              str(wheel)], tmp_path)
    assert r.returncode == 0, r.stderr
    empty = tmp_path / "empty"
    empty.mkdir()
    code = ("import sys; sys.path.insert(0, sys.argv[1]); "
            "from calibration.resources import resolve, bundle_root; from acquire.plan import load_plan; "
            "p = load_plan(resolve('cube_sides.yaml', 'plans')); "
            "print(len(p.frames), bundle_root(), p.object_path, p.instrument.name)")
    r = _run([sys.executable, "-c", code, str(tmp_path / "site")], empty)
    assert r.returncode == 0, r.stderr
    n, root, obj, name = r.stdout.split()
    assert n == "6000" and name == "cube" and root.startswith(str(tmp_path / "site"))
    assert obj.startswith(str(tmp_path / "site")) and Path(obj).is_file()
    shutil.rmtree(tmp_path / "site")
