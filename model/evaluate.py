"""Evaluation of a model on a dataset split: predict, PnP with each image's own K, per-frame errors, the table.

Used by training (validation each epoch) and by ``eval-pose``. From the network's outputs on, it runs the same code
as ``predict-pose`` (:func:`xray6d.model.infer.detections`): what is measured is what users run.
"""

from __future__ import annotations

import numpy as np
import torch

from xray6d.dataset.labels import FrameLabel
from xray6d.dataset.reader import LabeledDataset
from xray6d.model.data import STAGES, PoseDataset, collate, read_image
from xray6d.model.geometry import rect_size, view_poses, view_rotation_error_deg
from xray6d.model.infer import CONF_THRES, PoseEstimator, detections, preprocess
from xray6d.model.metrics import add, add_s, bop_diameter, extreme_points, fitness, frame_errors, summarise
from xray6d.model.points import PointStage
from xray6d.model.zoom import ZoomStage
from xray6d.model.network import decode_all
from xray6d.model.register import Mesh


@torch.no_grad()
def evaluate(model: torch.nn.Module | PoseEstimator, ds: LabeledDataset, frames: list[FrameLabel], img: int,
             batch: int = 8, device: str | torch.device = "cpu", progress=None, bop: bool = True,
             fiducials: str = "off", registration: str = "off", zoom: ZoomStage | None | bool = True,
             first_cache: dict | None = None, conf_thres: float = CONF_THRES,
             points: PointStage | None | bool = True) -> tuple[list[dict], dict]:
    """Per-frame rows (frame, class, confidence, errors, poses) and the summary per class name.

    ``model``: the whole-frame network (eager, on ``device``), or a :class:`xray6d.model.infer.PoseEstimator` to
    measure the engine it runs (``eval-pose --engine``); its own refinement modes are not used, these arguments are.
    ``zoom``: the zoom-in stage (:class:`xray6d.model.zoom.ZoomStage`) that runs after it, True for the
    estimator's own (where its checkpoint has one), None or False for the whole-frame stage alone. ``points``
    likewise: the point stage (:class:`xray6d.model.points.PointStage`) after them, or the estimator's own.

    ``bop``: also BOP's MSSD and MSPD per frame and their average recalls (``ar_mssd``, ``ar_mspd``); training's
    per-epoch validation leaves them out (a screw's 360 symmetries cost ~50 ms a frame). ``fiducials`` and
    ``registration``: the optional refinements (:func:`xray6d.model.infer.detections`), as ``predict-pose
    --refine`` runs them; where either is on, each class's summary also holds ``network``, the same table for the
    network's own poses, so that the refinement's gain is read beside it.

    Each summary holds, besides the paper's table, ``add_0.1d_view`` and ``rot_view_deg_median``: ADD at 0.1 d and
    the rotation error modulo the poses the view of the last stage that ran cannot tell apart
    (:func:`xray6d.model.geometry.view_poses`; the whole frame's 48 for a cube, the true pose after the zoom-in), the
    measure of whether the network learnt what its input shows.

    ``first_cache``: a dict kept between calls on the same frames and whole-frame model (training's validation of
    the zoom-in stage, whose first stage is fixed): the first stage's decoded outputs are computed once.

    Each labeled object is matched to the best prediction of its class; one whose score is not above
    ``conf_thres`` is a miss, as ``predict-pose`` leaves it out (the row's ``confidence`` is its score all the same).
    A :class:`PoseEstimator` reads each frame as ``predict-pose`` does, one by one: its DICOM where the dataset has
    one (``dicom/<frame>.dcm``), else its image, so that the two commands see the same pixels; an eager model
    (training's validation) reads the images in batches.
    """
    if isinstance(model, PoseEstimator):
        zoom = model.zoom if zoom is True else (zoom or None)
        points = model.points if points is True else (points or None)
        stage_one = _estimator_stage(frames, model, ds.channels)
    else:
        zoom = None if zoom is True else (zoom or None)
        points = None if points is True else (points or None)
        model.eval()
        det = model.module.detect if hasattr(model, "module") else model.detect
        anchors = det.anchors.detach().cpu()

        def forward(imgs: torch.Tensor) -> list[torch.Tensor]:
            return [r.float().cpu() for r in model(imgs.to(device))]
        stage_one = _first_stage(frames, ds.channels, img, batch, forward, anchors, first_cache)
    rows: list[dict] = []
    net_rows: list[dict] = []
    refined = fiducials != "off" or registration == "on"
    objects = ds.objects
    stage = "whole" if zoom is None and points is None else "zoom"
    syms = [o.symmetry.rotations() for o in objects]
    hulls = [extreme_points(o.points_mm) for o in objects]
    read = zoom is not None or points is not None or (ds.channels == 1 and (
        (fiducials != "off" and any(o.fiducials is not None for o in objects))
        or (registration == "on" and any(Mesh.of(o) is not None for o in objects))))
    done = 0
    for idx, decoded in stage_one:
        for i, (kp, conf, cls, K, A, image) in zip(idx, decoded):
            fr = frames[i]
            # What predict-pose would report for this image (the input is A x with A = K_input K^-1), its score
            # kept for the row where it is not above the threshold.
            if image is None and read:
                image = read_image(fr.image_path, ds.channels)
            scored = {d.class_id: d for d in detections(kp, conf, cls, K, A, objects, 0.0, image, fiducials,
                                                        registration, zoom, points)}
            for o in fr.objects:
                info = objects[o.class_id]
                best = scored.get(o.class_id)
                d = best if best is not None and best.confidence > conf_thres else None
                views = view_poses(o.T_src_from_obj, info, **STAGES[stage])
                poses = [("final", None if d is None else d.T_src_from_obj)]
                if refined:
                    poses.append(("network", None if d is None else d.T_network))
                for which, T in poses:
                    err = frame_errors(info.points_mm, fr.K, o.T_src_from_obj, T, info.symmetry,
                                       fr.image_size[0] if bop and which == "final" else None, syms[o.class_id],
                                       hulls[o.class_id])
                    err.update(_view_errors(info, fr.K, views, T, d))
                    row = {"frame": fr.frame, "class": info.name,
                           "confidence": 0.0 if best is None else best.confidence, **err, "T_gt": o.T_src_from_obj,
                           "T_pred": T}
                    (rows if which == "final" else net_rows).append(row)
        done += len(idx)
        if progress:
            progress(done, len(frames))
    summary = {}
    for info, hull in zip(objects, hulls):
        mine = [r for r in rows if r["class"] == info.name]
        if mine:
            summary[info.name] = _summary(mine, info, hull)
            if refined:
                summary[info.name]["network"] = _summary([r for r in net_rows if r["class"] == info.name], info,
                                                         hull)
    return rows, summary


def _view_errors(info, K: np.ndarray, views: np.ndarray, T: np.ndarray | None, d) -> dict:
    """Errors modulo the poses ``views`` (G, 4, 4) the view cannot tell apart: ADD to the nearest (ADD-S for a
    class of revolution, whose views are canonical members at a turn about its axis that no stage is asked for), the
    rotation error to the nearest, and the keypoints' mean and centroid distance (source px) to the nearest's."""
    inf = float("inf")
    if T is None or d is None:
        return {"add_view_mm": inf, "rot_view_deg": inf, "kp_px": inf, "centre_px": inf}
    from xray6d.calibration.xray import project

    dist_fn = add_s if info.symmetry.continuous_axis is not None else add
    add_view = min(dist_fn(info.points_mm, P, T) for P in views)
    kp = np.stack([project(K, P, info.keypoints_mm) for P in views])
    dist = np.linalg.norm(kp - d.keypoints_px[None], axis=2)  # (G, 9)
    g = int(np.argmin(dist.mean(1)))
    return {"add_view_mm": float(add_view),
            "rot_view_deg": view_rotation_error_deg(T[:3, :3], views, info.symmetry.continuous_axis),
            "kp_px": float(dist[g].mean()), "centre_px": float(dist[g, 0])}


def _summary(rows: list[dict], info, hull: np.ndarray) -> dict:
    """:func:`xray6d.model.metrics.summarise` plus the figures modulo the view."""
    s = summarise(rows, info.diameter_mm, info.symmetric, bop_diameter(hull))
    v = np.array([r["add_view_mm"] for r in rows], dtype=float)
    # over the detected frames, as the other error statistics are (a miss has no angle)
    r = np.array([r["rot_view_deg"] for r in rows if r["detected"]], dtype=float)
    s["add_0.1d_view"] = 100.0 * float(np.mean(v < 0.1 * info.diameter_mm)) if len(v) else 0.0
    s["rot_view_deg_median"] = float(np.median(r)) if len(r) else float("nan")
    return s


def source_image_path(fr: FrameLabel):
    """The file ``predict-pose`` would be given for a dataset frame: its DICOM (``dicom/<frame>.dcm``, the
    stored pixels) where the dataset has one, else its image."""
    dcm = fr.image_path.parent.parent / "dicom" / f"{fr.frame}.dcm"
    return dcm if dcm.is_file() else fr.image_path


def _estimator_stage(frames: list[FrameLabel], est: PoseEstimator, channels: int):
    """([frame index], [(kp, conf, cls, K_input, A, image)]) frame by frame, as :meth:`PoseEstimator.predict`
    runs: the frame's source image letterboxed, the engine's forward, decoding."""
    for i, fr in enumerate(frames):
        image = read_image(source_image_path(fr), channels)
        x, A = preprocess(image, est.img)
        kp, conf, cls = est.decode(est.raw(x[None]))
        yield [i], [(kp[0], conf[0], cls[0], A @ fr.K, A, image)]


def _first_stage(frames: list[FrameLabel], channels: int, img: int, batch: int, forward, anchors,
                 cache: dict | None):
    """(frame indices, [(kp (N, 9, 2), conf (N,), cls (N, nc), K_input (3, 3), A (3, 3), None) per frame]) batch
    by batch: the whole-frame network's decoded outputs, from ``cache`` where it holds them; A = K_input K^-1 maps
    the source image to the input."""
    if cache is not None and cache.get("n") == len(frames):
        yield from cache["batches"]
        return
    kept = []
    for imgs, _, Ks, idx in _batches(frames, channels, img, batch):
        kp, conf, cls = (t.numpy() for t in decode_all(forward(imgs), anchors))
        Kb = [Ks[b].numpy().astype(np.float64) for b in range(len(idx))]
        out = (idx.tolist(), [(kp[b], conf[b], cls[b], Kb[b], Kb[b] @ np.linalg.inv(frames[i].K), None)
                              for b, i in enumerate(idx.tolist())])
        kept.append(out)
        yield out
    if cache is not None:
        cache.update(n=len(frames), batches=kept)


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


def overall_fitness(summary: dict, key: str = "add_0.1d") -> float:
    """Mean of :func:`xray6d.model.metrics.fitness` (by ``key``) over the classes."""
    vals = [fitness(s, key) for s in summary.values()]
    return float(np.mean(vals)) if vals else 0.0
