#!/usr/bin/env python3
"""Acquisition benchmark: frames per second of ``acquire run`` on the embedded simulator, and travel estimates.

    python bench/acquire.py [--frames 300] [--full]

- ``frames_per_s``: the run loop on the in-process simulator with motion time scaled to zero, over the first
  ``--frames`` frames of cube_sides (move, read-back check, optical render + PNG, X-ray render + DICOM, durable
  writes, journal). ``cube_sides_projected_s`` is 6000 frames at that rate.
- ``--full`` runs all 6000 frames of cube_sides and reports ``cube_sides_run_s`` (target <= 900 s on 2 cores).
- ``cube_sides_estimated_s``: the motion-and-settling estimate of the chosen (nearest-neighbour) order;
  ``cube_sides_serpentine_s`` and ``cube_sides_lexicographic_s`` the same for the other orders.

Prints one JSON object on its last line.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from xray6d.acquire.backends import open_sim  # noqa: E402
from xray6d.acquire.order import estimate_s, order_frames  # noqa: E402
from xray6d.acquire.plan import load_plan  # noqa: E402
from xray6d.acquire.run import run_plan  # noqa: E402
from xray6d.acquire.session import SessionWriter  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--frames", type=int, default=300)
    ap.add_argument("--full", action="store_true")
    args = ap.parse_args()
    out: dict[str, float] = {}
    t0 = time.perf_counter()
    plan = load_plan(ROOT / "fixtures" / "plans" / "cube_sides.yaml")
    out["plan_load_s"] = round(time.perf_counter() - t0, 3)
    lex = plan.lexicographic()
    out["cube_sides_estimated_s"] = round(estimate_s(plan.carm, plan.frames), 1)
    out["cube_sides_serpentine_s"] = round(estimate_s(plan.carm, order_frames(lex, plan.carm, "serpentine",
                                                                              (10, 10, 10), 1)), 1)
    out["cube_sides_lexicographic_s"] = round(estimate_s(plan.carm, lex), 1)

    n = len(plan.frames) if args.full else args.frames
    # Spread the timed frames over the six sides, as the full run would.
    picked = plan.frames if args.full else tuple(f for i, f in enumerate(plan.frames) if i % (6000 // n) == 0)[:n]
    sub = replace(plan, frames=picked)
    with tempfile.TemporaryDirectory() as tmp:
        session = SessionWriter.create(Path(tmp) / "s", sub.resolved(), sub.digest, len(sub.frames))
        be = open_sim(sub, time_scale=0.0)
        t0 = time.perf_counter()
        summary = run_plan(sub, session, be)
        dt = time.perf_counter() - t0
        session.close()
        be.close()
    out["frames"] = summary.ok
    out["frames_per_s"] = round(summary.ok / dt, 2)
    out["cube_sides_projected_s"] = round(6000 / out["frames_per_s"], 1)
    if args.full:
        out["cube_sides_run_s"] = round(dt, 1)
    print(json.dumps(out))


if __name__ == "__main__":
    main()
