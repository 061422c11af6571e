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
from pathlib import Path
from typing import Callable

import cv2

from xray6d.acquire.backends import Backend
from xray6d.acquire.plan import Plan
from xray6d.acquire.session import SessionWriter
from xray6d.png import png_params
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
    encode = png_params("camera", plan.spec.output.png_compression)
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


def acquire_session(plan_path: str | Path, out: str | Path, limit: int | None = None) -> Path:
    """Run the plan ``plan_path`` into the new session folder ``out`` on the in-process simulator, as
    ``acquire run --plan P --out DIR`` does (without its console); ``limit`` stops after that many frames.
    Returns ``out``. What tests and benchmarks use to make sessions."""
    from xray6d.acquire.backends import open_sim
    from xray6d.acquire.plan import load_plan

    out = Path(out)
    plan = load_plan(plan_path)
    writer = SessionWriter.create(out, plan.resolved(), plan.digest, len(plan.frames))
    backend = open_sim(plan)
    try:
        run_plan(plan, writer, backend, limit=limit)
    finally:
        backend.close()
        writer.close()
    return out


@dataclass(frozen=True)
class RunOptions:
    """How a run reaches its devices (``acquire run``'s options; None where not given). ``plan_path`` is filled
    in by :func:`run_options`."""

    backend: str | None = None
    carm: str | None = None
    table: str | None = None
    camera: str = "scpi"
    scp_host: str | None = None
    scp_port: int | None = None
    export_folder: Path | None = None
    plan_path: Path | None = None


def _last_run(folder: Path) -> dict:
    """The last run entry of a session's session.json ({} when there is none or the file is unreadable: the resume
    itself reports that)."""
    import json

    try:
        runs = json.loads((folder / "session.json").read_text()).get("runs") or []
        return runs[-1] if isinstance(runs[-1], dict) else {}
    except (OSError, ValueError, AttributeError, IndexError, UnicodeDecodeError):
        return {}


def run_options(plan_path: Path | None, out: Path | None, resume: Path | None, retry_failed: bool,
                given: RunOptions) -> RunOptions:
    """The options a run goes with: a new session (``out``) takes what was given, with the defaults (the ``sim``
    backend, the storage SCP on 127.0.0.1:11112); a resumed one (``resume``) takes the backend and device links
    its last run used wherever they are not given again, so that a resumed scpi session talks to the same devices
    without the links retyped, and its own ``plan.yaml`` when no plan is given.

    Raises :class:`Xray6dError` for contradictory or missing options, naming the option.
    """
    from dataclasses import replace

    from xray6d.errors import Xray6dError

    if (out is None) == (resume is None):
        raise Xray6dError("give --out DIR for a new session or --resume DIR to continue one (not both)")
    if retry_failed and resume is None:
        raise Xray6dError("--retry-failed: only with --resume DIR")
    o = given
    if resume is not None:
        last = _last_run(resume)
        o = replace(o, backend=o.backend or last.get("backend"))
        if o.backend == "scpi" and last.get("backend") == "scpi":
            prev = last.get("options", {})
            o = replace(o, carm=o.carm or prev.get("carm"), table=o.table or prev.get("table"),
                        camera=o.camera if o.camera != "scpi" else prev.get("camera", o.camera),
                        export_folder=o.export_folder if o.export_folder is not None or not prev.get("export_folder")
                        else Path(prev["export_folder"]),
                        scp_port=o.scp_port or prev.get("scp_port"), scp_host=o.scp_host or prev.get("scp_host"))
    o = replace(o, backend=o.backend or "sim", scp_port=o.scp_port or 11112, scp_host=o.scp_host or "127.0.0.1")
    if o.backend not in ("sim", "scpi"):
        raise Xray6dError(f"--backend: {o.backend!r} is not one of sim, scpi")
    if o.backend == "scpi" and not o.carm:
        raise Xray6dError("--carm: the scpi backend needs the C-arm link (socket://HOST:PORT or a serial port)")
    if resume is not None and plan_path is None:
        plan_path = resume / "plan.yaml"
        if not plan_path.is_file():
            raise Xray6dError(f"{resume}: not a session folder (no plan.yaml)")
    if plan_path is None:
        raise Xray6dError("--plan: a plan is needed for a new session")
    return replace(o, plan_path=plan_path)
