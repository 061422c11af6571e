"""The truth oracle: datasets in the DESIGN §8 format straight from the simulator's X-ray renderer and its truth.

Their labels are exact, so whatever error a model trained on them shows is model error, and a ``label project``
dataset of a simulated session is measured against the oracle's labels of the same session. Two sources:

* ``--session S``: a simulated session's frames as acquired, labeled from ``truth/``;
* drawn frames: poses straight in the ``src`` frame (random rotation, depth, lateral offset that keeps the object in
  view) with SID and FOV drawn per frame, so K varies frame to frame as in a C-arm run. The DICOM headers are the
  simulated C-arm's (its source-isocentre distance, the rest angles; the object, not the C-arm, is turned).

No production code imports this module; it is the simulator's, as ``truth/`` is.

    sim-oracle --object cube --frames 200 --dicom --out data/cube-sim
    sim-oracle --session SESSION --out data/cube-truth
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from calibration.carm import load_carm
from calibration.frames import Pose, make_transform
from calibration.instrument import load_instrument
from calibration.raster import silhouette as _silhouette
from calibration.resources import bundle_root, resolve
from calibration.xray import XrayProjection
from hardware.sim.dicom import build_xa_dataset, representable
from hardware.sim.knobs import load_knobs
from hardware.sim.phantom import spine_phantom
from hardware.sim.xray import Body, expose, line_integral_tiles
from labeling.labels import project_keypoints
from labeling.splits import split_frames
from labeling.images import xray_to_8bit
from labeling.writer import DatasetWriter, outer_meshes

DEFAULT_KNOBS = bundle_root() / "sim" / "default.yaml"
DEFAULT_CARM = bundle_root() / "carm" / "generic_ceiling.yaml"


@dataclass(frozen=True)
class SimGeometry:
    """Ranges of the draw. Lengths mm; ``image_size`` (w, h) pixels; ``margin`` keeps keypoints this fraction of
    the image inside its border."""

    image_size: tuple[int, int] = (960, 742)
    sid_mm: tuple[float, float] = (900.0, 1200.0)
    fov_mm: tuple[float, float] = (250.0, 400.0)
    depth_mm: tuple[float, float] = (600.0, 800.0)
    margin: float = 0.1
    phantom_fraction: float = 0.0
    #: None: any orientation; else rotations within this angle (deg) of a fixed one (a one-side-up protocol)
    max_rotation_deg: float | None = None


def _bodies(instrument) -> list[Body]:
    return [Body(p.mesh.vertices, p.mesh.faces, p.mu_effective_per_mm) for p in instrument.parts]


def draw_frame(instrument, geo: SimGeometry, rng: np.random.Generator) -> tuple[XrayProjection, np.ndarray]:
    """One projection model and ``T_src_from_obj`` (4, 4) mm with all 9 keypoints inside the margin."""
    w, h = geo.image_size
    kp = instrument.keypoints
    for _ in range(1000):
        # Rounded as the DICOM header holds it, so that header K, label K and rendering agree to the bit.
        xray = representable(XrayProjection.from_fov(rng.uniform(*geo.sid_mm), rng.uniform(*geo.fov_mm),
                                                     geo.image_size))
        z = rng.uniform(*geo.depth_mm)
        K = xray.K
        u, v = rng.uniform(geo.margin * w, (1 - geo.margin) * w), rng.uniform(geo.margin * h, (1 - geo.margin) * h)
        t = np.array([(u - K[0, 2]) / K[0, 0] * z, (v - K[1, 2]) / K[1, 1] * z, z])
        if geo.max_rotation_deg is None:
            R = Rotation.random(random_state=rng)
        else:
            axis = rng.normal(size=3)
            angle = np.deg2rad(geo.max_rotation_deg) * rng.uniform() ** (1 / 3)  # uniform in the ball of rotations
            R = Rotation.from_rotvec(axis / np.linalg.norm(axis) * angle) * Rotation.from_euler("xyz", [20, 30, 10],
                                                                                                  degrees=True)
        T = make_transform(R.as_matrix(), t)
        uv = project_keypoints(K, T, kp)
        lo, hi = np.array([geo.margin * w, geo.margin * h]), np.array([(1 - geo.margin) * w, (1 - geo.margin) * h])
        if np.all(uv >= lo) and np.all(uv <= hi):
            return xray, T
    raise ValueError("cannot place the object inside the image with these ranges; widen fov_mm or depth_mm")


def _object_tiles(instruments, placed: list[tuple[int, np.ndarray]], xray: XrayProjection) -> list[list]:
    """Path-length tiles per placed object, rasterised once for both the exposure and the mask."""
    return [line_integral_tiles([(Pose(T, "src", "obj"), b) for b in _bodies(instruments[c])], xray)
            for c, T in placed]


def silhouette(instruments, placed: list[tuple[int, np.ndarray]], xray: XrayProjection) -> np.ndarray:
    """The true mask (h, w) uint8: ``k + 1`` where a ray passes through object ``k`` (path length > 0)."""
    w, h = xray.image_size
    mask = np.zeros((h, w), np.uint8)
    for k, (c, T) in enumerate(placed):
        _silhouette(outer_meshes(instruments[c]), T, xray.K, xray.image_size, k + 1, mask)
    return mask


def render_frame(instruments, placed: list[tuple[int, np.ndarray]], xray: XrayProjection, knobs,
                 rng: np.random.Generator, phantom: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Stored pixels (h, w) uint16 and the mask (h, w) uint8 (:func:`silhouette`)."""
    tiles = [t for obj in _object_tiles(instruments, placed, xray) for t in obj]
    if phantom is not None:
        tiles += line_integral_tiles([(Pose(phantom, "src", "phantom"), b) for b in spine_phantom()], xray)
    return expose(tiles, xray.image_size, knobs.xray, rng), silhouette(instruments, placed, xray)


def _phantom_pose(geo: SimGeometry, rng: np.random.Generator) -> np.ndarray:
    # The slab (phantom z up, its body below z = 0) is turned to face the source and put beyond the instrument,
    # as the patient lies under the screw on the table.
    spin = rng.uniform(0, 2 * np.pi)
    R = np.diag([1.0, -1.0, -1.0]) @ np.array([[np.cos(spin), -np.sin(spin), 0], [np.sin(spin), np.cos(spin), 0],
                                               [0, 0, 1]])
    return make_transform(R, [rng.uniform(-40, 40), rng.uniform(-40, 40), geo.depth_mm[1] + 20])


def make_sim_dataset(out: str | Path, objects: list[str | Path], frames: int, geo: SimGeometry = SimGeometry(),
                     seed: int = 0, knobs_path: str | Path = DEFAULT_KNOBS,
                     val_fraction: float = 0.3, test_frames: int = 0, dicom: bool = False, progress=None) -> Path:
    """Write a dataset of ``frames`` single-object frames (class cycles through ``objects``) to ``out``.

    ``test_frames`` more frames go to a ``test`` split drawn with the phantom behind the object; ``dicom`` also
    writes each frame as DICOM XA (``dicom/``), whose header geometry gives the same K as the label.
    """
    instruments = [load_instrument(resolve(p, "objects", "--object")) for p in objects]
    knobs = load_knobs(knobs_path)
    rng = np.random.default_rng(seed)
    writer = DatasetWriter(out, instruments, channels=1)
    from pydicom.uid import generate_uid

    study, series = generate_uid(), generate_uid()
    source_iso = load_carm(DEFAULT_CARM).source_isocenter_mm
    with writer:
        names, test = [], []
        for i in range(frames + test_frames):
            c = i % len(instruments)
            xray, T = draw_frame(instruments[c], geo, rng)
            is_test = i >= frames
            phantom = _phantom_pose(geo, rng) if (is_test or rng.random() < geo.phantom_fraction) else None
            pixels, mask = render_frame(instruments, [(c, T)], xray, knobs, rng, phantom)
            name = f"sim-{i:05d}"
            ds = None
            if dicom:
                reported = {"rx": 0.0, "ry": 0.0, "rz": 0.0, "tx": 0.0, "ty": 0.0, "tz": 0.0,
                            "fov": xray.fov_diagonal_mm}
                ds = build_xa_dataset(pixels, xray, reported, source_isocenter_mm=source_iso,
                                      study_uid=study, series_uid=series, instance_number=i + 1)
            writer.add(name, pixels, xray.K, xray.pixel_spacing_mm, [(c, T)], mask, dicom=ds)
            (test if is_test else names).append(name)
            if progress:
                progress(i + 1, frames + test_frames)
        splits = split_frames(names, seed + 1, val_fraction)
        if test:
            splits["test"] = test
        return writer.finish(splits)


def dataset_from_session(session: str | Path, out: str | Path, val_fraction: float = 0.3, seed: int = 0,
                         progress=None, test_session: str | Path | None = None) -> Path:
    """A dataset labeled from a simulated session's truth: the DICOM frames as acquired, ``T_src_from_obj`` and K
    from ``truth/``. It is the oracle a `label project` dataset of the same session is measured against.

    ``test_session``: a second simulated session (of the same instrument) whose frames, named ``test-<frame>`` as
    ``label project --test`` names them, become the test split; ``session``'s frames are split into train and val.
    """
    import json

    import pydicom

    from acquire.session import SessionReader
    from calibration.xray import xray_from_dicom

    readers = [SessionReader.open(session)] + ([SessionReader.open(test_session)] if test_session else [])
    oks = []
    for folder, reader in zip((session, test_session), readers):
        ok = [r for r in reader.frames if r["status"] == "ok"]
        if not ok or "truth" not in ok[0]["files"]:
            raise ValueError(f"{folder}: no ok frames with truth/ (only simulated sessions have truth)")
        oks.append(ok)
    instrument = load_instrument(readers[0].plan["object"])
    if test_session and load_instrument(readers[1].plan["object"]).name != instrument.name:
        raise ValueError(f"{test_session}: its plan's object is not {instrument.name}, the session's; a test split "
                         "must show the same instrument")
    writer = DatasetWriter(out, [instrument], channels=1)
    names: list[list[str]] = [[], []]
    total, n = sum(len(ok) for ok in oks), 0
    with writer:
        for k, (reader, ok) in enumerate(zip(readers, oks)):
            for rec in ok:
                truth = json.loads(reader.path(rec, "truth").read_text())
                ds = pydicom.dcmread(reader.path(rec, "xray"))
                xray = xray_from_dicom(ds, reader.path(rec, "xray"))
                if not np.allclose(xray.K, truth["K_xray"], rtol=1e-9, atol=1e-9):
                    raise ValueError(f"{rec['frame']}: the DICOM header's K differs from the truth K")
                placed = [(0, np.array(T)) for T in truth["T_src_from_obj"]]
                name = ("test-" if k else "") + rec["frame"]
                writer.add(name, ds.pixel_array, xray.K, xray.pixel_spacing_mm, placed,
                           silhouette([instrument], placed, xray), dicom=ds)
                names[k].append(name)
                n += 1
                if progress:
                    progress(n, total)
        splits = split_frames(names[0], seed, val_fraction)
        if names[1]:
            splits["test"] = names[1]
        return writer.finish(splits)


def render_backgrounds(out: str | Path, count: int, geo: SimGeometry = SimGeometry(), seed: int = 0,
                       knobs_path: str | Path = DEFAULT_KNOBS) -> Path:
    """``count`` 8-bit PNG X-ray backgrounds (the spine phantom, no instrument) for background replacement."""
    import cv2

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    knobs = load_knobs(knobs_path)
    rng = np.random.default_rng(seed)
    for i in range(count):
        xray = XrayProjection.from_fov(rng.uniform(*geo.sid_mm), rng.uniform(*geo.fov_mm), geo.image_size)
        pixels, _ = render_frame([], [], xray, knobs, rng, _phantom_pose(geo, rng))
        cv2.imwrite(str(out / f"bg-{i:04d}.png"), xray_to_8bit(pixels))
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="sim-oracle", description=__doc__.split("\n\n")[0])
    ap.add_argument("--object", action="append", help="instrument YAML or a bundled name (cube, screw); repeat for "
                    "several classes")
    ap.add_argument("--session", help="label a simulated session from its truth/ instead of drawing poses")
    ap.add_argument("--test-session", help="with --session: a second simulated session whose frames become the test "
                    "split (as label project --test)")
    ap.add_argument("--backgrounds", type=int, default=0, metavar="N",
                    help="write N phantom-only backgrounds (for train-pose --backgrounds) into --out instead")
    ap.add_argument("--frames", type=int, default=200)
    ap.add_argument("--test-frames", type=int, default=0, help="extra frames with the phantom, as the test split")
    ap.add_argument("--out", required=True)
    ap.add_argument("--size", type=int, nargs=2, default=[960, 742], metavar=("W", "H"))
    ap.add_argument("--fov", type=float, nargs=2, default=[250.0, 400.0], metavar=("MIN", "MAX"))
    ap.add_argument("--depth", type=float, nargs=2, default=[600.0, 800.0], metavar=("MIN", "MAX"))
    ap.add_argument("--phantom-fraction", type=float, default=0.0)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--dicom", action="store_true", help="also write the frames as DICOM XA (dicom/)")
    a = ap.parse_args(argv)

    def show(i, n):
        print(f"\r{i}/{n} frames", end="", file=sys.stderr, flush=True)

    geo = SimGeometry(image_size=tuple(a.size), fov_mm=tuple(a.fov), depth_mm=tuple(a.depth),
                      phantom_fraction=a.phantom_fraction)
    if a.backgrounds:
        print(render_backgrounds(a.out, a.backgrounds, geo, a.seed), file=sys.stderr)
        return 0
    if a.session:
        out = dataset_from_session(a.session, a.out, seed=a.seed, progress=lambda i, n: show(i, n),
                                   test_session=a.test_session)
        print(f"\n{out}/dataset.yaml", file=sys.stderr)
        return 0
    if not a.object:
        ap.error("--object is required (or --session S, or --backgrounds N)")

    out = make_sim_dataset(a.out, a.object, a.frames, geo, a.seed, test_frames=a.test_frames, dicom=a.dicom,
                           progress=show)
    print(f"\n{out}/dataset.yaml", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
