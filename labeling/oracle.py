"""The truth oracle's labeling, and the ``sim-oracle`` command.

A simulated session's frames as acquired, labeled from its ``truth/`` (``T_src_from_obj`` and K per frame) instead
of from the board: the labels a ``label project`` dataset of the same session is measured against. Drawn frames
(poses straight in the ``src`` frame, no session) and phantom-only backgrounds come from the simulator's renderer,
:mod:`xray6d.hardware.sim.oracle`, imported only where ``sim-oracle`` asks for them.

Both write through :mod:`xray6d.dataset`. No production path imports this module: ``truth/`` is the simulator's,
and a real session has none.

    sim-oracle --object cube --frames 200 --dicom --out data/cube-sim
    sim-oracle --session SESSION --out data/cube-truth
    sim-oracle --backgrounds 40 --out backgrounds/phantom
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Optional

import numpy as np
import typer

from xray6d.acquire.session import SessionReader
from xray6d.cli_errors import exits_2_on_bad_input, progress as show_progress, progress_done, run_app
from xray6d.errors import ConfigError
from xray6d.calibration.instrument import load_instrument
from xray6d.calibration.dicomfile import read_xray_frame
from xray6d.dataset.splits import split_frames
from xray6d.dataset.writer import DatasetWriter, instance_mask


def dataset_from_session(session: str | Path, out: str | Path, val_fraction: float = 0.3, seed: int = 0,
                         progress=None, test_session: str | Path | None = None) -> Path:
    """A dataset labeled from a simulated session's truth: the DICOM frames as acquired, ``T_src_from_obj`` and K
    from ``truth/``. It is the oracle a `label project` dataset of the same session is measured against.

    ``test_session``: a second simulated session (of the same instrument) whose frames, named ``test-<frame>`` as
    ``label project --test`` names them, become the test split; ``session``'s frames are split into train and val.
    Raises :class:`ConfigError` for a session without ``truth/`` or a test session of another instrument.
    """
    readers = [SessionReader.open(session)] + ([SessionReader.open(test_session)] if test_session else [])
    oks = []
    for folder, reader in zip((session, test_session), readers):
        ok = [r for r in reader.frames if r["status"] == "ok"]
        if not ok or "truth" not in ok[0]["files"]:
            raise ConfigError(f"{folder}: no ok frames with truth/ (only simulated sessions have truth)")
        oks.append(ok)
    instrument = load_instrument(readers[0].plan["object"])
    if test_session and load_instrument(readers[1].plan["object"]).name != instrument.name:
        raise ConfigError(f"{test_session}: its plan's object is not {instrument.name}, the session's; a test split "
                          "must show the same instrument")
    writer = DatasetWriter(out, [instrument], channels=1)
    names: list[list[str]] = [[], []]
    total, n = sum(len(ok) for ok in oks), 0
    with writer:
        for k, (reader, ok) in enumerate(zip(readers, oks)):
            for rec in ok:
                truth = json.loads(reader.path(rec, "truth").read_text())
                frame = read_xray_frame(reader.path(rec, "xray"))
                xray = frame.xray
                if not np.allclose(xray.K, truth["K_xray"], rtol=1e-9, atol=1e-9):
                    raise ConfigError(f"{rec['frame']}: the DICOM header's K differs from the truth K")
                placed = [(0, np.array(T)) for T in truth["T_src_from_obj"]]
                name = ("test-" if k else "") + rec["frame"]
                writer.add(name, frame.stored, xray.K, xray.pixel_spacing_mm, placed, bits_stored=frame.bits_stored,
                           mask=
                           instance_mask([instrument], placed, xray.K, xray.image_size), dicom=frame.dataset)
                names[k].append(name)
                n += 1
                if progress:
                    progress(n, total)
        splits = split_frames(names[0], seed, val_fraction)
        if names[1]:
            splits["test"] = names[1]
        return writer.finish(splits)


def truth_calibration(session: str | Path, folder: str | Path, camera_from: Path | None = None,
                      dome_from: Path | None = None) -> Path:
    """``camera.yaml`` and ``dome.yaml`` written into ``folder`` from a simulated session's ``truth/rig.json``, or
    copied from the folders ``camera_from`` / ``dome_from`` (to swap one calibration for truth at a time): the
    calibrations a ``label project`` of the session would use if calibration made no error. Returns ``folder``."""
    import shutil

    import yaml

    session, folder = Path(session), Path(folder)
    rig = json.loads((session / "truth" / "rig.json").read_text())
    folder.mkdir(parents=True, exist_ok=True)
    cam = {"K": rig["camera"]["K"], "dist": rig["camera"]["dist"], "image_size": rig["camera"]["image_size"],
           "rms_px": 0.0}
    (folder / "camera.yaml").write_text(yaml.safe_dump(cam))
    (folder / "dome.yaml").write_text(yaml.safe_dump({"T_det_from_cam": rig["T_det_from_cam"], "residual_mm": 0.0,
                                                       "rms_px": 0.0}))
    if camera_from is not None:
        shutil.copy(Path(camera_from) / "camera.yaml", folder / "camera.yaml")
    if dome_from is not None:
        shutil.copy(Path(dome_from) / "dome.yaml", folder / "dome.yaml")
    return folder


app = typer.Typer(add_completion=False, pretty_exceptions_enable=False,
                  help="Datasets from the simulator's truth: drawn frames, a simulated session, or backgrounds.")


def _show(done: int, total: int) -> None:
    show_progress(f"  {done}/{total} frames   ")
    if done == total:
        progress_done()


@app.command()
@exits_2_on_bad_input
def oracle(
    out: Path = typer.Option(..., "--out", help="Dataset folder to write (or, with --backgrounds, the PNG folder)."),
    object: Optional[list[str]] = typer.Option(None, "--object", help="Instrument YAML or a bundled name (cube, "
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


def main() -> None:
    run_app(app)


if __name__ == "__main__":
    main()
