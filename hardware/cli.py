"""``carm-sim``: the simulated C-arm lab from the command line."""

from __future__ import annotations

import functools
import json
import sys
from pathlib import Path
from typing import Optional

import cv2
import numpy as np
import typer
from pydicom.uid import generate_uid

from calibration.atomic import write_bytes_atomic
from calibration.errors import Xray6dError
from calibration.frames import Pose, make_transform
from calibration.instrument import load_instrument
from hardware.sim.dicom import UID_PREFIX, build_xa_dataset, write_atomic
from hardware.sim.lab import Placement, SimulatedLab
from hardware.sim.scenes import SIDES, random_state, resting_on_board

app = typer.Typer(add_completion=False, no_args_is_help=True, pretty_exceptions_enable=False,
                  help="The simulated C-arm, table, detector camera and modality of xray6d.")


@app.callback()
def _root() -> None:
    """The simulated C-arm, table, detector camera and modality of xray6d."""


def exits_2_on_bad_input(fn):
    """Report a :class:`Xray6dError` as one line on stderr and exit with code 2, as every command must."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        try:
            return fn(*args, **kwargs)
        except Xray6dError as exc:
            typer.echo(f"error: {exc}", err=True)
            raise typer.Exit(2) from None

    return wrapper


def _json(obj) -> bytes:
    return (json.dumps(obj, indent=1) + "\n").encode()


@app.command()
@exits_2_on_bad_input
def render(
    lab: Path = typer.Option(Path("fixtures/lab/default.yaml"), help="Lab fixture: C-arm, camera, board, knobs."),
    object: Path = typer.Option(Path("fixtures/objects/cube.yaml"), "--object", help="Instrument model YAML."),
    frames: int = typer.Option(4, min=1, help="Number of frames to render."),
    seed: int = typer.Option(0, help="Seed of the random states, placements and noise."),
    out: Path = typer.Option(..., help="Output folder (must be new or empty)."),
    side: Optional[str] = typer.Option(None, help=f"Side up, one of {', '.join(SIDES)}; random when omitted."),
    phantom: bool = typer.Option(False, help="Add the procedural spine phantom under the board (X-ray only)."),
    noiseless: bool = typer.Option(False, help="Turn every noise and error knob to zero."),
):
    """Render simulated frames: optical/<id>.png, xray/<id>.dcm (DICOM XA) and truth/ (rig.json, <id>.json).

    States are drawn uniformly from the paper's cube protocol (rotations within ±45°, SID and FOV over the C-arm's
    ranges, table ±40 mm), with the instrument resting on the board's centre.
    """
    if side is not None and side not in SIDES:
        raise Xray6dError(f"--side: {side!r} is not one of {', '.join(SIDES)}")
    sim = SimulatedLab.from_file(lab)
    if noiseless:
        sim = SimulatedLab.from_file(lab, knobs=sim.knobs.noiseless())
    instrument = load_instrument(object)
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise Xray6dError(f"{out}: output folder exists and is not empty; choose a new folder")
    rng = np.random.default_rng(seed)
    for sub in ("optical", "xray", "truth"):
        (out / sub).mkdir(parents=True, exist_ok=True)
    write_bytes_atomic(out / "truth" / "rig.json", _json(sim.rig_truth()))
    study, series = generate_uid(prefix=UID_PREFIX), generate_uid(prefix=UID_PREFIX)
    T_board_from_phantom = None
    if phantom:
        w, h = sim.board.size_mm
        T_board_from_phantom = Pose(make_transform(np.diag([1.0, -1.0, -1.0]), [w / 2, h / 2, 1.0]), "board", "phantom")
    with typer.progressbar(range(frames), label="rendering", file=sys.stderr) as bar:
        for i in bar:
            frame_id = f"{i:06d}"
            s = side or list(SIDES)[int(rng.integers(len(SIDES)))]
            placement = Placement(instrument, resting_on_board(instrument, sim.board, s, rng.uniform(-180, 180)))
            f = sim.frame(random_state(sim.carm, rng), [placement], rng, phantom=T_board_from_phantom)
            ok, png = cv2.imencode(".png", f.optical)
            write_bytes_atomic(out / "optical" / f"{frame_id}.png", png.tobytes())
            ds = build_xa_dataset(f.xray_pixels, f.xray, f.reported.to_dict(),
                                  source_isocenter_mm=sim.carm.source_isocenter_mm, study_uid=study,
                                  series_uid=series, instance_number=i + 1)
            write_atomic(ds, out / "xray" / f"{frame_id}.dcm")
            truth = f.truth() | {"frame": frame_id, "object": instrument.name, "side_up": s,
                                 "T_board_from_obj": placement.T_board_from_obj.matrix.tolist()}
            write_bytes_atomic(out / "truth" / f"{frame_id}.json", _json(truth))
    typer.echo(f"wrote {frames} frames of '{instrument.name}' to {out}/: optical/*.png (grayscale "
               f"{sim.camera.image_size[0]}x{sim.camera.image_size[1]}), xray/*.dcm (XA, "
               f"{sim.carm.image_size_px[0]}x{sim.carm.image_size_px[1]}, 12-bit), truth/rig.json, truth/*.json")


def main() -> None:
    app()


if __name__ == "__main__":
    main()
