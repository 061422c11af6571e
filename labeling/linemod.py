"""Reading a LINEMOD-style YOLOv5-6D ``.data`` file, so that the model trains on the seed's own datasets too."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from calibration.errors import ConfigError
from calibration.instrument import box_keypoints
from labeling.labels import FrameLabel, ObjectLabel
from labeling.reader import LabeledDataset, ObjectInfo, image_size_of, load_mesh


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
    ds = LabeledDataset(root, (ObjectInfo(kv.get("name", path.stem), diam, pts, kp3, False, faces=faces),), 3)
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
            T = np.eye(4)
            T[:3, :3] = cv2.Rodrigues(rvec)[0]
            T[:3, 3] = tvec.ravel()
            mask = img.parent.parent / "mask" / f"{img.stem}.png"
            frames.append(FrameLabel(img.stem, img, size, K, (0.0, 0.0), (ObjectLabel(int(vals[0]), T, kp),),
                                     mask if mask.is_file() else None))
        ds.splits[split] = frames
    return ds
