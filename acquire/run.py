"""The acquisition loop: every planned frame not yet in the journal, moved to, captured, written, journaled.

Per frame: move (limits checked first, read-backs checked after), capture the optical frame and the X-ray exposure at
that resting state, write the files durably, then append the journal line. A frame whose capture fails is tried
again (``retries`` times) and otherwise journaled as ``failed`` with the error — never silently dropped. After
``max_consecutive_failures`` failed frames in a row the run stops (the device is gone, not one frame unlucky),
leaving a session that resumes where it stopped.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Callable

import cv2

from xray6d.acquire.backends import Backend
from xray6d.acquire.plan import Plan
from xray6d.acquire.session import SessionWriter
from xray6d.calibration.png import png_params
from xray6d.hardware.errors import DeviceError, OutOfRange


class RunAborted(DeviceError):
    """Too many frames in a row failed; the session is intact and resumable."""


@dataclass
class Progress:
    done: int  # frames with a journal line (this run and earlier ones)
    total: int
    ok: int  # this run
    failed: int  # this run
    elapsed_s: float  # this run
    frame: str = ""

    @property
    def rate(self) -> float:
        """Frames per second in this run."""
        n = self.ok + self.failed
        return n / self.elapsed_s if self.elapsed_s > 0 else 0.0

    @property
    def eta_s(self) -> float | None:
        return (self.total - self.done) / self.rate if self.rate > 0 else None


@dataclass
class RunSummary:
    ok: int = 0
    failed: int = 0
    remaining: int = 0
    stopped: str = "complete"  # complete | limit | interrupted
    failures: list[str] = field(default_factory=list)


def run_plan(plan: Plan, session: SessionWriter, backend: Backend, *, limit: int | None = None, retries: int = 2,
             max_consecutive_failures: int = 5, should_stop: Callable[[], bool] = lambda: False,
             progress: Callable[[Progress], None] = lambda p: None) -> RunSummary:
    """Run the frames of ``plan`` that ``session`` has not journaled yet. Returns what this run did."""
    rig, scene = backend.rig, backend.scene
    todo = [f for f in plan.frames if f.id not in session.done]
    summary = RunSummary(remaining=len(todo))
    if scene.has_truth:
        truth = scene.rig_truth()
        if truth is not None:
            session.write_rig_truth(truth)
    placed = None
    if plan.cbct_state is not None and not session.has_ct and not should_stop():
        scene.place(plan, 0)
        placed = 0
        readback = rig.move_to(plan.cbct_state)
        series = rig.scan_cbct()
        record = {"commanded": plan.cbct_state.to_dict(), "readback": readback.to_dict(),
                  "series_uid": str(series[0].SeriesInstanceUID), "slices": len(series)}
        session.write_ct(series, record, scene.cbct_truth() if scene.has_truth else None)
    encode = png_params("image", plan.spec.output.png_compression)
    t0 = time.monotonic()
    in_a_row = 0
    for n, frame in enumerate(todo):
        if limit is not None and n >= limit:
            summary.stopped = "limit"
            break
        if should_stop():
            summary.stopped = "interrupted"
            break
        if frame.placement != placed:
            scene.place(plan, frame.placement)
            placed = frame.placement
        record = {"frame": frame.id, "placement": frame.placement, "commanded": frame.state.to_dict()}
        error = None
        for attempt in range(retries + 1):
            scene.before_frame(frame.id, attempt)
            try:
                readback = rig.move_to(frame.state)
                cap = rig.capture()
                ok, png = cv2.imencode(".png", cap.optical, encode)
                if not ok:
                    raise DeviceError(f"frame {frame.id}: optical frame could not be encoded as PNG")
                truth = scene.truth(cap.uid) if scene.has_truth else None
                if truth is not None:
                    truth = truth | {"frame": frame.id, "placement": frame.placement, "object": plan.instrument.name}
                files, sizes = session.write_frame(frame.id, png.tobytes(), cap.dataset, truth)
            except OutOfRange:
                raise  # the plan was validated against the same model: this is a bug, not a device fault
            except DeviceError as exc:
                error = f"{type(exc).__name__}: {exc}"
                continue
            record |= {"status": "ok", "files": files, "sizes": sizes, "readback": readback.to_dict(),
                       "sop_instance_uid": cap.uid, "attempts": attempt + 1}
            break
        else:
            record |= {"status": "failed", "error": error, "attempts": retries + 1}
        session.append(record)
        summary.remaining -= 1
        if record["status"] == "ok":
            summary.ok += 1
            in_a_row = 0
        else:
            summary.failed += 1
            summary.failures.append(f"{frame.id}: {error}")
            in_a_row += 1
        progress(Progress(len(session.done), len(plan.frames), summary.ok, summary.failed, time.monotonic() - t0,
                          frame.id))
        if in_a_row >= max_consecutive_failures:
            raise RunAborted(f"{in_a_row} frames in a row failed, the last with {error}; the session is intact: "
                             f"continue it with --resume {session.folder}")
    return summary
