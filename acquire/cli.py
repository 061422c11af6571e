"""``acquire``: validate and run acquisition plans into session folders (DESIGN §7, §10)."""

from __future__ import annotations

import signal
from pathlib import Path
from typing import Optional

import typer

from xray6d.errors import Xray6dError
from xray6d.cli_errors import exits_2_on_bad_input, make_app, progress, progress_done, run_app

app = make_app("Validate acquisition plans and run them on the simulated or a real rig.", no_args_is_help=True)


@app.callback()
def _root() -> None:
    """Validate acquisition plans and run them on the simulated or a real rig."""


def _duration(s: float) -> str:
    s = int(round(s))
    return f"{s // 3600}h{s % 3600 // 60:02d}m{s % 60:02d}s" if s >= 3600 else f"{s // 60}m{s % 60:02d}s"


@app.command(short_help="Check a plan: frames, order, rig time.")
@exits_2_on_bad_input
def plan(path: Optional[Path] = typer.Argument(None, help="Plan YAML, or the name of a bundled plan."),
         list_: bool = typer.Option(False, "--list", help="List the bundled plans, labs, objects and boards.")):
    """Validate a plan and print its frame count, traversal order and estimated motion time.

    Examples:

        acquire plan --list

        acquire plan cube_sides.yaml
    """
    from xray6d.acquire.order import estimate_s
    from xray6d.acquire.plan import load_plan
    from xray6d.resources import bundle_root, bundled, resolve

    if list_:
        typer.echo(f"bundled with xray6d ({bundle_root()}); pass a name, or a path (a local file wins):")
        for kind in ("plans", "labs", "objects", "targets", "boards", "carms", "knobs"):
            typer.echo(f"  {kind + ':':9s} {', '.join(bundled(kind))}")
        return
    if path is None:
        raise Xray6dError("PATH: give a plan (a file or a bundled name), or --list")
    path = resolve(path, "plans", "plan")
    p = load_plan(path)
    n = len(p.frames)
    typer.echo(f"{path}: plan '{p.spec.name}' is valid")
    per = [sum(1 for f in p.frames if f.placement == k) for k in range(len(p.spec.placements))]
    states = f"{per[0]} states" if len(set(per)) == 1 else f"{', '.join(map(str, per))} states"
    typer.echo(f"  frames:     {n} ({len(p.spec.placements)} placement(s) of {p.instrument.name} x {states})")
    typer.echo(f"  order:      {p.spec.order} within each placement; placements in plan order")
    est, lex = estimate_s(p.carm, p.frames), estimate_s(p.carm, p.lexicographic())
    typer.echo(f"  estimated:  {_duration(est)} of motion and settling ({p.carm.name} axis speeds, "
               f"settle {p.carm.settle_s:g} s per frame)")
    typer.echo(f"  lexicographic order would take {_duration(lex)} ({lex / est:.2f}x)" if est > 0 else "")
    typer.echo(f"  in view:    {p.frames_in_view} of {n} frames have the object's centre inside the X-ray image")
    first = p.frames[0]
    # Rounded as a person reads them (0.01 deg, 0.01 mm); the plan keeps full precision.
    state = ", ".join(f"{k} {v:.2f}" for k, v in first.state.to_dict().items())
    typer.echo(f"  first frame: {first.id} ({state}; deg and mm)")


def _ref(path: Path, out: Path) -> str:
    """How a written plan names ``path``: relative to the plan's folder where that stays short (a lab's own files
    beside it, or the bundled fixtures from the bundled plans), else absolute."""
    import os

    rel = os.path.relpath(path.resolve(), out.parent.resolve())
    return rel if rel.count("..") <= 2 else str(path.resolve())


@app.command("camera-plan", short_help="Make a circle-plate plan that covers this lab's camera image.")
@exits_2_on_bad_input
def camera_plan(lab: Path = typer.Option(..., "--lab", help="The lab file (or a bundled lab's name): its camera "
                                         "(size, focal length, distortion) and mounting, as nominal values."),
                out: Path = typer.Option(..., "--out", help="Plan YAML to write."),
                plate: Path = typer.Option(Path("circle_plate.yaml"), "--plate", help="The circle plate (a file or "
                                           "a bundled target's name)."),
                sid: Optional[float] = typer.Option(None, help="SID the C-arm rests at (mm); default: the one "
                                                    "that covers the image best."),
                tz: Optional[float] = typer.Option(None, help="Table height (mm); default: as --sid."),
                stand: float = typer.Option(60.0, help="Height of the plate's centre above the board (mm)."),
                tilt: float = typer.Option(25.0, help="Tilt of the plate from facing the camera (deg)."),
                directions: int = typer.Option(4, min=1, max=16, help="Tilts besides level: 4 (towards the image's "
                                               "corners) or more; one placement of the plate each."),
                margin: Optional[float] = typer.Option(None, help="How far inside the image the whole plate stays "
                                                       "(px; default 4 % of the short side): room for a nominal "
                                                       "camera and mounting a little off."),
                seed: int = typer.Option(11, help="The plan's seed (the simulator's noise).")):
    """Write a camera-calibration plan made for the lab's camera: the circle plate level and at --directions
    tilts (one placement each), carried by the table to a grid of image targets that reaches every corner of the
    image, at the SID and table height that do so in the fewest views. Prints the views and the predicted coverage
    (through the nominal camera; calibrate camera measures the real one).

    Examples:

        acquire camera-plan --lab my_lab.yaml --out calib_camera.yaml

        acquire run --plan calib_camera.yaml --out sessions/calib-camera
    """
    import tempfile

    import yaml

    from xray6d.acquire.camera_plan import best_camera_plan
    from xray6d.acquire.plan import load_plan
    from xray6d.atomic import write_bytes_atomic
    from xray6d.calibration.lab import load_lab
    from xray6d.calibration.targets import CirclePlate, load_target
    from xray6d.errors import ConfigError
    from xray6d.resources import resolve

    lab_path = resolve(lab, "labs", "--lab")
    plate_path = resolve(plate, "targets", "--plate")
    target = load_target(plate_path)
    if not isinstance(target, CirclePlate):
        raise ConfigError(plate_path, "kind", f"{target.name} is not a circle plate")
    out.parent.mkdir(parents=True, exist_ok=True)
    lab_model = load_lab(lab_path)
    try:
        made = best_camera_plan(lab_model, target, lab_ref=_ref(lab_path, out),
                                object_ref=_ref(plate_path, out), sid_mm=sid, tz_mm=tz, stand_mm=stand,
                                tilt_deg=tilt, directions=directions, margin_px=margin, seed=seed, name=out.stem,
                                on_candidate=lambda k, n: progress(f"  SID and table height: {k}/{n} tried"))
    except ValueError as exc:
        raise ConfigError(lab_path, "camera", str(exc)) from None
    finally:
        progress_done()
    lines = [f"# Made by acquire camera-plan for {lab_path.name}'s camera "
             f"({'x'.join(map(str, lab_model.camera.image_size))}): {made.views} views; predicted through the "
             f"nominal camera, plates reach {100 * made.coverage:.0f} % of the image and {made.corners} of its 4 "
             "corners.", "# Placements, in order: " + "; ".join(made.tilts) + ".",
             "# Then: calibrate camera SESSION --out camera.yaml"]
    text = "\n".join(lines) + "\n" + yaml.safe_dump(made.plan, sort_keys=False, default_flow_style=None)
    # What acquire run will check, checked on a copy first: a plan that fails it is never written.
    with tempfile.TemporaryDirectory(dir=out.parent) as tmp:
        check = Path(tmp) / out.name
        check.write_text(yaml.safe_dump({**made.plan, "lab": str(lab_path.resolve()),
                                         "object": str(plate_path.resolve())}, sort_keys=False))
        load_plan(check)
    write_bytes_atomic(out, text.encode())
    typer.echo(f"{out}: {len(made.plan['placements'])} placements, {made.views} views; through the nominal camera "
               f"the plate reaches {100 * made.coverage:.0f} % of the image and {made.corners} of its 4 corners"
               + (f"; {made.clamped} targets beyond the table's range left out" if made.clamped else ""))


class _Interrupts:
    """First Ctrl-C: finish the current frame, then stop. Second: stop now (axes are stopped on the way out)."""

    def __init__(self):
        self.requested = False
        self._old = signal.getsignal(signal.SIGINT)

    def __enter__(self):
        signal.signal(signal.SIGINT, self._handler)
        return self

    def _handler(self, *_):
        if self.requested:
            raise KeyboardInterrupt
        self.requested = True
        typer.echo("\nstopping after this frame (Ctrl-C again to stop now)", err=True)

    def __exit__(self, *exc):
        signal.signal(signal.SIGINT, self._old)


def _progress_printer(stream=None):
    def show(p) -> None:
        eta = "" if p.eta_s is None else f" ETA {_duration(p.eta_s)}"
        bad = f" failed {p.failed}" if p.failed else ""
        progress(f"  {p.done}/{p.total} frames ({100 * p.done / p.total:.0f}%) {p.rate:.1f} frames/s"
                 f"{eta}{bad}   ", stream)

    return show


@app.command(short_help="Run a plan into a session folder.")
@exits_2_on_bad_input
def run(
    plan_path: Optional[Path] = typer.Option(None, "--plan", help="Plan YAML, or a bundled plan's name (acquire plan "
                                             "--list). With --resume it may be left out."),
    out: Optional[Path] = typer.Option(None, help="New session folder (must not exist or be empty)."),
    resume: Optional[Path] = typer.Option(None, help="Continue this session folder where it stopped."),
    backend: Optional[str] = typer.Option(None, help="sim: the in-process simulator (default); scpi: the "
                                                     "line-protocol drivers. --resume reuses the session's."),
    limit: Optional[int] = typer.Option(None, "--frames", min=1, help="Acquire at most this many frames in this "
                                                                     "run, then stop (the session resumes)."),
    carm: Optional[str] = typer.Option(None, help="scpi: C-arm link, e.g. socket://127.0.0.1:5025 or /dev/ttyUSB0."),
    table: Optional[str] = typer.Option(None, help="scpi: table link (default: the C-arm's)."),
    camera: str = typer.Option("scpi", help="scpi: 'scpi' (frames over the C-arm link), a device index or a URL."),
    scp_port: Optional[int] = typer.Option(None, help="scpi: port of the storage SCP this run listens on for "
                                                      "C-STORE [default: 11112]."),
    scp_host: Optional[str] = typer.Option(None, help="scpi: address the storage SCP binds [default: 127.0.0.1]."),
    export_folder: Optional[Path] = typer.Option(None, help="scpi: read images from this folder instead of C-STORE."),
    time_scale: float = typer.Option(0.0, min=0.0, help="sim: wall seconds per second of modelled motion."),
    retries: int = typer.Option(2, min=0, help="Further attempts at a frame whose capture failed."),
    retry_failed: bool = typer.Option(False, "--retry-failed/--no-retry-failed", help="With --resume: redo the "
                                      "frames journaled as failed too."),
):
    """Run a plan into a session folder: xray/*.dcm, optical/*.png, frames.jsonl, plan.yaml, session.json, and
    truth/ for simulated runs.

    Ctrl-C stops after the current frame; a stopped or killed run continues with --resume DIR (give the same
    --backend options again) and ends with exactly the planned frames. A frame whose capture fails after the retries
    is journaled as failed with its error.

    Examples:

        acquire run --plan cube_sides.yaml --out sessions/cube

        acquire run --resume sessions/cube

        acquire run --plan smoke.yaml --backend scpi --carm socket://127.0.0.1:5025 --frames 4 --out sessions/wire
    """
    from xray6d.acquire.backends import open_scpi, open_sim
    from xray6d.acquire.plan import load_plan
    from xray6d.acquire.run import RunOptions, run_options, run_plan
    from xray6d.acquire.session import SessionWriter

    o = run_options(plan_path, out, resume, retry_failed,
                    RunOptions(backend, carm, table, camera, scp_host, scp_port, export_folder))
    backend, carm, table, camera = o.backend, o.carm, o.table, o.camera
    scp_host, scp_port, export_folder = o.scp_host, o.scp_port, o.export_folder
    from xray6d.resources import resolve

    p = load_plan(resolve(o.plan_path, "plans", "--plan"))
    if out is not None and out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise Xray6dError(f"--out: {out} exists and is not empty; choose a new folder, or continue it with "
                          f"--resume {out}")
    # A resumed session is checked before any device is touched; a new one is created only once the devices answer.
    session = (SessionWriter.resume(resume, p.digest, [f.id for f in p.frames], retry_failed)
               if resume is not None else None)
    if session is not None and session.redo:
        shown = "; ".join(f"{k}: {v}" for k, v in list(session.redo.items())[:5])
        typer.echo(f"{resume}: {len(session.redo)} journaled frame(s) redone ({shown}"
                   + (" ..." if len(session.redo) > 5 else "") + ")", err=True)
    try:
        if backend == "sim":
            be = open_sim(p, time_scale=time_scale)
        else:
            be = open_scpi(p, carm, table, camera, scp_host, scp_port, export_folder=export_folder,
                           prompt=lambda msg: typer.prompt(msg, default="", show_default=False))
    except BaseException:
        if session is not None:
            session.close()
        raise
    if session is None:
        session = SessionWriter.create(out, p.resolved(), p.digest, len(p.frames))
    try:
        left = len(p.frames) - len(session.done)
        typer.echo(f"{session.folder}: {len(session.done)} of {len(p.frames)} frames already done, {left} to go "
                   f"({backend} backend)", err=True)
        session.begin_run(be.info)
        try:
            with _Interrupts() as intr:
                summary = run_plan(p, session, be, limit=limit, retries=retries,
                                   should_stop=lambda: intr.requested, progress=_progress_printer())
        except KeyboardInterrupt:
            session.end_run({"stopped": "interrupted now"})
            typer.echo(f"\ninterrupted; continue with: acquire run --resume {session.folder}", err=True)
            raise typer.Exit(130) from None
        except Xray6dError as exc:
            session.end_run({"stopped": f"aborted: {exc}"})
            raise
        session.end_run({"ok": summary.ok, "failed": summary.failed, "stopped": summary.stopped})
    finally:
        be.close()
        session.close()
    progress_done()
    done = len(session.done)
    typer.echo(f"{session.folder}: {summary.ok} frames ok, {summary.failed} failed this run; {done} of "
               f"{len(p.frames)} planned frames journaled")
    for f in summary.failures[:10]:
        typer.echo(f"  failed {f}", err=True)
    if summary.stopped != "complete":
        typer.echo(f"stopped ({summary.stopped}); continue with: acquire run --resume {session.folder}")
        if summary.stopped == "interrupted":
            raise typer.Exit(130)


def main() -> None:
    run_app(app)


if __name__ == "__main__":
    main()
