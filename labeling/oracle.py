"""The truth oracle's labeling (the ``sim-oracle`` command is in :mod:`xray6d.labeling.cli`).

A simulated session's frames as acquired, labeled from its ``truth/`` (``T_src_from_obj`` and K per frame) instead
of from the board: the labels a ``label project`` dataset of the same session is measured against. Drawn frames
(poses straight in the ``src`` frame, no session) and phantom-only backgrounds come from the simulator's renderer,
:mod:`xray6d.hardware.sim.oracle`, imported only where ``sim-oracle`` asks for them.

Both write through :mod:`xray6d.dataset`. No production path imports this module: ``truth/`` is the simulator's,
and a real session has none.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from xray6d.acquire.session import SessionReader
from xray6d.errors import ConfigError
from xray6d.calibration.instrument import load_instrument
from xray6d.calibration.dicomfile import read_xray_frame
from xray6d.config import yaml_load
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
                # The truth's K, not the header's: they differ where the simulated C-arm flexes (carm.flex_mm).
                K = np.array(truth["K_xray"])
                placed = [(0, np.array(T)) for T in truth["T_src_from_obj"]]
                name = ("test-" if k else "") + rec["frame"]
                writer.add(name, frame.stored, K, xray.pixel_spacing_mm, placed,
                           instance_mask([instrument], placed, K, xray.image_size),
                           bits_stored=frame.bits_stored, dicom=frame.dataset)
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
    """``camera.yaml``, ``dome.yaml`` and ``board.yaml`` (the print's true scale) written into ``folder`` from a
    simulated session's ``truth/rig.json``, or the first two copied from the folders ``camera_from`` /
    ``dome_from`` (to swap one calibration for truth at a time): the calibrations a ``label project`` of the session
    would use if calibration made no error. Returns ``folder``."""
    import shutil

    import yaml

    session, folder = Path(session), Path(folder)
    rig = json.loads((session / "truth" / "rig.json").read_text())
    folder.mkdir(parents=True, exist_ok=True)
    cam = {"K": rig["camera"]["K"], "dist": rig["camera"]["dist"], "image_size": rig["camera"]["image_size"],
           "rms_px": 0.0, **({"model": "fisheye"} if rig["camera"].get("lens") == "fisheye" else {})}
    (folder / "camera.yaml").write_text(yaml.safe_dump(cam))
    (folder / "dome.yaml").write_text(yaml.safe_dump({"T_det_from_cam": rig["T_det_from_cam"], "residual_mm": 0.0,
                                                       "rms_px": 0.0}))
    plan = yaml_load((session / "plan.yaml").read_text())
    from xray6d.calibration.lab import load_lab

    board = load_lab(plan["lab"]).board.model_dump()
    sx, sy = rig.get("board_print_scale", [1.0, 1.0])
    board.update(scale_x=sx, scale_y=sy, measured={"by": "the simulator's truth"})
    (folder / "board.yaml").write_text(yaml.safe_dump(board))
    if camera_from is not None:
        shutil.copy(Path(camera_from) / "camera.yaml", folder / "camera.yaml")
    if dome_from is not None:
        shutil.copy(Path(dome_from) / "dome.yaml", folder / "dome.yaml")
    return folder
