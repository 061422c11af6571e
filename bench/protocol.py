#!/usr/bin/env python3
"""Wire benchmark: line-protocol round trip to ``carm-sim serve`` and C-STORE throughput of 960x742 frames.

    python bench/protocol.py [--commands 3000] [--frames 150]

- ``cmd_roundtrip_ms_median`` (and p99): ``CARM:MOV?`` through ``ScpiLink`` over ``socket://127.0.0.1`` to a
  ``carm-sim serve`` subprocess; ``serial_roundtrip_ms_median`` the same over its pseudo-terminal.
- ``cstore_frames_per_s``: 16-bit 960x742 XA frames (1.4 MB each) by C-STORE over one association on loopback into
  the toolkit's ``StorageSCP``, sender and receiver in this process (so they share one interpreter: conservative).
- ``exposures_per_s_serve``: ``XRAY:EXP?`` to the server until the image is in hand (rendering, DICOM encoding,
  C-STORE, matching), no instrument in the beam.

Prints one JSON object on its last line.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from pydicom.dataset import Dataset  # noqa: E402
from pydicom.uid import generate_uid  # noqa: E402

from xray6d.hardware.images import StorageSCP  # noqa: E402
from xray6d.hardware.scpi import ScpiLink  # noqa: E402
from xray6d.hardware.sim.cstore import CStoreSender  # noqa: E402
from xray6d.hardware.sim.device import SimRig  # noqa: E402
from xray6d.hardware.sim.lab import SimulatedLab  # noqa: E402


def _roundtrips(url: str, n: int) -> np.ndarray:
    link = ScpiLink(url, timeout_s=2.0)
    for _ in range(50):  # warm-up
        link.call("CARM:MOV?", n=1)
    t = np.empty(n)
    for i in range(n):
        t0 = time.perf_counter()
        link.call("CARM:MOV?", n=1)
        t[i] = time.perf_counter() - t0
    link.close()
    return t * 1e3


def main() -> None:
    import logging
    logging.basicConfig(level=logging.WARNING)
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--commands", type=int, default=3000)
    ap.add_argument("--frames", type=int, default=150)
    args = ap.parse_args()
    out: dict[str, float] = {}

    scp = StorageSCP(port=0)
    proc = subprocess.Popen([sys.executable, "-m", "xray6d.hardware.sim.cli", "serve",
                              "--port", "0", "--pty", "--time-scale",
                             "0", "--dicom-dest", f"{scp.address[0]}:{scp.address[1]}"],
                            cwd=ROOT, stdout=subprocess.PIPE, text=True)
    try:
        url = proc.stdout.readline().split()[-1]
        pty = proc.stdout.readline().split()[-1]
        t = _roundtrips(url, args.commands)
        out["cmd_roundtrip_ms_median"] = round(float(np.median(t)), 4)
        out["cmd_roundtrip_ms_p99"] = round(float(np.percentile(t, 99)), 4)
        out["serial_roundtrip_ms_median"] = round(float(np.median(_roundtrips(pty, args.commands // 3))), 4)

        link = ScpiLink(url, timeout_s=5.0)
        n = max(10, args.frames // 3)
        t0 = time.perf_counter()
        for _ in range(n):
            (uid,) = link.call("XRAY:EXP?").values
            scp.wait_for(uid, 10.0)
        out["exposures_per_s_serve"] = round(n / (time.perf_counter() - t0), 2)
        link.close()
    finally:
        proc.terminate()
        proc.wait(20)

    lab = SimulatedLab.from_file(ROOT / "fixtures" / "lab" / "default.yaml")
    sim = SimRig(lab, seed=0, time_scale=0)
    frames = [sim.expose().dataset for _ in range(min(args.frames, 20))]
    sender = CStoreSender(*scp.address)
    sender.send(frames[0])
    scp.wait_for(str(frames[0].SOPInstanceUID), 10.0)  # association up before timing
    # Fresh UIDs so that each send is a new image, not a dropped duplicate. The copies share the (large) elements
    # but not the UID element: setting an attribute that exists changes the shared element in place.
    batch = []
    for i in range(args.frames):
        src = frames[i % len(frames)]
        ds = Dataset()
        for elem in src:
            if elem.keyword != "SOPInstanceUID":
                ds.add(elem)
        ds.file_meta = src.file_meta
        ds.SOPInstanceUID = generate_uid()
        batch.append(ds)
    t0 = time.perf_counter()
    for ds in batch:
        sender.send(ds)
    for ds in batch:
        scp.wait_for(str(ds.SOPInstanceUID), 30.0)
    out["cstore_frames_per_s"] = round(args.frames / (time.perf_counter() - t0), 2)
    out["frame_bytes"] = int(frames[0].Rows * frames[0].Columns * 2)
    sender.close()
    scp.close()
    out["commands"], out["frames"] = args.commands, args.frames
    print(json.dumps(out))


if __name__ == "__main__":
    main()
