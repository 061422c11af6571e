"""SIGKILL `acquire run` again and again, half the time while a file is being written, then resume to the end and
check the session against a run that was never killed: no frame lost, none twice, none corrupt, the same pixels.

    .venv/bin/python bench/kill_resume.py                 # 50 kills on the 48-frame demo plan (about 4 minutes)
    .venv/bin/python bench/kill_resume.py --kills 100

Prints one JSON object on its last line.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from xray6d.acquire.plan import load_plan  # noqa: E402
from xray6d.acquire.session import SessionReader  # noqa: E402

ACQUIRE = [sys.executable, "-m", "xray6d.acquire.cli", "run"]


def _temporaries(folder: Path) -> bool:
    for sub in (folder, folder / "xray", folder / "optical", folder / "truth"):
        try:
            with os.scandir(sub) as it:
                if any(e.name.endswith(".tmp") for e in it):
                    return True
        except FileNotFoundError:
            pass
    return False


def _lines(journal: Path) -> int:
    try:
        return journal.read_bytes().count(b"\n")
    except FileNotFoundError:
        return 0


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--kills", type=int, default=50)
    ap.add_argument("--plan", type=Path, default=ROOT / "fixtures/plans/demo_cube.yaml")
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args(argv)
    rng = np.random.default_rng(a.seed)
    plan = load_plan(a.plan)
    out: dict = {"plan": a.plan.name, "frames": len(plan.frames)}
    with tempfile.TemporaryDirectory() as d:
        work = Path(d)
        straight = work / "straight"
        subprocess.run(ACQUIRE + ["--plan", str(a.plan), "--out", str(straight)], cwd=ROOT, check=True,
                       capture_output=True)
        n_sessions, kills, in_write, runs = 0, 0, 0, 0
        folders = []
        while kills < a.kills:
            folder = work / f"killed{n_sessions}"
            n_sessions += 1
            folders.append(folder)
            journal = folder / "frames.jsonl"
            while kills < a.kills and _lines(journal) < len(plan.frames) - 1:
                args = (["--resume", str(folder)] if (folder / "session.json").exists()
                        else ["--plan", str(a.plan), "--out", str(folder)])
                during_write = bool(rng.integers(0, 2))
                target = _lines(journal) + 1
                proc = subprocess.Popen(ACQUIRE + args, cwd=ROOT, stdout=subprocess.DEVNULL,
                                        stderr=subprocess.DEVNULL)
                runs += 1
                deadline = time.monotonic() + 60
                hit = False
                while proc.poll() is None and time.monotonic() < deadline:
                    if during_write and _temporaries(folder):
                        hit = True
                        break
                    if not during_write and _lines(journal) >= target:
                        time.sleep(rng.uniform(0.0, 0.15))
                        break
                    time.sleep(0.001)
                if proc.poll() is None:
                    proc.kill()
                    kills += 1
                    in_write += hit and _temporaries(folder)
                proc.wait(30)
        # Resume every killed session to the end and compare with the straight run.
        ref = SessionReader.open(straight)
        ref_pixels = {r["frame"]: ref.path(r, "xray").read_bytes() for r in ref.frames}
        import pydicom

        lost = dup = corrupt = differ = left_tmp = 0
        for folder in folders:
            r = subprocess.run(ACQUIRE + ["--resume", str(folder)], cwd=ROOT, capture_output=True, text=True)
            runs += 1
            if r.returncode != 0:
                corrupt += len(plan.frames)
                continue
            lines = [json.loads(x) for x in (folder / "frames.jsonl").read_text().splitlines()]
            ids = [x["frame"] for x in lines if x["status"] == "ok"]
            dup += len(ids) - len(set(ids))
            s = SessionReader.open(folder)
            got = {x["frame"]: x for x in s.frames if x["status"] == "ok"}
            lost += sum(f.id not in got for f in plan.frames)
            left_tmp += _temporaries(folder)
            for fid, rec in got.items():
                try:
                    ds = pydicom.dcmread(s.path(rec, "xray"))
                    ok = ds.SOPInstanceUID == rec["sop_instance_uid"] and ds.pixel_array.shape == (742, 960)
                except Exception:  # noqa: BLE001 - any unreadable file is corruption
                    ok = False
                corrupt += not ok
                ref_ds = pydicom.dcmread(__import__("io").BytesIO(ref_pixels[fid]))
                differ += ok and not np.array_equal(ds.pixel_array, ref_ds.pixel_array)
        out.update({"kills": kills, "kills_during_a_file_write": int(in_write), "sessions": n_sessions,
                    "runs": runs, "frames_lost": lost, "frames_journaled_twice_ok": dup, "frames_corrupt": corrupt,
                    "frames_differing_from_straight_run": int(differ), "sessions_with_temporaries_left": left_tmp})
    print(json.dumps(out))
    return 0 if lost == dup == corrupt == differ == left_tmp == 0 else 1


if __name__ == "__main__":
    sys.exit(main())
