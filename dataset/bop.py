"""The BOP layout of a dataset (``D/bop/``), as bop_toolkit's loaders and ``check_results_bop19.py`` read it.

    bop/camera.json                  a nominal camera (the first frame's K); per-image K is in scene_camera.json
    bop/models/obj_000001.ply        meshes in mm; models_info.json with diameter, extent and symmetries
    bop/<split>/000000/              split = train, val or test, one scene each
        gray/000000.png              the 8-bit X-ray (a hard link to images/F.png where possible)
        mask/000000_000000.png       per instance, 0/255, the whole silhouette
        mask_visib/000000_000000.png per instance, the visible part (X-rays do not occlude: the same as mask)
        scene_camera.json  scene_gt.json (mm)  scene_gt_info.json (with each label's predicted error,
                                     where labeling gave one: ``pose_sigma``)
    bop/test_targets_bop19.json      the instances of the test split (else of val) to evaluate
    bop/frame_ids.json               {split: {im_id: frame id}} to trace an image back to the session

Everything here is rebuilt from the dataset's own files (labels, masks, images) on every export, in
``bop.partial/`` swapped in at the end; being derived, its files skip the per-file fsync of the primary ones.
"""

from __future__ import annotations

import json
import os
import shutil
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import cv2
import numpy as np

from xray6d.calibration.instrument import InstrumentModel, Symmetry
from xray6d.dataset.labels import LABEL_COLUMNS, frame_from_rows, parse_label_file
from xray6d.png import png_bytes

SCENE = "000000"


def _link(src: Path, dst: Path) -> None:
    try:
        os.link(src, dst)  # same bytes; a hard link keeps the export's size down
    except OSError:
        shutil.copyfile(src, dst)


def _bbox(mask: np.ndarray) -> list[int]:
    """[x, y, w, h] of the nonzero pixels of a uint8 mask; BOP's [-1, -1, -1, -1] for an instance with none."""
    x, y, w, h = cv2.boundingRect(mask)
    return [-1, -1, -1, -1] if w == 0 else [int(x), int(y), int(w), int(h)]


def _instance_masks(path: Path, count: int, scene: Path, im_id: int) -> list[tuple[int, list[int]]]:
    """Write ``mask/`` and ``mask_visib/`` of the ``count`` instances of one image from the dataset's mask
    ``path`` (0 background, k + 1 on instance k; an empty mask where it is missing); returns (pixel count, bbox)
    of each."""
    full = cv2.imread(str(path), cv2.IMREAD_UNCHANGED) if path.is_file() else None
    out = []
    for gt_id in range(count):
        m8 = (full == gt_id + 1).astype(np.uint8) * 255 if full is not None else np.zeros((1, 1), np.uint8)
        name = f"{im_id:06d}_{gt_id:06d}.png"
        _write(scene / "mask" / name, png_bytes(m8, "mask"))
        _link(scene / "mask" / name, scene / "mask_visib" / name)
        out.append((int(cv2.countNonZero(m8)), _bbox(m8)))
    return out


def _dumps(obj) -> bytes:
    return json.dumps(obj, indent=1).encode()


def _write(path: Path, data: bytes) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(data)


def write_bop(root: Path, instruments: list[InstrumentModel], outer_meshes: list, splits: dict[str, list[str]],
              gt_info: dict[str, list[dict]] | None = None) -> None:
    """(Re)build ``root/bop`` from the frames listed in ``splits``; built beside and swapped in. ``gt_info``: more
    keys per frame and instance for ``scene_gt_info.json`` (labeling's predicted error of each label)."""
    root = Path(root)
    stage = root / "bop.partial"
    shutil.rmtree(stage, ignore_errors=True)
    frame_ids, targets, first_K = {}, [], None
    # The masks are most of an export's time (read, split per instance, encode: 2 ms a frame); OpenCV and numpy
    # let go of the GIL for them, so threads share them over the cores.
    with ThreadPoolExecutor(os.cpu_count() or 1) as pool:
        for split, frames in splits.items():
            scene = stage / split / SCENE
            for sub in ("gray", "mask", "mask_visib"):
                (scene / sub).mkdir(parents=True)
            cams, gts, infos = {}, {}, {}
            frame_ids[split] = {}
            masks = {}
            for im_id, frame in enumerate(frames):
                frame_ids[split][str(im_id)] = frame
                img = root / "images" / f"{frame}.png"
                _link(img, scene / "gray" / f"{im_id:06d}.png")
                rows = parse_label_file(root / "labels" / f"{frame}.txt", len(instruments))
                fl = frame_from_rows(frame, img, rows.reshape(-1, LABEL_COLUMNS), None)
                first_K = fl.K if first_K is None else first_K
                masks[im_id] = pool.submit(_instance_masks, root / "mask" / f"{frame}.png", len(fl.objects), scene,
                                           im_id)
                cams[str(im_id)] = {"cam_K": fl.K.ravel().tolist(), "depth_scale": 1.0}
                gts[str(im_id)] = [{"obj_id": ob.class_id + 1, "cam_R_m2c": ob.T_src_from_obj[:3, :3].ravel().tolist(),
                                    "cam_t_m2c": ob.T_src_from_obj[:3, 3].tolist()} for ob in fl.objects]
                if split == ("test" if "test" in splits else "val"):
                    counts: dict[int, int] = {}
                    for ob in fl.objects:
                        counts[ob.class_id + 1] = counts.get(ob.class_id + 1, 0) + 1
                    targets += [{"im_id": im_id, "inst_count": c, "obj_id": o, "scene_id": int(SCENE)}
                                for o, c in sorted(counts.items())]
            for im_id, frame in enumerate(frames):
                extra = (gt_info or {}).get(frame, [])
                infos[str(im_id)] = [{"bbox_obj": box, "bbox_visib": box, "px_count_all": n, "px_count_valid": n,
                                      "px_count_visib": n, "visib_fract": 1.0 if n else 0.0,
                                      **(extra[gt_id] if gt_id < len(extra) else {})}
                                     for gt_id, (n, box) in enumerate(masks[im_id].result())]
            _write(scene / "scene_camera.json", _dumps(cams))
            _write(scene / "scene_gt.json", _dumps(gts))
            _write(scene / "scene_gt_info.json", _dumps(infos))
    from xray6d.dataset.reader import image_size_of

    w, h = image_size_of(root / "images" / f"{next(iter(splits.values()))[0]}.png")
    _write(stage / "camera.json", _dumps({"cx": first_K[0, 2], "cy": first_K[1, 2], "fx": first_K[0, 0],
                                                      "fy": first_K[1, 1], "width": w, "height": h,
                                                      "depth_scale": 1.0}))
    _write(stage / "test_targets_bop19.json", _dumps(targets))
    _write(stage / "frame_ids.json", _dumps(frame_ids))
    info = {}
    for k, inst in enumerate(instruments):
        lo, hi = inst.bbox_mm
        entry = {"diameter": float(inst.diameter_mm), "min_x": float(lo[0]), "min_y": float(lo[1]),
                 "min_z": float(lo[2]), "size_x": float(hi[0] - lo[0]), "size_y": float(hi[1] - lo[1]),
                 "size_z": float(hi[2] - lo[2])}
        sym = Symmetry.from_spec(inst.symmetry)
        if sym.kind == "continuous":
            entry["symmetries_continuous"] = [{"axis": list(sym.axis), "offset": [0.0, 0.0, 0.0]}]
        elif sym.kind == "discrete":
            entry["symmetries_discrete"] = [T.ravel().tolist() for T in sym.transforms]
        info[str(k + 1)] = entry
        _write(stage / "models" / f"obj_{k + 1:06d}.ply", outer_meshes[k].export(file_type="ply"))
    _write(stage / "models" / "models_info.json", _dumps(info))
    old = root / "bop.old"
    shutil.rmtree(old, ignore_errors=True)
    if (root / "bop").exists():
        os.replace(root / "bop", old)
    os.replace(stage, root / "bop")
    shutil.rmtree(old, ignore_errors=True)
