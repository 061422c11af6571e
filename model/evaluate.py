"""Evaluation of a model on a dataset split: predict, PnP with each image's own K, per-frame errors, the table.

Used by training (validation each epoch) and by ``eval-pose``.
"""

from __future__ import annotations

import numpy as np
import torch

from labeling.labels import FrameLabel
from labeling.reader import LabeledDataset
from model.data import PoseDataset, collate
from model.geometry import solve_pnp, apply_affine_2d
from model.infer import rect_size, select
from model.metrics import fitness, frame_errors, summarise
from model.network import decode_all


def object_records(ds: LabeledDataset) -> list[dict]:
    """The ``objects`` entry of a checkpoint: what inference needs of each class, as primitives."""
    return [{"name": o.name, "diameter_mm": float(o.diameter_mm), "keypoints_mm": o.keypoints_mm.tolist(),
             "symmetric": bool(o.symmetric),
             "symmetry_axis": None if o.symmetry_axis is None else [float(v) for v in o.symmetry_axis]}
            for o in ds.objects]


@torch.no_grad()
def evaluate(model: torch.nn.Module, ds: LabeledDataset, frames: list[FrameLabel], img: int, batch: int = 8,
             device: str | torch.device = "cpu", progress=None) -> tuple[list[dict], dict]:
    """Per-frame rows (frame, class, confidence, errors, poses) and the summary per class name.

    Each labeled object is matched to the best prediction of its class; no prediction counts as a miss.
    """
    model.eval()
    det = model.module.detect if hasattr(model, "module") else model.detect
    anchors = det.anchors.detach().cpu()
    rows: list[dict] = []
    done = 0
    for imgs, _, Ks, idx in _batches(frames, ds.channels, img, batch):
        raw = model(imgs.to(device))
        kp, conf, cls = (t.numpy() for t in decode_all([r.float().cpu() for r in raw], anchors))
        for b, i in enumerate(idx.tolist()):
            fr = frames[i]
            K = Ks[b].numpy().astype(np.float64)
            best = {c: (s, j) for c, s, j in select(kp[b], conf[b], cls[b])}
            for o in fr.objects:
                info = ds.objects[o.class_id]
                s, j = best.get(o.class_id, (0.0, None))
                T = None if j is None else solve_pnp(info.keypoints_mm, kp[b, j].astype(np.float64), K)
                err = frame_errors(info.points_mm, fr.K, o.T_src_from_obj, T, info.symmetric, info.symmetry_axis)
                if j is not None:
                    # keypoints back in the source image: the input is A x with A = K_input K^-1
                    A = K @ np.linalg.inv(fr.K)
                    src_kp = apply_affine_2d(np.linalg.inv(A), kp[b, j].astype(np.float64))
                    d = np.linalg.norm(src_kp - o.keypoints_px, axis=1)
                    err.update(kp_px=float(d.mean()), centre_px=float(d[0]))
                else:
                    err.update(kp_px=float("inf"), centre_px=float("inf"))
                rows.append({"frame": fr.frame, "class": info.name, "confidence": s, **err,
                             "T_gt": o.T_src_from_obj, "T_pred": T})
        done += len(idx)
        if progress:
            progress(done, len(frames))
    summary = {}
    for info in ds.objects:
        mine = [r for r in rows if r["class"] == info.name]
        if mine:
            summary[info.name] = summarise(mine, info.diameter_mm, info.symmetric)
    return rows, summary


def _batches(frames: list[FrameLabel], channels: int, img: int, batch: int):
    """Batches of frames with one image size each, at the rectangular input size inference uses."""
    by_size: dict[tuple[int, int], list[int]] = {}
    for i, fr in enumerate(frames):
        by_size.setdefault(tuple(fr.image_size), []).append(i)
    for size, idx in by_size.items():
        sub = PoseDataset([frames[i] for i in idx], channels, img, size=rect_size(size, img))
        for imgs, t, Ks, j in torch.utils.data.DataLoader(sub, batch_size=batch, shuffle=False, num_workers=0,
                                                         collate_fn=collate):
            yield imgs, t, Ks, torch.tensor([idx[k] for k in j.tolist()])


def overall_fitness(summary: dict) -> float:
    """Mean of :func:`model.metrics.fitness` over the classes."""
    vals = [fitness(s) for s in summary.values()]
    return float(np.mean(vals)) if vals else 0.0
