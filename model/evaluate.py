"""Evaluation of a model on a dataset split: predict, PnP with each image's own K, per-frame errors, the table.

Used by training (validation each epoch) and by ``eval-pose``. From the network's outputs on, it runs the same code
as ``predict-pose`` (:func:`xray6d.model.infer.detections`): what is measured is what users run.
"""

from __future__ import annotations

import numpy as np
import torch

from xray6d.dataset.labels import FrameLabel
from xray6d.dataset.reader import LabeledDataset
from xray6d.model.data import PoseDataset, collate, read_image
from xray6d.model.geometry import canonical_frames, rect_size
from xray6d.model.infer import PoseEstimator, detections
from xray6d.model.metrics import bop_diameter, extreme_points, fitness, frame_errors, summarise
from xray6d.model.network import decode_all
from xray6d.model.register import Mesh


@torch.no_grad()
def evaluate(model: torch.nn.Module | PoseEstimator, ds: LabeledDataset, frames: list[FrameLabel], img: int,
             batch: int = 8, device: str | torch.device = "cpu", progress=None, bop: bool = True,
             fiducials: str = "refine", registration: str = "off") -> tuple[list[dict], dict]:
    """Per-frame rows (frame, class, confidence, errors, poses) and the summary per class name.

    ``model``: the network (eager, on ``device``), or a :class:`xray6d.model.infer.PoseEstimator` to measure the engine
    it runs (``eval-pose --engine``); its own fiducial and registration modes are not used, these arguments are.

    ``bop``: also BOP's MSSD and MSPD per frame and their average recalls (``ar_mssd``, ``ar_mspd``); training's
    per-epoch validation leaves them out (a screw's 360 symmetries cost ~50 ms a frame). ``fiducials``: how
    classes with fiducials read them in the source image (:func:`xray6d.model.infer.detections`), as predict-pose does;
    ``registration`` ``on``: the other classes' poses are registered to it (seconds a frame on 2 cores, so
    training's per-epoch validation leaves it off).

    Each labeled object is matched to the best prediction of its class; no prediction counts as a miss.
    """
    if isinstance(model, PoseEstimator):
        anchors = model.anchors

        def forward(imgs: torch.Tensor) -> list[torch.Tensor]:
            return model.raw(imgs.numpy())
    else:
        model.eval()
        det = model.module.detect if hasattr(model, "module") else model.detect
        anchors = det.anchors.detach().cpu()

        def forward(imgs: torch.Tensor) -> list[torch.Tensor]:
            return [r.float().cpu() for r in model(imgs.to(device))]
    rows: list[dict] = []
    objects = ds.objects
    syms = [o.symmetry.rotations() for o in objects]
    hulls = [extreme_points(o.points_mm) for o in objects]
    read = ds.channels == 1 and ((fiducials != "off" and any(o.fiducials is not None for o in objects))
                                 or (registration == "on" and any(Mesh.of(o) is not None for o in objects)))
    done = 0
    for imgs, _, Ks, idx in _batches(frames, ds.channels, img, batch):
        kp, conf, cls = (t.numpy() for t in decode_all(forward(imgs), anchors))
        for b, i in enumerate(idx.tolist()):
            fr = frames[i]
            K = Ks[b].numpy().astype(np.float64)
            # What predict-pose would report for this image (the input is A x with A = K_input K^-1).
            image = read_image(fr.image_path, ds.channels) if read else None
            found = {d.class_id: d for d in detections(kp[b], conf[b], cls[b], K, K @ np.linalg.inv(fr.K), objects,
                                                       0.0, image, fiducials, registration)}
            # Keypoint errors of a class with a continuous symmetry are against the keypoints of the pose the view
            # determines, which is what the network learns (model.geometry.canonical_pose); ADD-S is the same.
            canon = canonical_frames([fr], ds.objects)[0].objects
            for o, oc in zip(fr.objects, canon):
                info = ds.objects[o.class_id]
                d = found.get(o.class_id)
                T = None if d is None else d.T_src_from_obj
                err = frame_errors(info.points_mm, fr.K, o.T_src_from_obj, T, info.symmetry,
                                   fr.image_size[0] if bop else None, syms[o.class_id], hulls[o.class_id])
                if d is not None:
                    dist = np.linalg.norm(d.keypoints_px - oc.keypoints_px, axis=1)
                    err.update(kp_px=float(dist.mean()), centre_px=float(dist[0]))
                else:
                    err.update(kp_px=float("inf"), centre_px=float("inf"))
                rows.append({"frame": fr.frame, "class": info.name, "confidence": 0.0 if d is None else d.confidence,
                             **err, "T_gt": o.T_src_from_obj, "T_pred": T})
        done += len(idx)
        if progress:
            progress(done, len(frames))
    summary = {}
    for info, hull in zip(ds.objects, hulls):
        mine = [r for r in rows if r["class"] == info.name]
        if mine:
            summary[info.name] = summarise(mine, info.diameter_mm, info.symmetric, bop_diameter(hull))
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
    """Mean of :func:`xray6d.model.metrics.fitness` over the classes."""
    vals = [fitness(s) for s in summary.values()]
    return float(np.mean(vals)) if vals else 0.0
