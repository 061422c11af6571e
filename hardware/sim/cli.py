"""``carm-sim``: the simulated C-arm lab from the command line."""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Optional

import cv2
import numpy as np
import typer
from pydicom.uid import generate_uid

from xray6d.atomic import write_bytes_atomic
from xray6d.cli_errors import exits_2_on_bad_input, make_app, run_app
from xray6d.errors import Xray6dError
from xray6d.calibration.frames import Pose, make_transform
from xray6d.calibration.instrument import load_instrument
from xray6d.hardware.sim.dicom import UID_PREFIX, build_xa_dataset, write_atomic
from xray6d.hardware.sim.lab import Placement, SimulatedLab
from xray6d.calibration.placement import SIDES, resting_on_board
from xray6d.hardware.sim.scenes import random_state

app = make_app("The simulated C-arm, table, detector camera and modality of xray6d.", no_args_is_help=True)


@app.callback()
def _root() -> None:
    """The simulated C-arm, table, detector camera and modality of xray6d."""


def _json(obj) -> bytes:
    return (json.dumps(obj, indent=1) + "\n").encode()


@app.command(short_help="Render simulated frames with their truth.")
@exits_2_on_bad_input
def render(
    lab: Path = typer.Option(Path("default.yaml"), help="Lab fixture (C-arm, camera, board, knobs): a file or a "
                             "bundled lab's name."),
    object: Path = typer.Option(Path("cube.yaml"), "--object", help="Instrument model YAML, or a bundled "
                                "instrument's name (cube, screw, screw_ti)."),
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

    Examples:

        carm-sim render --frames 8 --out renders/cube

        carm-sim render --object screw --side +x --phantom --noiseless --out renders/screw
    """
    if side is not None and side not in SIDES:
        raise Xray6dError(f"--side: {side!r} is not one of {', '.join(SIDES)}")
    from xray6d.resources import resolve

    lab, object = resolve(lab, "labs", "--lab"), resolve(object, "objects", "--object")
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
                                 "T_board_from_obj": [placement.T_board_from_obj.matrix.tolist()]}
            write_bytes_atomic(out / "truth" / f"{frame_id}.json", _json(truth))
    typer.echo(f"wrote {frames} frames of '{instrument.name}' to {out}/: optical/*.png (grayscale "
               f"{sim.camera.image_size[0]}x{sim.camera.image_size[1]}), xray/*.dcm (XA, "
               f"{sim.carm.image_size_px[0]}x{sim.carm.image_size_px[1]}, 12-bit), truth/rig.json, truth/*.json")


def _host_port(text: str, option: str) -> tuple[str, int]:
    host, sep, port = text.rpartition(":")
    if not sep or not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise Xray6dError(f"{option}: {text!r} is not HOST:PORT (e.g. 127.0.0.1:11112)")
    return host, int(port)


@app.command(short_help="Serve the simulated rig on the wire.")
@exits_2_on_bad_input
def serve(
    port: int = typer.Option(5025, min=0, max=65535, help="TCP port of the line protocol (0: a free one, printed)."),
    host: str = typer.Option("127.0.0.1", help="Address to bind. Loopback unless another is asked for explicitly."),
    lab: Path = typer.Option(Path("default.yaml"), help="Lab fixture (C-arm, camera, board, knobs): a file or a "
                             "bundled lab's name."),
    dicom_dest: Optional[str] = typer.Option(None, help="HOST:PORT of the storage SCP that receives each exposure "
                                                        "by C-STORE."),
    called_ae: str = typer.Option("XRAY6D", help="AE title of that storage SCP."),
    faults: Optional[Path] = typer.Option(None, help="Fault injection YAML (the docs' page 'The device wire "
                                                     "protocol', section on faults)."),
    time_scale: float = typer.Option(1.0, min=0.0, help="Wall seconds per second of modelled motion (0: instant)."),
    seed: int = typer.Option(0, help="Seed of positioning errors, encoder and image noise."),
    noiseless: bool = typer.Option(False, help="Turn every noise and error knob to zero."),
    pty: bool = typer.Option(False, help="Also serve on a pseudo-terminal (a serial port); its path is printed."),
    place_root: Optional[list[Path]] = typer.Option(None, "--place-root", help="Folder whose instrument YAML files "
                                                    "SIM:PLACE may open (repeatable); the bundled fixtures are "
                                                    "always allowed."),
    max_connections: int = typer.Option(32, min=1, help="Connections served at once; more are refused."),
    idle_timeout: float = typer.Option(600.0, min=0.1, help="Seconds of silence after which a connection is "
                                                            "closed."),
    reclaim_after: float = typer.Option(10.0, min=0.0, help="When all connections are taken, a new one takes the "
                                                            "slot of the one silent longest, if silent for this "
                                                            "many seconds; else it is refused."),
):
    """Run the simulated C-arm, table, camera and modality as a separate process speaking the line protocol.

    Prints one line per endpoint ("listening on socket://HOST:PORT", "serial on /dev/pts/N"), then serves until
    SIGTERM or Ctrl-C, when it stops motion, sends the images still queued and exits 0. The protocol, the optical
    frame channel (CAM:GRAB?) and the faults file are specified in the docs' page "The device wire protocol".

    Examples:

        carm-sim serve --port 5025

        carm-sim serve --port 0 --pty --time-scale 0 --faults faults.yaml
    """
    import signal
    import threading

    from xray6d.hardware.sim.cstore import CStoreSender
    from xray6d.hardware.sim.device import SimRig
    from xray6d.hardware.sim.faults import FaultInjector, load_faults
    from xray6d.hardware.sim.server import ProtocolServer

    spec = load_faults(faults) if faults is not None else None
    dest = _host_port(dicom_dest, "--dicom-dest") if dicom_dest else None
    from xray6d.resources import resolve

    lab = resolve(lab, "labs", "--lab")
    sim_lab = SimulatedLab.from_file(lab)
    if noiseless:
        sim_lab = SimulatedLab.from_file(lab, knobs=sim_lab.knobs.noiseless())
    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.set())
    sim = SimRig(sim_lab, seed=seed, time_scale=time_scale)
    sender = CStoreSender(*dest, called_ae=called_ae) if dest else None
    from xray6d.resources import bundle_root

    server = ProtocolServer(sim, FaultInjector(spec), sender, place_roots=[bundle_root(), *(place_root or [])],
                            max_connections=max_connections, idle_timeout_s=idle_timeout,
                            reclaim_after_s=reclaim_after)
    try:
        bound = server.serve_tcp(host, port)
    except OSError as exc:
        raise Xray6dError(f"--port: cannot listen on {host}:{port}: {exc.strerror}") from None
    if host not in ("127.0.0.1", "localhost", "::1"):
        typer.echo(f"warning: serving on {host}, reachable from other machines", err=True)
    typer.echo(f"listening on socket://{bound[0]}:{bound[1]}")
    if pty:
        typer.echo(f"serial on {server.serve_pty()}")
    sys.stdout.flush()
    try:
        while not stop.wait(0.2):
            pass
    finally:
        sim.stop()
        server.shutdown()
    counts = {k: v for k, v in server.faults.counts.items() if v}
    typer.echo(f"served {server.lines_received} lines, {len(sim.exposures)} exposures"
               + (f", {sender.sent} sent by C-STORE, {sender.dropped} dropped" if sender else "")
               + (f"; faults injected: {counts}" if counts else ""), err=True)


def main() -> None:
    run_app(app)


if __name__ == "__main__":
    main()
