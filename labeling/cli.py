"""``label``: turn acquisition sessions into labeled datasets (DESIGN §8, §10); ``sim-oracle``: datasets from the
simulator's truth (:mod:`xray6d.labeling.oracle`), the one command of a package above the simulator that opens it."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Optional

import typer

from xray6d.cli_errors import error_line, exits_2_on_bad_input, make_app, progress, progress_done, run_app

app = make_app("Label acquisition sessions into datasets for pose training.", no_args_is_help=True)


@app.callback()
def _root() -> None:
    """Label acquisition sessions into datasets for pose training."""


def _progress(t0: float):
    def show(done: int, total: int, new: list, phase: str = "label") -> None:
        if phase == "shape":
            progress(f"  board shape: {done}/{total} views   ")
            if done == total:
                progress_done()
            return
        el = time.monotonic() - t0
        rate = len(new) / el if el > 0 and new else 0.0
        left = total - done
        eta = f" ETA {int(left / rate) // 60}m{int(left / rate) % 60:02d}s" if rate > 0 else ""
        rej = sum(r["status"] != "ok" for r in new)
        progress(f"  {done}/{total} frames ({100 * done / max(total, 1):.0f}%) {rate:.1f} frames/s"
                 f"{eta}, {rej} left out   ")
        if done == total:
            progress_done()

    return show


#: frames left out that ``label project`` lists on the console; the rest are counted, and all are in report.json
SHOWN_REASONS = 10


def _partial_session(folder: Path) -> str | None:
    """One line where ``folder``'s journal holds fewer frames than its plan (an acquisition stopped early), else
    None; a folder that is not a session is left to labeling's own error."""
    from xray6d.acquire.session import SessionReader
    from xray6d.errors import Xray6dError

    try:
        s = SessionReader.open(folder)
    except (Xray6dError, OSError):
        return None
    planned = s.meta.get("frames_planned")
    if not isinstance(planned, int) or len(s.frames) >= planned:
        return None
    return (f"{folder}: a partial session, {len(s.frames)} of {planned} planned frames journaled; labeling those "
            f"(acquire run --resume {folder} acquires the rest, and label project then adds them)")


def _kept(out: Path) -> str:
    """What an interrupted ``label project`` left and how it goes on."""
    from xray6d.acquire.session import read_journal
    from xray6d.labeling.project import JOURNAL

    root = out if out.exists() else out.with_name(out.name + ".partial")
    if not (root / JOURNAL).is_file():
        return f"nothing was labeled yet; {out} is not written"
    n = len(read_journal(root / JOURNAL))
    return (f"{n} frame(s) labeled so far are kept in {root}/ ({JOURNAL}); run the same command again to go on "
            f"from there")


@app.command(short_help="Label a session into a dataset.")
@exits_2_on_bad_input
def project(
    session: Path = typer.Argument(..., help="Session folder written by `acquire run`."),
    calib: Path = typer.Option(..., "--calib", help="Folder with camera.yaml and dome.yaml from `calibrate`, and "
                               "board.yaml from `calibrate board` where the print was measured."),
    out: Path = typer.Option(..., "--out", help="Dataset folder to write (built in OUT.partial/, then renamed). "
                             "Re-running on it labels only what is missing."),
    test: Optional[Path] = typer.Option(None, "--test", help="A second session whose frames become the test split."),
    board: Optional[Path] = typer.Option(None, "--board", help="Board YAML (or a bundled board's name) to use instead "
                                         "of CALIB/board.yaml (the print's scale as calibrate board measured it) "
                                         "or, without one, the lab's board file as it is (said as a warning)."),
    seed: int = typer.Option(0, help="Seed of the train/val split."),
    val: float = typer.Option(0.3, help="Fraction of frames in the val split (the paper's 70/30)."),
    jobs: int = typer.Option(0, help="Worker processes (0: one per CPU core)."),
    min_corners: int = typer.Option(20, help="Gate: ChArUco corners left after dropping those near the instrument."),
    max_rms: float = typer.Option(0.5, help="Gate: board reprojection RMS, px."),
    max_sigma: float = typer.Option(0.1, help="Gate: the label's predicted error (mm ADD, 1-sigma), with this "
                                    "frame's board view and the calibrations' uncertainties propagated; an "
                                    "unmeasured board's print is said once instead."),
    max_state_mm: float = typer.Option(20.0, help="Gate: board position vs the C-arm read-back's prediction, mm."),
    max_state_deg: float = typer.Option(3.0, help="Gate: board rotation vs the C-arm read-back's prediction, deg."),
    dicom: bool = typer.Option(True, "--dicom/--no-dicom", help="Write de-identified DICOM copies of the frames "
                               "(dicom/), which predict-pose and eval-pose read; --no-dicom leaves them out."),
    flat_board: bool = typer.Option(False, "--flat-board/--no-flat-board", help="Take the board as flat instead "
                                    "of estimating its shape from all the session's views (a board on a flat "
                                    "plate)."),
):
    """Label a session: the board pose from each optical frame, the chain to the X-ray frame, keypoints, masks.

    First the board's shape (a paper board is not flat) is estimated from all the session's views, then each frame
    is labeled with it. Writes OUT/: images/, dicom/ (de-identified), mask/, labels/, models/,
    train/val(/test).txt, dataset.yaml, yolov5_6d.yaml, bop/, report.json (per-frame quality, frames left out and
    why, where the board's print scale came from, the error against truth for simulated sessions), report.html (the
    same as a page to look at) and overlays/. Frames that fail a gate are listed and left out, never labeled
    wrongly.

    Examples:

        label project sessions/cube --calib calib --out data/cube

        label project sessions/screw --test sessions/screw-phantom --calib calib --out data/screw --jobs 2
    """
    from xray6d.labeling.board import Gates
    from xray6d.labeling.project import label_session

    if not 0 <= val < 1:
        raise typer.BadParameter("must be in [0, 1)", param_hint="--val")
    gates = Gates(min_corners=min_corners, max_rms_px=max_rms, max_sigma_mm=max_sigma, max_state_mm=max_state_mm,
                  max_state_deg=max_state_deg)
    if board is not None:
        from xray6d.resources import resolve

        board = resolve(board, "boards", "--board")
    partial = [_partial_session(s) for s in (session, test) if s is not None]
    for line in filter(None, partial):
        error_line(line, "warning")
    t0 = time.monotonic()
    try:
        res = label_session(session, calib, out, test_session=test, gates=gates, seed=seed, val_fraction=val,
                            jobs=jobs or None, board=board, dicom=dicom, board_shape=not flat_board,
                            progress=_progress(t0))
    except KeyboardInterrupt:
        error_line(_kept(out), "interrupted")
        raise typer.Exit(130) from None
    import json

    rep = json.loads((res.out / "report.json").read_text())
    c = rep["counts"]
    typer.echo(f"{res.out}: {c['labeled']} frames labeled, {c['rejected']} left out, "
               f"{c['acquisition_failed']} failed in acquisition ({res.new} labeled now, {res.elapsed_s:.1f} s)")
    shown = rep["rejected"] if len(rep["rejected"]) <= SHOWN_REASONS else rep["rejected"][:SHOWN_REASONS - 1]
    for r in shown:
        typer.echo(f"  left out {r['frame']}: {r['reason']}")
    if len(shown) < len(rep["rejected"]):
        typer.echo(f"  ... and {len(rep['rejected']) - len(shown)} more left out: every frame and its reason is "
                   f"in {res.out / 'report.json'} (\"rejected\")")
    for line in filter(None, partial):
        typer.echo(f"  {line}")
    b = rep.get("board", {})
    if b.get("source") == "nominal, unmeasured":
        error_line(f"the board's print scale is unmeasured: {res.out} is labeled with the lab's board file as it is. "
                   "A print is 0.1-0.5 % off its file, and the labels' depth as much (0.7 mm on the bundled lab); "
                   f"measure it with calibrate board (it writes {calib / 'board.yaml'}, which --calib then uses)",
                   "warning")
    else:
        typer.echo(f"  board: {b.get('source')} ({b.get('file')}), print scale {b['scale'][0]:.5f} x "
                   f"{b['scale'][1]:.5f}")
    x = rep.get("xray", {})
    if x.get("source") == "measured":
        (rx0, rx1), (ry0, ry1) = x["range_deg"]["rx"], x["range_deg"]["ry"]
        typer.echo(f"  X-ray geometry: measured per pose ({x.get('file')}), rx {rx0:.0f} to {rx1:.0f}, ry {ry0:.0f} "
                   f"to {ry1:.0f} deg")
    else:
        typer.echo(f"  X-ray geometry: each frame's header (no {calib / 'xray.yaml'}; a C-arm that flexes projects "
                   "pixels off it: calibrate xray measures it)")
    q = rep.get("quality", {})
    if "sigma_add_mm_median" in q:
        typer.echo(f"  predicted error (1 sigma): ADD median {q['sigma_add_mm_median']:.4f} mm, p90 "
                   f"{q['sigma_add_mm_p90']:.4f} mm; keypoints median {q['sigma_kp_px_median']:.3f} px; by source "
                   + ", ".join(f"{k} {v:.4f}" for k, v in q["sigma_add_mm_by_source_median"].items()) + " mm")
    if "truth_error" in rep:
        t = rep["truth_error"]
        typer.echo(f"  against truth: ADD median {t['add_mm_median']:.4f} mm, p99 {t['add_mm_p99']:.4f} mm, "
                   f"max {t['add_mm_max']:.4f} mm; keypoints median {t['kp_px_median']:.3f} px")
        if "within_1_sigma" in t:
            typer.echo("  truth within the labels' 1 / 2 sigma: " + ", ".join(
                f"{c} {100 * t['within_1_sigma'][c]:.0f}/{100 * t['within_2_sigma'][c]:.0f} %"
                for c in t["within_1_sigma"]))


# ------------------------------------------------------------------------------------------- sim-oracle

oracle_app = make_app("Datasets from the simulator's truth: drawn frames, a simulated session, or backgrounds.")


def _show(done: int, total: int) -> None:
    progress(f"  {done}/{total} frames   ")
    if done == total:
        progress_done()


@oracle_app.command()
@exits_2_on_bad_input
def oracle(
    out: Path = typer.Option(..., "--out", help="Dataset folder to write (or, with --backgrounds, the PNG folder)."),
    object: Optional[list[str]] = typer.Option(None, "--object", metavar="OBJECT",
                                               help="Instrument YAML or a bundled name (cube, "
                                               "screw); repeat for several classes. Draws poses in the src frame."),
    session: Optional[Path] = typer.Option(None, "--session", help="Label a simulated session from its truth/ "
                                           "instead of drawing poses."),
    test_session: Optional[Path] = typer.Option(None, "--test-session", help="With --session: a second simulated "
                                                "session whose frames become the test split (as label project "
                                                "--test does)."),
    backgrounds: int = typer.Option(0, "--backgrounds", metavar="N", help="Write N phantom-only 8-bit PNG "
                                    "backgrounds (for train-pose --backgrounds) into --out instead."),
    frames: int = typer.Option(200, "--frames", help="Drawn frames (train and val)."),
    test_frames: int = typer.Option(0, "--test-frames", help="Extra drawn frames with the spine phantom behind the "
                                    "object, as the test split."),
    size: tuple[int, int] = typer.Option((960, 742), "--size", metavar="W H", help="Image size of drawn frames, px."),
    fov: tuple[float, float] = typer.Option((250.0, 400.0), "--fov", metavar="MIN MAX",
                                            help="Range of the diagonal field of view, mm."),
    depth: tuple[float, float] = typer.Option((600.0, 800.0), "--depth", metavar="MIN MAX",
                                              help="Range of the object's distance from the source, mm."),
    phantom_fraction: float = typer.Option(0.0, "--phantom-fraction", help="Share of train/val frames drawn with "
                                           "the spine phantom behind the object."),
    seed: int = typer.Option(0, "--seed", help="Seed of the draw and of the train/val split."),
    dicom: bool = typer.Option(False, "--dicom/--no-dicom", help="Also write drawn frames as DICOM XA (dicom/)."),
) -> None:
    """Write a dataset of exact labels from the simulator's truth.

    Examples:

        sim-oracle --object cube --frames 600 --dicom --out data/cube-sim

        sim-oracle --session sessions/screw --test-session sessions/screw-phantom --out data/screw-oracle

        sim-oracle --backgrounds 40 --out backgrounds/phantom
    """
    if session is not None:
        from xray6d.labeling.oracle import dataset_from_session

        path = dataset_from_session(session, out, seed=seed, progress=_show, test_session=test_session)
        typer.echo(f"{path}/dataset.yaml")
        return
    # Drawn frames and backgrounds are rendered: only they need the simulator.
    from xray6d.hardware.sim.oracle import SimGeometry, make_sim_dataset, render_backgrounds

    geo = SimGeometry(image_size=tuple(size), fov_mm=tuple(fov), depth_mm=tuple(depth),
                      phantom_fraction=phantom_fraction)
    if backgrounds:
        typer.echo(render_backgrounds(out, backgrounds, geo, seed))
        return
    if not object:
        raise typer.BadParameter("give --object (or --session S, or --backgrounds N)", param_hint="--object")
    path = make_sim_dataset(out, object, frames, geo, seed, test_frames=test_frames, dicom=dicom, progress=_show)
    typer.echo(f"{path}/dataset.yaml")


def oracle_main() -> None:
    """``sim-oracle``."""
    run_app(oracle_app)


def main() -> None:
    run_app(app)


if __name__ == "__main__":
    main()
