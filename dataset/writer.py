"""Writing a labeled dataset folder (DESIGN §8, ``docs/formats.md``).

Per frame id ``F``: ``images/F.png`` (8-bit rendering of the X-ray), ``dicom/F.dcm`` (the de-identified source
frame, when given), ``mask/F.png`` (0 background, ``k + 1`` where object ``k`` of the label file lies),
``labels/F.txt`` (one line per object, :mod:`xray6d.dataset.labels`). Once per dataset: ``models/<name>.ply`` (ASCII, metres,
origin at the bbox centre), the split lists (``./images/F.png`` per line), ``dataset.yaml`` (ours),
``yolov5_6d.yaml`` (the seed's own YOLOv5-6D code reads this one), and ``bop/`` (:mod:`xray6d.dataset.bop`).

Each per-frame file is written atomically by :func:`write_frame`, which any process may call; the index files are
written by :func:`write_index` from what is on disk, so an export can be interrupted and continued.
"""

from __future__ import annotations

import os
import shutil
from pathlib import Path

import numpy as np
import yaml

from xray6d.atomic import write_bytes_atomic
from xray6d.errors import ConfigError
from xray6d.calibration.instrument import InstrumentModel, Symmetry
from xray6d.calibration.raster import silhouette
from xray6d.dataset.bop import write_bop
from xray6d.dataset.deid import deidentify, new_secret
from xray6d.png import png_bytes
from xray6d.dataset.images import xray_to_8bit
from xray6d.dataset.labels import format_label
from xray6d.dataset.reader import image_size_of
from xray6d.dataset.splits import split_frames

MASK_DIR = "mask"  # the seed's YOLOv5-6D code looks for masks here


def outer_meshes(instrument: InstrumentModel) -> list:
    """The instrument's outer surface parts in ``obj`` (mm): its parts less the inclusions hidden inside them."""
    return [p.mesh for p in instrument.parts if p.displaces is None]


def _outer_mesh(instrument: InstrumentModel):
    import trimesh

    return trimesh.util.concatenate(outer_meshes(instrument))


def instance_mask(instruments: list[InstrumentModel], placed: list[tuple[int, np.ndarray]], K: np.ndarray,
                  image_size: tuple[int, int]) -> np.ndarray:
    """The true mask (h, w) uint8 of DESIGN §8: ``k + 1`` where a ray passes through the k-th placed object.

    ``placed``: ``(class index into instruments, T_src_from_obj (4, 4) mm)`` per object; ``K`` (3, 3) the X-ray's
    intrinsics; ``image_size`` (w, h) pixels. Later objects are drawn over earlier ones.
    """
    w, h = image_size
    mask = np.zeros((h, w), np.uint8)
    for k, (c, T) in enumerate(placed):
        silhouette(outer_meshes(instruments[c]), T, K, image_size, k + 1, mask)
    return mask


def write_frame(root: Path, frame: str, image: np.ndarray, K: np.ndarray, pixel_spacing_mm: tuple[float, float],
                objects: list[tuple[int, np.ndarray]], instruments: list[InstrumentModel],
                mask: np.ndarray | None = None, *, bits_stored: int = 12, dicom=None,
                secret: str | None = None, in_place_dicom: bool = False, writer=None) -> None:
    """Write one frame's files under ``root`` (module docstring), each atomically; the label file last, so a frame
    whose label exists has all its files.

    ``image``: (h, w) stored X-ray values (uint16, ``bits_stored`` bits) or uint8, or (h, w, 3) uint8 for RGB;
    ``K`` (3, 3) pixels; ``pixel_spacing_mm`` (row, col) at the detector; ``objects``: (class id,
    ``T_src_from_obj`` (4, 4) mm) pairs; ``mask``: (h, w) uint8, 0 background and ``k + 1`` on object ``k``;
    ``dicom``: a pydicom Dataset of the source frame, written de-identified with ``secret`` (see
    :func:`xray6d.dataset.deid.deidentify`; ``in_place_dicom``: de-identify that Dataset itself rather than a copy).
    ``writer``: a :class:`~xray6d.atomic.BackgroundWriter` to hand the files to, in the same order; the frame is
    written only once its ``wait()`` has returned. None writes each before returning.
    """
    root = Path(root)
    put = write_bytes_atomic if writer is None else writer.write
    h, w = image.shape[:2]
    img8 = xray_to_8bit(image, bits_stored) if image.dtype != np.uint8 else image
    put(root / "images" / f"{frame}.png", png_bytes(img8))
    if mask is not None:
        put(root / MASK_DIR / f"{frame}.png", png_bytes(mask.astype(np.uint8), "mask"))
    if dicom is not None:
        from pydicom.filebase import DicomBytesIO

        ds = deidentify(dicom, secret or new_secret(), in_place=in_place_dicom)
        buf = DicomBytesIO()
        ds.save_as(buf, enforce_file_format=True)
        put(root / "dicom" / f"{frame}.dcm", buf.getvalue())
    sensor = (w * pixel_spacing_mm[1], h * pixel_spacing_mm[0])
    lines = [format_label(c, K, T, instruments[c].keypoints, (w, h), sensor) for c, T in objects]
    put(root / "labels" / f"{frame}.txt", ("\n".join(lines) + "\n").encode())


def _write_ply_ascii_m(path: Path, mesh_mm) -> None:
    mesh = mesh_mm.copy()
    mesh.apply_scale(0.001)
    # The seed's mesh reader takes ASCII PLY with x y z as the first vertex properties.
    write_bytes_atomic(path, mesh.export(file_type="ply", encoding="ascii"))


def write_index(root: Path, instruments: list[InstrumentModel], splits: dict[str, list[str]], channels: int = 1,
                extra: dict | None = None, final_root: Path | None = None,
                gt_info: dict[str, list[dict]] | None = None) -> None:
    """Write the once-per-dataset files for the frames already under ``root``: split lists, meshes,
    ``dataset.yaml``, ``yolov5_6d.yaml`` and ``bop/``. ``extra``: more keys for ``dataset.yaml`` (its schema,
    :class:`xray6d.dataset.reader.DatasetYaml`, lists the allowed ones); ``final_root``: where the folder will be once
    renamed into place (the seed's yaml holds that absolute path); ``gt_info``: per frame, more keys for each
    instance's ``scene_gt_info.json`` entry (:func:`xray6d.dataset.bop.write_bop`)."""
    root = Path(root)
    listed = [f for fs in splits.values() for f in fs]
    missing = [f for f in listed if not (root / "labels" / f"{f}.txt").is_file()]
    if missing:
        raise ValueError(f"split lists name frames that were not written: {missing[:5]}")
    if not listed:
        raise ValueError("no frames to index")
    for name, frames in splits.items():
        write_bytes_atomic(root / f"{name}.txt", "".join(f"./images/{f}.png\n" for f in frames).encode())
    meshes, outer = [], [_outer_mesh(inst) for inst in instruments]
    for inst, mesh in zip(instruments, outer):
        _write_ply_ascii_m(root / "models" / f"{inst.name}.ply", mesh)
        meshes.append(f"models/{inst.name}.ply")
    write_bop(root, instruments, outer, splits, gt_info)
    meta = {
        "names": [i.name for i in instruments],
        "nc": len(instruments),
        "channels": channels,
        "diameter_mm": [float(i.threshold_diameter_mm) for i in instruments],
        "symmetry": [Symmetry.from_spec(i.symmetry).record() for i in instruments],
        "mesh": meshes,
        "mesh_unit": "m",
        **_fiducial_meta(instruments),
        **{name: f"{name}.txt" for name in splits},
        **(extra or {}),
    }
    write_bytes_atomic(root / "dataset.yaml", yaml.safe_dump(meta, sort_keys=False).encode())
    # The seed's YOLOv5-6D: split entries resolve against `path`, one mesh string, diam in metres. Its test.py
    # opens the mesh from its own working folder, not from `path`: the mesh is absolute, as `path` is.
    first = next(iter(splits.values()))[0]
    w, h = image_size_of(root / "images" / f"{first}.png")
    final = Path(final_root or root).resolve()
    seed_meshes = [str(final / m) for m in meshes]
    seed = {"path": str(final), **{name: f"{name}.txt" for name in splits},
            "mesh": seed_meshes[0] if len(seed_meshes) == 1 else seed_meshes,
            "diam": float(instruments[0].threshold_diameter_mm) / 1000.0 if len(instruments) == 1
            else [float(i.threshold_diameter_mm) / 1000.0 for i in instruments],
            "names": instruments[0].name if len(instruments) == 1 else [i.name for i in instruments],
            "nc": len(instruments), "width": w, "height": h}
    write_bytes_atomic(root / "yolov5_6d.yaml", yaml.safe_dump(seed, sort_keys=False).encode())


def _fiducial_meta(instruments) -> dict:
    """dataset.yaml's ``fiducials``, only when some class has them: per class null or the pieces' ``centres_mm``,
    their ``diameter_mm``, the ``body_symmetries`` they alone break (rotations row-major, 9 numbers each), which
    inference needs to tell those poses apart, and whether the body is ``point_symmetric`` (its depth mirror is then
    a pose too, model.geometry.view_poses)."""
    if all(i.fiducials is None for i in instruments):
        return {}
    return {"fiducials": [None if i.fiducials is None else
                          {"centres_mm": np.round(i.fiducials_mm, 6).tolist(),
                           "diameter_mm": round(float(i.fiducial_diameter_mm), 6),
                           "body_symmetries": np.round(i.body_symmetries.reshape(-1, 9), 9).tolist(),
                           "point_symmetric": bool(i.body_point_symmetric)}
                          for i in instruments]}


class DatasetWriter:
    """Build a dataset folder frame by frame in one process; it appears at ``out`` only when :meth:`finish` succeeds.

    ``instruments``: the classes, index = class id. ``channels``: 1 for X-ray, 3 for RGB. Frames are staged in
    ``<out>.partial/`` so that an interrupted export leaves no half-written dataset behind.
    """

    def __init__(self, out: str | Path, instruments: list[InstrumentModel], channels: int = 1):
        self.out = Path(out)
        if self.out.exists():
            raise ConfigError(self.out, "out", "exists already; choose a new folder or remove it")
        self.instruments = list(instruments)
        self.channels = channels
        self.stage = self.out.with_name(self.out.name + ".partial")
        shutil.rmtree(self.stage, ignore_errors=True)
        self.stage.mkdir(parents=True)
        self.frames: list[str] = []
        self.secret = new_secret()

    def add(self, frame: str, image: np.ndarray, K: np.ndarray, pixel_spacing_mm: tuple[float, float],
            objects: list[tuple[int, np.ndarray]], mask: np.ndarray | None = None, *, bits_stored: int = 12,
            dicom=None) -> None:
        """Add one frame (arguments as :func:`write_frame`)."""
        if frame in self.frames:
            raise ValueError(f"frame {frame!r} added twice")
        write_frame(self.stage, frame, image, K, pixel_spacing_mm, objects, self.instruments, mask,
                    bits_stored=bits_stored, dicom=dicom, secret=self.secret)
        self.frames.append(frame)

    def finish(self, splits: dict[str, list[str]] | None = None, seed: int = 0, val_fraction: float = 0.3) -> Path:
        """Write the index files (:func:`write_index`) and move the folder into place. ``splits``: frame ids per
        split name; default :func:`xray6d.dataset.splits.split_frames` (the paper's 70/30)."""
        if not self.frames:
            raise ValueError("no frames were added")
        if splits is None:
            splits = split_frames(self.frames, seed, val_fraction)
        unknown = {f for fs in splits.values() for f in fs} - set(self.frames)
        if unknown:
            raise ValueError(f"split lists name frames that were not added: {sorted(unknown)[:5]}")
        write_index(self.stage, self.instruments, splits, self.channels, final_root=self.out)
        os.replace(self.stage, self.out)
        return self.out

    def abort(self) -> None:
        shutil.rmtree(self.stage, ignore_errors=True)

    def __enter__(self) -> "DatasetWriter":
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is not None:
            self.abort()
