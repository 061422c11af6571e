"""Reading and validating a labeled dataset (DESIGN §8): ``dataset.yaml`` with a strict schema, its split lists,
label files, masks and meshes; or a LINEMOD-style YOLOv5-6D ``.data`` file, so that the model trains on the seed's
own datasets too. The model trains and evaluates from what :func:`read_dataset` returns.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import cv2
import numpy as np
from pydantic import Field, model_validator

from xray6d.config import Strict, parse_model, read_yaml
from xray6d.errors import ConfigError
from xray6d.calibration.instrument import (UNIT_TO_MM, Fiducials, ObjectModel, Symmetry, SymmetrySpec,
                                          box_keypoints)
from xray6d.dataset.labels import FrameLabel, ObjectLabel, frame_from_rows, parse_label_file
from xray6d.calibration.frames import transform_from_rvec

SPLITS = ("train", "val", "test")


class FiducialsYaml(Strict):
    """One class's fiducials: the centres (mm, ``obj``) and size of the small dense pieces that alone break the
    ``body_symmetries`` (proper rotations, 9 numbers row-major, in ``obj``) of the rest of the object."""

    centres_mm: list[tuple[float, float, float]] = Field(min_length=1)
    diameter_mm: float = Field(gt=0)
    body_symmetries: list[tuple[float, float, float, float, float, float, float, float, float]] = Field(min_length=1)
    point_symmetric: bool = Field(False, description="the body alone maps onto itself through the obj origin")


class DatasetYaml(Strict):
    """``dataset.yaml``: the classes (names, ADD diameter d in mm, symmetry, mesh), the channel count and the split
    lists; ``source`` and ``labeling`` say where the labels came from (``label project`` fills them)."""

    names: list[str] = Field(min_length=1)
    nc: int | None = Field(default=None, ge=1)
    channels: Literal[1, 3] = 1
    diameter_mm: list[float]
    #: per class, as an instrument YAML's ``symmetry`` (:class:`xray6d.calibration.instrument.SymmetrySpec`)
    symmetry: list[SymmetrySpec | None] | None = None
    #: before ``symmetry``: whether ADD-S applies, and a continuous symmetry's axis (read, never written)
    symmetric: list[bool] | None = None
    symmetry_axis: list[tuple[float, float, float] | None] | None = None
    mesh: list[str]
    mesh_unit: Literal["m", "mm", "cm"] = "m"
    fiducials: list[FiducialsYaml | None] | None = None
    train: str | None = None
    val: str | None = None
    test: str | None = None
    source: dict | None = None
    labeling: dict | None = None

    @model_validator(mode="after")
    def _per_class(self) -> "DatasetYaml":
        nc = len(self.names) if self.nc is None else self.nc
        lens = {"names": len(self.names), "diameter_mm": len(self.diameter_mm), "mesh": len(self.mesh)}
        if self.symmetry is not None:
            lens["symmetry"] = len(self.symmetry)
        if self.symmetric is not None:
            lens["symmetric"] = len(self.symmetric)
        if self.symmetry_axis is not None:
            lens["symmetry_axis"] = len(self.symmetry_axis)
        if self.fiducials is not None:
            lens["fiducials"] = len(self.fiducials)
        bad = {k: v for k, v in lens.items() if v != nc}
        if bad:
            raise ValueError(f"nc is {nc} but these lists have other lengths: {bad}")
        if not any((self.train, self.val, self.test)):
            raise ValueError("no split list: give at least one of train, val, test")
        for k, a in enumerate(self.symmetry_axis or []):
            if a is not None and not np.linalg.norm(a) > 0:
                raise ValueError(f"symmetry_axis[{k}] is {list(a)}; a non-zero [x, y, z] in the obj frame, or null")
        for k, f in enumerate(self.fiducials or []):
            for j, r in enumerate(f.body_symmetries if f is not None else []):
                R = np.asarray(r, dtype=np.float64).reshape(3, 3)
                if not (np.allclose(R @ R.T, np.eye(3), atol=1e-6) and np.linalg.det(R) > 0):
                    raise ValueError(f"fiducials[{k}].body_symmetries[{j}] is not a rotation: 9 numbers, row-major, "
                                     "of a proper orthonormal 3x3 matrix")
        return self


@dataclass
class LabeledDataset:
    """A read dataset: its folder, classes, channel count and frames per split."""

    root: Path
    objects: tuple[ObjectModel, ...]
    channels: int
    splits: dict[str, list[FrameLabel]] = field(default_factory=dict)

    def split(self, name: str) -> list[FrameLabel]:
        if name not in self.splits or not self.splits[name]:
            have = [k for k, v in self.splits.items() if v]
            raise ConfigError(self.root / "dataset.yaml", name, f"the dataset has no {name!r} split; it has {have}")
        return self.splits[name]


def _fail(path: Path, fld: str, msg: str):
    raise ConfigError(path, fld, msg)


def load_mesh(root: Path, rel: str, unit: str, where: Path) -> tuple[np.ndarray, np.ndarray]:
    """The vertices (N, 3) in mm and the faces (F, 3) of the mesh ``root/rel`` written in ``unit``."""
    import trimesh

    p = root / rel
    if not p.is_file():
        _fail(where, "mesh", f"{rel}: file not found under {root}")
    try:
        mesh = trimesh.load(p, force="mesh", process=False)
    except Exception as exc:  # noqa: BLE001 - trimesh raises many kinds on a bad file
        _fail(where, "mesh", f"{rel}: cannot be read as a mesh ({exc})")
    return np.asarray(mesh.vertices, dtype=np.float64) * UNIT_TO_MM[unit], np.asarray(mesh.faces, dtype=np.int64)


def read_dataset(path: str | Path, check_images: bool = True) -> LabeledDataset:
    """Read and validate a dataset: ``dataset.yaml`` of DESIGN §8, or a LINEMOD-style ``*.data`` file.

    Raises :class:`ConfigError` naming the file and field for anything that does not add up: unknown keys, missing
    files, label lines of the wrong width, keypoints outside the image, tvec in mm, images whose size differs from
    their label.
    """
    path = Path(path)
    if path.is_dir():
        path = path / "dataset.yaml"
    if path.suffix == ".data":
        return read_linemod(path, check_images)
    if not path.is_file():
        _fail(path, "data", "dataset file not found; pass D/dataset.yaml written by `label project`")
    meta = parse_model(DatasetYaml, read_yaml(path), path)
    root = path.parent
    nc = len(meta.names)
    if meta.symmetry is not None:
        syms = [Symmetry() if y is None else Symmetry.from_spec(y) for y in meta.symmetry]
    else:
        syms = [Symmetry.from_record(None, bool(b), a) for b, a in zip(meta.symmetric or [False] * nc,
                                                                       meta.symmetry_axis or [None] * nc)]
    fids = meta.fiducials or [None] * nc
    objects = []
    for k in range(nc):
        pts, faces = load_mesh(root, meta.mesh[k], meta.mesh_unit, path)
        d = float(meta.diameter_mm[k])
        ext = float(np.linalg.norm(pts.max(0) - pts.min(0)))
        if not (0.05 * ext <= d <= 1.5 * ext):
            _fail(path, f"diameter_mm.{k}", f"is {d} mm but the mesh spans {ext:.4g} mm; check mesh_unit "
                  f"({meta.mesh_unit})")
        kp3 = box_keypoints(pts.min(axis=0), pts.max(axis=0))
        f = fids[k]
        fid = None if f is None else Fiducials.from_record(f.model_dump())
        objects.append(ObjectModel(meta.names[k], d, pts, kp3, syms[k], fid, faces))
    ds = LabeledDataset(root, tuple(objects), meta.channels)
    for split in SPLITS:
        rel = getattr(meta, split)
        if rel is None:
            continue
        lst = root / rel
        if not lst.is_file():
            _fail(path, split, f"split file {lst} not found")
        try:
            lines = [ln.strip() for ln in lst.read_text().splitlines() if ln.strip()]
        except UnicodeDecodeError:
            _fail(lst, split, "not a text file of image paths")
        if not lines:
            _fail(lst, split, "lists no image; remove the split from dataset.yaml or list its images")
        seen: dict[str, int] = {}
        for n, line in enumerate(lines, 1):
            if line in seen:
                _fail(lst, f"line {n}", f"lists {line[:80]} again (first on line {seen[line]})")
            seen[line] = n
        ds.splits[split] = [_frame_for_image(root / line, nc, check_images, lst) for line in lines]
    if not any(ds.splits.values()):
        _fail(path, "train", "no split lists any image")
    # A frame in two splits makes validation measure memorisation.
    names = {k: {f.image_path.resolve() for f in v} for k, v in ds.splits.items()}
    for a, b in (("train", "val"), ("train", "test"), ("val", "test")):
        both = names.get(a, set()) & names.get(b, set())
        if both:
            _fail(path, b, f"shares {len(both)} image(s) with {a} (e.g. {sorted(both)[0].name}); the splits must "
                  "be disjoint")
    return ds


def image_size_of(path: Path) -> tuple[int, int]:
    """(w, h) of an image file: from the PNG header or the DICOM attributes, without decoding pixels (a dataset
    load checks every image's size, and training decodes each one again anyway)."""
    if path.suffix.lower() == ".png":
        with open(path, "rb") as fh:
            head = fh.read(24)
            fh.seek(max(fh.seek(0, 2) - 12, 0))
            tail = fh.read(12)
        # signature (8), IHDR length and type (8), then width and height as big-endian uint32
        if not (len(head) == 24 and head[:8] == b"\x89PNG\r\n\x1a\n" and head[12:16] == b"IHDR"):
            _fail(path, "image", "cannot be read as an image (not a PNG file)")
        # A PNG ends with an empty IEND chunk; a file cut short (a copy that failed) does not, and would fail
        # only when a training worker decodes it, mid-epoch.
        if tail[4:8] != b"IEND":
            _fail(path, "image", "is a truncated PNG (no IEND chunk at its end); copy or export it again")
        return int.from_bytes(head[16:20], "big"), int.from_bytes(head[20:24], "big")
    if path.suffix.lower() == ".dcm":
        from xray6d.calibration.dicomfile import read_dicom

        d = read_dicom(path, pixels=False)
        if not d.get("Rows") or not d.get("Columns"):
            _fail(path, "Rows/Columns", "missing: not an image")
        return int(d.Columns), int(d.Rows)
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        _fail(path, "image", "cannot be read as an image")
    return img.shape[1], img.shape[0]


def _frame_for_image(img: Path, nc: int, check_images: bool, listed_in: Path) -> FrameLabel:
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
    mask = img.parent.parent / "mask" / f"{frame}.png"
    return frame_from_rows(frame, img, rows, mask if mask.is_file() else None)


def read_linemod(path: Path, check_images: bool = True) -> LabeledDataset:
    """A ``.data`` file (``key = value`` lines: train, valid, mesh, diam, fx, fy, u0, v0, width, height) with
    21-column label files next to ``JPEGImages/``; the pose comes from PnP on the label's own keypoints, and the mesh
    unit is metres as in LINEMOD."""
    kv = {}
    for line in path.read_text().splitlines():
        if "=" in line:
            k, v = line.split("=", 1)
            kv[k.strip()] = v.strip()
    for key in ("train", "mesh", "diam", "fx", "fy", "u0", "v0"):
        if key not in kv:
            raise ConfigError(path, key, "is missing; a LINEMOD .data file has train, valid, mesh, diam, fx, fy, "
                              "u0, v0")
    root = path.parent
    pts, faces = load_mesh(root, kv["mesh"], "m", path)
    kp3 = box_keypoints(pts.min(axis=0), pts.max(axis=0))
    diam = float(kv["diam"]) * 1000.0
    K = np.array([[float(kv["fx"]), 0, float(kv["u0"])], [0, float(kv["fy"]), float(kv["v0"])], [0, 0, 1]])
    ds = LabeledDataset(root, (ObjectModel(kv.get("name", path.stem), diam, pts, kp3, faces=faces),), 3)
    for split, key in (("train", "train"), ("val", "valid"), ("test", "test")):
        if key not in kv:
            continue
        frames = []
        for line in (root / kv[key]).read_text().splitlines():
            if not line.strip():
                continue
            img = root / line.strip()
            label = img.parent.parent / "labels" / f"{img.stem}.txt"
            vals = np.array([float(x) for x in label.read_text().split()])
            if len(vals) < 21:
                raise ConfigError(label, "labels", f"has {len(vals)} numbers; LINEMOD lines have 21")
            size = image_size_of(img) if check_images else (int(kv.get("width", 640)), int(kv.get("height", 480)))
            kp = vals[1:19].reshape(9, 2) * np.array(size)
            ok, rvec, tvec = cv2.solvePnP(kp3, kp, K, None, flags=cv2.SOLVEPNP_EPNP)
            ok, rvec, tvec = cv2.solvePnP(kp3, kp, K, None, rvec, tvec, True, cv2.SOLVEPNP_ITERATIVE)
            T = transform_from_rvec(rvec, tvec)
            mask = img.parent.parent / "mask" / f"{img.stem}.png"
            frames.append(FrameLabel(img.stem, img, size, K, (0.0, 0.0), (ObjectLabel(int(vals[0]), T, kp),),
                                     mask if mask.is_file() else None))
        ds.splits[split] = frames
    return ds
