"""Drawn datasets: frames in the DESIGN §8 format straight from the simulator's X-ray renderer and its truth.

Poses are drawn straight in the ``src`` frame (random rotation, depth, lateral offset that keeps the object in view)
with SID and FOV drawn per frame, so K varies frame to frame as in a C-arm run. The DICOM headers are the simulated
C-arm's (its source-isocentre distance, the rest angles; the object, not the C-arm, is turned). Their labels are
exact, so whatever error a model trained on them shows is model error. The other half of the oracle, a simulated
session labeled from its ``truth/``, is :mod:`xray6d.labeling.oracle`, which also holds the ``sim-oracle`` command.

No production code imports this module; it is the simulator's, as ``truth/`` is.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from xray6d.calibration.carm import load_carm
from xray6d.errors import ConfigError
from xray6d.calibration.frames import Pose, make_transform
from xray6d.calibration.instrument import load_instrument
from xray6d.resources import bundle_root, resolve
from xray6d.calibration.xray import XrayProjection, pixel_rays, project
from xray6d.hardware.sim.dicom import build_xa_dataset, representable
from xray6d.hardware.sim.knobs import load_knobs
from xray6d.hardware.sim.phantom import spine_phantom
from xray6d.hardware.sim.xray import Body, expose, line_integral_tiles
from xray6d.dataset.splits import split_frames
from xray6d.dataset.images import xray_to_8bit
from xray6d.dataset.writer import DatasetWriter, instance_mask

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
        t = pixel_rays(K, [u, v])[0] * z
        if geo.max_rotation_deg is None:
            R = Rotation.random(random_state=rng)
        else:
            axis = rng.normal(size=3)
            angle = np.deg2rad(geo.max_rotation_deg) * rng.uniform() ** (1 / 3)  # uniform in the ball of rotations
            R = Rotation.from_rotvec(axis / np.linalg.norm(axis) * angle) * Rotation.from_euler("xyz", [20, 30, 10],
                                                                                                  degrees=True)
        T = make_transform(R.as_matrix(), t)
        uv = project(K, T, kp)
        lo, hi = np.array([geo.margin * w, geo.margin * h]), np.array([(1 - geo.margin) * w, (1 - geo.margin) * h])
        if np.all(uv >= lo) and np.all(uv <= hi):
            return xray, T
    raise ConfigError("cannot place the object inside the image with these ranges; widen --fov or --depth")


def _object_tiles(instruments, placed: list[tuple[int, np.ndarray]], xray: XrayProjection) -> list[list]:
    """Path-length tiles per placed object, rasterised once for both the exposure and the mask."""
    return [line_integral_tiles([(Pose(T, "src", "obj"), b) for b in _bodies(instruments[c])], xray)
            for c, T in placed]


def render_frame(instruments, placed: list[tuple[int, np.ndarray]], xray: XrayProjection, knobs,
                 rng: np.random.Generator, phantom: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Stored pixels (h, w) uint16 and the mask (h, w) uint8 (:func:`~xray6d.dataset.writer.instance_mask`)."""
    tiles = [t for obj in _object_tiles(instruments, placed, xray) for t in obj]
    if phantom is not None:
        tiles += line_integral_tiles([(Pose(phantom, "src", "phantom"), b) for b in spine_phantom()], xray)
    return expose(tiles, xray.image_size, knobs.xray, rng), instance_mask(instruments, placed, xray.K, xray.image_size)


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
