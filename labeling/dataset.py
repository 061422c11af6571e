"""Labeled datasets (DESIGN §8): the writer that labeling exports with, and the reader that the model trains from.

A dataset folder holds, per frame id ``F``: ``images/F.png`` (8-bit rendering of the X-ray), ``dicom/F.dcm`` (the
de-identified source frame, when given), ``masks/F.png`` (0 background, ``k + 1`` where object ``k`` of the label
file lies), ``labels/F.txt`` (one YOLOv5-6D line per object), and once per dataset ``models/<name>.ply`` (metres,
origin at the bbox centre), ``bop/`` (the same labels in the BOP layout), the split lists and ``dataset.yaml``.

A label line has 35 numbers::

    class, 9 x (x, y) keypoints / (image_w, image_h), x-range / image_w, y-range / image_h,
    fx fy sensor_w sensor_h u0 v0 image_w image_h   (pixels; sensor in mm at the detector),
    rvec(3) tvec(3)                                 (T_src_from_obj, Rodrigues; tvec in metres)

The keypoints are the bbox centre then the 8 corners in :attr:`calibration.instrument.InstrumentModel.keypoints`
order. Metres in the label line are the YOLOv5-6D convention and the one exception to mm (DESIGN §2).
"""

from __future__ import annotations

import json
import os
import shutil
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
import yaml

from calibration.atomic import write_bytes_atomic
from calibration.errors import ConfigError
from calibration.frames import transform_points
from calibration.instrument import InstrumentModel, box_keypoints

LABEL_COLUMNS = 35
SPLITS = ("train", "val", "test")
# Keypoints of an object cut by the image border may lie outside it; beyond this (in image sizes) a label is wrong.
KP_MARGIN = 1.0


@dataclass(frozen=True)
class ObjectLabel:
    """One object in one frame: its class, ``T_src_from_obj`` (4, 4) in mm, and its 9 keypoints (9, 2) in pixels."""

    class_id: int
    T_src_from_obj: np.ndarray
    keypoints_px: np.ndarray


@dataclass(frozen=True)
class FrameLabel:
    """Everything a dataset says about one frame. ``K`` (3, 3) pixels; ``sensor_mm`` (w, h) at the detector."""

    frame: str
    image_path: Path
    image_size: tuple[int, int]
    K: np.ndarray
    sensor_mm: tuple[float, float]
    objects: tuple[ObjectLabel, ...]
    mask_path: Path | None = None


@dataclass(frozen=True)
class ObjectInfo:
    """What evaluation needs of a class: its name, ADD threshold diameter d (mm), model points (N, 3) in mm in
    ``obj``, its 9 keypoints (9, 3) in mm, whether ADD-S applies, and the axis (3,) of a continuous symmetry."""

    name: str
    diameter_mm: float
    points_mm: np.ndarray
    keypoints_mm: np.ndarray
    symmetric: bool
    symmetry_axis: tuple[float, float, float] | None = None


@dataclass
class Dataset:
    root: Path
    objects: tuple[ObjectInfo, ...]
    channels: int
    splits: dict[str, list[FrameLabel]] = field(default_factory=dict)

    def split(self, name: str) -> list[FrameLabel]:
        if name not in self.splits or not self.splits[name]:
            have = [k for k, v in self.splits.items() if v]
            raise ConfigError(self.root / "dataset.yaml", name, f"the dataset has no {name!r} split; it has {have}")
        return self.splits[name]


def project_keypoints(K: np.ndarray, T_src_from_obj: np.ndarray, keypoints_mm: np.ndarray) -> np.ndarray:
    """Pinhole projection of (N, 3) points in ``obj`` (mm) to (N, 2) pixels under ``K`` (3, 3), which may be a
    general affine intrinsic matrix (last row 0 0 1) after rotation or shear augmentation."""
    q = transform_points(T_src_from_obj, keypoints_mm) @ np.asarray(K, dtype=np.float64).T
    return q[:, :2] / q[:, 2:3]


def format_label(class_id: int, K: np.ndarray, T_src_from_obj: np.ndarray, keypoints_mm: np.ndarray,
                 image_size: tuple[int, int], sensor_mm: tuple[float, float]) -> str:
    """One label line (module docstring) for an object of ``class_id`` at ``T_src_from_obj`` (mm)."""
    w, h = image_size
    kp = project_keypoints(K, T_src_from_obj, keypoints_mm)
    norm = kp / np.array([w, h])
    ext = (kp.max(axis=0) - kp.min(axis=0)) / np.array([w, h])
    rvec = cv2.Rodrigues(np.ascontiguousarray(T_src_from_obj[:3, :3]))[0].ravel()
    tvec_m = T_src_from_obj[:3, 3] / 1000.0
    vals = [*norm.ravel(), *ext, K[0, 0], K[1, 1], sensor_mm[0], sensor_mm[1], K[0, 2], K[1, 2], w, h, *rvec, *tvec_m]
    return f"{class_id} " + " ".join(f"{v:.10g}" for v in vals)


def xray_to_8bit(pixels: np.ndarray, bits_stored: int = 12) -> np.ndarray:
    """Stored detector values (h, w) to the 8-bit PNG rendering: a linear map of the full stored range."""
    scale = 255.0 / (2**bits_stored - 1)
    return np.clip(np.rint(pixels.astype(np.float64) * scale), 0, 255).astype(np.uint8)


def _png(img: np.ndarray) -> bytes:
    ok, buf = cv2.imencode(".png", img)
    if not ok:
        raise ValueError("PNG encoding failed")
    return buf.tobytes()


def _outer_mesh(instrument: InstrumentModel):
    """The instrument's outer surface in ``obj`` (mm): its parts less the inclusions hidden inside them."""
    import trimesh

    return trimesh.util.concatenate([p.mesh for p in instrument.parts if p.displaces is None])


def _write_ply_m(path: Path, mesh_mm) -> None:
    mesh = mesh_mm.copy()
    mesh.apply_scale(0.001)
    write_bytes_atomic(path, mesh.export(file_type="ply"))


class DatasetWriter:
    """Build a dataset folder frame by frame; it appears at ``out`` only when :meth:`finish` succeeds.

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
        for sub in ("images", "labels", "masks", "models"):
            (self.stage / sub).mkdir(parents=True)
        self.frames: list[str] = []
        self._bop_camera: dict[str, dict] = {}
        self._bop_gt: dict[str, list] = {}

    def add(self, frame: str, image: np.ndarray, K: np.ndarray, pixel_spacing_mm: tuple[float, float],
            objects: list[tuple[int, np.ndarray]], mask: np.ndarray | None = None, *, bits_stored: int = 12,
            dicom=None) -> None:
        """Add one frame.

        ``image``: (h, w) stored X-ray values (uint16, ``bits_stored`` bits) or uint8, or (h, w, 3) uint8 for RGB;
        ``K`` (3, 3) pixels; ``pixel_spacing_mm`` (row, col) at the detector; ``objects``: (class id,
        ``T_src_from_obj`` (4, 4) mm) pairs; ``mask``: (h, w) uint8, 0 background and ``k + 1`` on object ``k``;
        ``dicom``: a pydicom Dataset of the source frame, written de-identified.
        """
        if frame in self.frames:
            raise ValueError(f"frame {frame!r} added twice")
        h, w = image.shape[:2]
        img8 = xray_to_8bit(image, bits_stored) if image.dtype != np.uint8 else image
        write_bytes_atomic(self.stage / "images" / f"{frame}.png", _png(img8))
        sensor = (w * pixel_spacing_mm[1], h * pixel_spacing_mm[0])
        lines = [format_label(c, K, T, self.instruments[c].keypoints, (w, h), sensor) for c, T in objects]
        write_bytes_atomic(self.stage / "labels" / f"{frame}.txt", ("\n".join(lines) + "\n").encode())
        if mask is not None:
            write_bytes_atomic(self.stage / "masks" / f"{frame}.png", _png(mask.astype(np.uint8)))
        if dicom is not None:
            from pydicom.filebase import DicomBytesIO

            ds = deidentify(dicom)
            buf = DicomBytesIO()
            ds.save_as(buf, enforce_file_format=True)
            write_bytes_atomic(self.stage / "dicom" / f"{frame}.dcm", buf.getvalue())
        im_id = str(len(self.frames))
        self._bop_camera[im_id] = {"cam_K": np.asarray(K, dtype=float).ravel().tolist(), "depth_scale": 1.0}
        self._bop_gt[im_id] = [{"obj_id": c + 1, "cam_R_m2c": np.asarray(T)[:3, :3].ravel().tolist(),
                                "cam_t_m2c": np.asarray(T)[:3, 3].tolist()} for c, T in objects]
        self.frames.append(frame)

    def finish(self, splits: dict[str, list[str]] | None = None, seed: int = 0, val_fraction: float = 0.3) -> Path:
        """Write split lists, meshes, BOP files and ``dataset.yaml``, then move the folder into place.

        ``splits``: frame ids per split name; default a seeded ``1 - val_fraction`` / ``val_fraction`` train/val
        split (the paper's 70/30).
        """
        if not self.frames:
            raise ValueError("no frames were added")
        if splits is None:
            order = np.random.default_rng(seed).permutation(len(self.frames))
            n_val = int(round(val_fraction * len(self.frames)))
            splits = {"train": sorted(self.frames[i] for i in order[n_val:]),
                      "val": sorted(self.frames[i] for i in order[:n_val])}
        unknown = {f for fs in splits.values() for f in fs} - set(self.frames)
        if unknown:
            raise ValueError(f"split lists name frames that were not added: {sorted(unknown)[:5]}")
        for name, frames in splits.items():
            text = "".join(f"images/{f}.png\n" for f in frames)
            write_bytes_atomic(self.stage / f"{name}.txt", text.encode())
        meshes, outer = [], [_outer_mesh(inst) for inst in self.instruments]
        for inst, mesh in zip(self.instruments, outer):
            _write_ply_m(self.stage / "models" / f"{inst.name}.ply", mesh)
            meshes.append(f"models/{inst.name}.ply")
        self._write_bop(outer)
        meta = {
            "names": [i.name for i in self.instruments],
            "nc": len(self.instruments),
            "channels": self.channels,
            "diameter_mm": [float(i.threshold_diameter_mm) for i in self.instruments],
            "symmetric": [bool(i.is_symmetric) for i in self.instruments],
            "symmetry_axis": [list(map(float, i.symmetry.axis)) if i.symmetry.kind == "continuous" else None
                              for i in self.instruments],
            "mesh": meshes,
            "mesh_unit": "m",
            **{name: f"{name}.txt" for name in splits},
        }
        write_bytes_atomic(self.stage / "dataset.yaml", yaml.safe_dump(meta, sort_keys=False).encode())
        os.replace(self.stage, self.out)
        return self.out

    def _write_bop(self, outer_meshes: list) -> None:
        bop = self.stage / "bop"
        scene = bop / "scene" / "000000"
        (scene / "gray").mkdir(parents=True)
        for im_id, frame in enumerate(self.frames):
            src = self.stage / "images" / f"{frame}.png"
            dst = scene / "gray" / f"{im_id:06d}.png"
            try:
                os.link(src, dst)  # same bytes; a hard link keeps the export's size down
            except OSError:
                shutil.copyfile(src, dst)
        write_bytes_atomic(scene / "scene_camera.json", json.dumps(self._bop_camera).encode())
        write_bytes_atomic(scene / "scene_gt.json", json.dumps(self._bop_gt).encode())
        write_bytes_atomic(bop / "frame_ids.json", json.dumps(dict(enumerate(self.frames))).encode())
        info = {}
        for k, inst in enumerate(self.instruments):
            lo, hi = inst.bbox_mm
            entry = {"diameter": float(inst.diameter_mm), "min_x": lo[0], "min_y": lo[1], "min_z": lo[2],
                     "size_x": hi[0] - lo[0], "size_y": hi[1] - lo[1], "size_z": hi[2] - lo[2]}
            sym = inst.symmetry
            if sym.kind == "continuous":
                entry["symmetries_continuous"] = [{"axis": list(sym.axis), "offset": [0.0, 0.0, 0.0]}]
            elif sym.kind == "discrete":
                entry["symmetries_discrete"] = [np.asarray(t).ravel().tolist() for t in sym.transforms]
            info[str(k + 1)] = {key: float(v) if isinstance(v, (np.floating, float)) else v for key, v in entry.items()}
            write_bytes_atomic(bop / "models" / f"obj_{k + 1:06d}.ply", outer_meshes[k].export(file_type="ply"))
        write_bytes_atomic(bop / "models" / "models_info.json", json.dumps(info, indent=1).encode())

    def abort(self) -> None:
        shutil.rmtree(self.stage, ignore_errors=True)

    def __enter__(self) -> "DatasetWriter":
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is not None:
            self.abort()


# Attributes that identify a person, an institution or an operator; the frame keeps its geometry and pixels.
_IDENTIFYING = ("PatientName", "PatientID", "PatientBirthDate", "PatientSex", "PatientAge", "OtherPatientIDs",
                "InstitutionName", "InstitutionAddress", "ReferringPhysicianName", "PerformingPhysicianName",
                "OperatorsName", "AccessionNumber", "StationName")


def deidentify(ds):
    """A copy of a pydicom Dataset with patient, physician and institution identity emptied (type 2 kept present)."""
    import copy

    out = copy.deepcopy(ds)
    for kw in _IDENTIFYING:
        if kw in out:
            setattr(out, kw, "")
    out.PatientIdentityRemoved = "YES"
    # Type 1C once identity is removed (dciodvfy checks it); LO, at most 64 characters.
    out.DeidentificationMethod = "xray6d: patient, staff, institution fields emptied"
    return out


# ------------------------------------------------------------------------------------------------------------ reader

def _fail(path: Path, fld: str, msg: str):
    raise ConfigError(path, fld, msg)


def parse_label_file(path: Path, nc: int, image_size: tuple[int, int] | None = None) -> np.ndarray:
    """Parse and validate one label file: rows (M, 35) float64, or :class:`ConfigError` naming line and field."""
    try:
        text = path.read_text()
    except OSError as exc:
        _fail(path, "labels", f"cannot read: {exc}")
    rows = []
    for n, line in enumerate(text.splitlines(), 1):
        if not line.strip():
            continue
        parts = line.split()
        if len(parts) != LABEL_COLUMNS:
            _fail(path, f"line {n}", f"has {len(parts)} numbers; a YOLOv5-6D label line with intrinsics and pose "
                  f"has {LABEL_COLUMNS} (class, 18 keypoints, 2 ranges, 8 camera values, rvec, tvec)")
        try:
            vals = np.array([float(p) for p in parts])
        except ValueError:
            _fail(path, f"line {n}", "holds a value that is not a number")
        if not np.all(np.isfinite(vals)):
            _fail(path, f"line {n}", "holds NaN or infinity")
        c = vals[0]
        if c != int(c) or not 0 <= c < nc:
            _fail(path, f"line {n} class", f"is {parts[0]}; allowed: integers 0..{nc - 1} (dataset.yaml names)")
        kp = vals[1:19]
        if np.any(kp < -KP_MARGIN) or np.any(kp > 1 + KP_MARGIN):
            _fail(path, f"line {n} keypoints", f"must be normalised by the image size (about 0..1), got values in "
                  f"[{kp.min():.3g}, {kp.max():.3g}]; pixels instead of fractions?")
        fx, fy, sw, sh, u0, v0, iw, ih = vals[21:29]
        if fx <= 0 or fy <= 0 or iw <= 0 or ih <= 0:
            _fail(path, f"line {n} camera", f"fx, fy, image_w, image_h must be positive, got {fx}, {fy}, {iw}, {ih}")
        if image_size is not None and (int(iw), int(ih)) != tuple(image_size):
            _fail(path, f"line {n} image_w image_h", f"say {int(iw)}x{int(ih)} but the image is "
                  f"{image_size[0]}x{image_size[1]}")
        t = vals[32:35]
        if t[2] <= 0:
            _fail(path, f"line {n} tvec", f"z must be positive (object in front of the source), got {t[2]}")
        if np.linalg.norm(t) > 10:
            _fail(path, f"line {n} tvec", f"is {np.linalg.norm(t):.4g} long; tvec is in metres (DESIGN §8), this "
                  "looks like millimetres")
        rows.append(vals)
    return np.array(rows).reshape(-1, LABEL_COLUMNS)


def frame_from_rows(frame: str, image_path: Path, rows: np.ndarray, mask_path: Path | None) -> FrameLabel:
    """A :class:`FrameLabel` from validated label rows; the camera values are the first row's."""
    first = rows[0]
    fx, fy, sw, sh, u0, v0, iw, ih = first[21:29]
    K = np.array([[fx, 0, u0], [0, fy, v0], [0, 0, 1.0]])
    objs = []
    for r in rows:
        T = np.eye(4)
        T[:3, :3] = cv2.Rodrigues(r[29:32])[0]
        T[:3, 3] = r[32:35] * 1000.0
        kp = r[1:19].reshape(9, 2) * np.array([iw, ih])
        objs.append(ObjectLabel(int(r[0]), T, kp))
    return FrameLabel(frame, image_path, (int(iw), int(ih)), K, (float(sw), float(sh)), tuple(objs), mask_path)


def _load_mesh_points(root: Path, rel: str, unit: str, where: Path) -> np.ndarray:
    import trimesh

    p = root / rel
    if not p.is_file():
        _fail(where, "mesh", f"{rel}: file not found under {root}")
    mesh = trimesh.load(p, force="mesh", process=False)
    scale = {"m": 1000.0, "mm": 1.0, "cm": 10.0}[unit]
    return np.asarray(mesh.vertices, dtype=np.float64) * scale


def read_dataset(path: str | Path, check_images: bool = True) -> Dataset:
    """Read and validate a dataset: ``dataset.yaml`` of DESIGN §8, or a LINEMOD-style ``*.data`` file.

    Raises :class:`ConfigError` naming the file and field for anything that does not add up: missing files, label
    lines of the wrong width, keypoints outside the image, tvec in mm, images whose size differs from their label.
    """
    path = Path(path)
    if path.is_dir():
        path = path / "dataset.yaml"
    if path.suffix == ".data":
        return _read_linemod(path, check_images)
    if not path.is_file():
        _fail(path, "data", "dataset file not found; pass D/dataset.yaml written by `label project`")
    try:
        meta = yaml.safe_load(path.read_text()) or {}
    except yaml.YAMLError as exc:
        _fail(path, "data", f"not valid YAML: {exc}")
    root = path.parent
    for key in ("names", "diameter_mm", "mesh"):
        if key not in meta:
            _fail(path, key, "is missing; a dataset.yaml has names, nc, channels, diameter_mm, symmetric, mesh, and "
                  "split files")
    names = list(meta["names"])
    nc = int(meta.get("nc", len(names)))
    if nc != len(names) or len(meta["diameter_mm"]) != nc or len(meta["mesh"]) != nc:
        _fail(path, "names", f"nc={nc}, {len(names)} names, {len(meta['diameter_mm'])} diameters and "
              f"{len(meta['mesh'])} meshes must agree")
    channels = int(meta.get("channels", 1))
    if channels not in (1, 3):
        _fail(path, "channels", f"is {channels}; allowed: 1 (X-ray) or 3 (RGB)")
    unit = meta.get("mesh_unit", "m")
    if unit not in ("m", "mm", "cm"):
        _fail(path, "mesh_unit", f"is {unit!r}; allowed: m, mm, cm")
    sym = meta.get("symmetric", [False] * nc)
    axes = meta.get("symmetry_axis", [None] * nc)
    if len(sym) != nc or len(axes) != nc:
        _fail(path, "symmetric", f"needs one entry per class ({nc})")
    objects = []
    for k in range(nc):
        pts = _load_mesh_points(root, meta["mesh"][k], unit, path)
        d = float(meta["diameter_mm"][k])
        ext = float(np.linalg.norm(pts.max(0) - pts.min(0)))
        if not (0.05 * ext <= d <= 1.5 * ext):
            _fail(path, f"diameter_mm[{k}]", f"is {d} mm but the mesh spans {ext:.4g} mm; check mesh_unit ({unit})")
        axis = None if axes[k] is None else tuple(float(v) for v in axes[k])
        if axis is not None and (len(axis) != 3 or not np.linalg.norm(axis) > 0):
            _fail(path, f"symmetry_axis[{k}]", f"is {axes[k]}; a non-zero [x, y, z] in the obj frame, or null")
        kp3 = box_keypoints(pts.min(axis=0), pts.max(axis=0))
        objects.append(ObjectInfo(names[k], d, pts, kp3, bool(sym[k]), axis))
    ds = Dataset(root, tuple(objects), channels)
    for split in SPLITS:
        if split not in meta:
            continue
        lst = root / str(meta[split])
        if not lst.is_file():
            _fail(path, split, f"split file {lst} not found")
        frames = []
        for line in lst.read_text().splitlines():
            if not line.strip():
                continue
            img = root / line.strip()
            frames.append(_frame_for_image(img, root, nc, check_images, lst))
        ds.splits[split] = frames
    if not any(ds.splits.values()):
        _fail(path, "train", "no split lists any image")
    return ds


def image_size_of(path: Path) -> tuple[int, int]:
    """(w, h) of an image file: from the PNG header or the DICOM attributes, without decoding pixels (a dataset
    load checks every image's size, and training decodes each one again anyway)."""
    if path.suffix.lower() == ".png":
        with open(path, "rb") as fh:
            head = fh.read(24)
        # signature (8), IHDR length and type (8), then width and height as big-endian uint32
        if len(head) == 24 and head[:8] == b"\x89PNG\r\n\x1a\n" and head[12:16] == b"IHDR":
            return int.from_bytes(head[16:20], "big"), int.from_bytes(head[20:24], "big")
        _fail(path, "image", "cannot be read as an image (not a PNG file)")
    if path.suffix.lower() == ".dcm":
        import pydicom

        d = pydicom.dcmread(path, stop_before_pixels=True)
        return int(d.Columns), int(d.Rows)
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        _fail(path, "image", "cannot be read as an image")
    return img.shape[1], img.shape[0]


def _frame_for_image(img: Path, root: Path, nc: int, check_images: bool, listed_in: Path) -> FrameLabel:
    if not img.is_file():
        _fail(listed_in, "image", f"{img} is listed but does not exist")
    frame = img.stem
    label = img.parent.parent / "labels" / f"{frame}.txt"
    if not label.is_file():
        _fail(label, "labels", f"missing for image {img.name}")
    size = image_size_of(img) if check_images else None
    rows = parse_label_file(label, nc, size)
    if len(rows) == 0:
        _fail(label, "labels", "is empty; every listed image needs at least one object")
    mask = img.parent.parent / "masks" / f"{frame}.png"
    return frame_from_rows(frame, img, rows, mask if mask.is_file() else None)


def _read_linemod(path: Path, check_images: bool) -> Dataset:
    """A LINEMOD-style YOLOv5-6D ``.data`` file (``key = value`` lines: train, valid, mesh, diam, fx, fy, u0, v0,
    width, height) with 21-column label files next to ``JPEGImages/``; the pose comes from PnP on the label's own
    keypoints, and the mesh unit is metres as in LINEMOD."""
    kv = {}
    for line in path.read_text().splitlines():
        if "=" in line:
            k, v = line.split("=", 1)
            kv[k.strip()] = v.strip()
    for key in ("train", "mesh", "diam", "fx", "fy", "u0", "v0"):
        if key not in kv:
            _fail(path, key, "is missing; a LINEMOD .data file has train, valid, mesh, diam, fx, fy, u0, v0")
    root = path.parent
    pts = _load_mesh_points(root, kv["mesh"], "m", path)
    kp3 = box_keypoints(pts.min(axis=0), pts.max(axis=0))
    diam = float(kv["diam"]) * 1000.0
    K = np.array([[float(kv["fx"]), 0, float(kv["u0"])], [0, float(kv["fy"]), float(kv["v0"])], [0, 0, 1]])
    ds = Dataset(root, (ObjectInfo(kv.get("name", path.stem), diam, pts, kp3, False),), 3)
    for split, key in (("train", "train"), ("val", "valid"), ("test", "test")):
        if key not in kv:
            continue
        lst = root / kv[key]
        frames = []
        for line in lst.read_text().splitlines():
            if not line.strip():
                continue
            img = root / line.strip()
            label = img.parent.parent / "labels" / f"{img.stem}.txt"
            vals = np.array([float(x) for x in label.read_text().split()])
            if len(vals) < 21:
                _fail(label, "labels", f"has {len(vals)} numbers; LINEMOD lines have 21")
            size = image_size_of(img) if check_images else (int(kv.get("width", 640)), int(kv.get("height", 480)))
            kp = vals[1:19].reshape(9, 2) * np.array(size)
            ok, rvec, tvec = cv2.solvePnP(kp3, kp, K, None, flags=cv2.SOLVEPNP_EPNP)
            ok, rvec, tvec = cv2.solvePnP(kp3, kp, K, None, rvec, tvec, True, cv2.SOLVEPNP_ITERATIVE)
            T = np.eye(4)
            T[:3, :3] = cv2.Rodrigues(rvec)[0]
            T[:3, 3] = tvec.ravel()
            mask = img.parent.parent / "mask" / f"{img.stem}.png"
            frames.append(FrameLabel(img.stem, img, size, K, (0.0, 0.0), (ObjectLabel(int(vals[0]), T, kp),),
                                     mask if mask.is_file() else None))
        ds.splits[split] = frames
    return ds
