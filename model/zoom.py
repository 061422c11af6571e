"""The zoom-in stage: the bundled YOLOv5-6D network run a second time on a window around the whole-frame
detection, at about the source's own pixel scale, as CDPN's and GDR-Net's dynamic zoom-in (DESIGN §9).

The whole frame at 384 px shows a 30 mm cube about 99 px across, its 2 mm balls 4 px and 0.1 d of depth as 0.17 px of
keypoint motion: no network can read the true pose there, only the set of poses the view allows
(:func:`xray6d.model.geometry.view_poses`). A window ``context`` times the detection's extent, resampled to
``img`` x ``img`` (256 px for a cube about 250 px across in a 960 px frame), keeps the balls at 6-18 px and the
perspective's cue, so this stage is trained against the true pose. K under the window is ``A K`` exactly
(:func:`xray6d.model.geometry.zoom_matrix`), so PnP needs no special case.

A checkpoint that has the stage holds it under ``zoom``: ``net``, ``model`` (EMA weights), ``img``, ``context``; the
whole-frame stage stays at the top level, so one ``best.pt`` runs both.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch

from xray6d.model.config import HYP
from xray6d.model.data import zoom_window
from xray6d.model.network import NUM_KP, decode_all, module_forward

#: The default window: 256 px square, 1.5 times the detection's larger keypoint extent (the box's corners span the
#: object, so a quarter of its size is left on each side for the first stage's error).
ZOOM_IMG = 256
ZOOM_CONTEXT = 1.5


@dataclass
class ZoomResult:
    """What the zoom-in found: ``keypoints_px`` (9, 2) in the window, its ``confidence``, ``A`` (3, 3) from the
    source image to the window, and ``fiducials_px`` (E, 2) in the window, where the stage predicts them (in no
    order: which ball is which follows from the pose they choose, :func:`xray6d.model.geometry.fiducial_pose`)."""

    keypoints_px: np.ndarray
    confidence: float
    A: np.ndarray
    fiducials_px: np.ndarray | None = None


def predicted_error_px(confidence: float, alpha: float, beta: float, diagonal_px: float) -> float:
    """The keypoint error (px of an image whose diagonal is ``diagonal_px``) that a confidence stands for: the
    inverse of the loss's target ``(exp(alpha (1 - d / d_t)) - 1) / (exp(alpha) - 1)``, ``d_t = beta`` times the
    grid's diagonal (:class:`xray6d.model.loss.PoseLoss`), which is the input's diagonal in any scale's units."""
    c = min(max(float(confidence), 0.0), 1.0)
    return beta * diagonal_px * max(1.0 - math.log1p(c * math.expm1(alpha)) / alpha, 0.0)


class ZoomStage:
    """``stage(image, kp_src, class_id) -> ZoomResult | None``: the window around ``kp_src`` (9, 2), the first
    stage's keypoints in the source ``image`` (h, w[, 3]) float32, through the network ``forward`` ((B, C, H, W)
    float32 -> raw per-scale outputs), the best prediction of ``class_id`` in it."""

    def __init__(self, forward, anchors: torch.Tensor, img: int = ZOOM_IMG, context: float = ZOOM_CONTEXT,
                 alpha: float = HYP["alpha"], beta: float = HYP["beta"], num_kp: int = NUM_KP):
        self.forward, self.anchors, self.img, self.context = forward, anchors, int(img), float(context)
        self.alpha, self.beta = float(alpha), float(beta)
        self.num_kp = int(num_kp)

    def replaces(self, first_confidence: float, source_shape: tuple, z: "ZoomResult") -> bool:
        """Whether the zoom-in's keypoints are the better estimate: the error its confidence stands for, in source
        pixels, at most the first stage's (whose input spans the source image ``source_shape`` (h, w[, c])). A
        zoom-in not yet trained gives near-zero confidence, and the first stage's pose is kept."""
        first = predicted_error_px(first_confidence, self.alpha, self.beta, math.hypot(*source_shape[:2]))
        scale = math.sqrt(abs(np.linalg.det(z.A[:2, :2])))
        return predicted_error_px(z.confidence, self.alpha, self.beta, self.img * math.sqrt(2) / scale) <= first

    def window(self, image: np.ndarray, kp_src: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """((C, img, img) float32, A (3, 3)): the window's input and its map from the source image."""
        return zoom_window(image, kp_src, self.img, self.context)

    def __call__(self, image: np.ndarray, kp_src: np.ndarray, class_id: int) -> ZoomResult | None:
        if not np.all(np.isfinite(kp_src)):
            return None
        x, A = self.window(image, kp_src)
        kp, conf, cls = decode_all(self.forward(x[None]), self.anchors, self.num_kp)
        kp, conf, cls = kp[0].numpy(), conf[0].numpy(), cls[0].numpy()
        score = conf * cls[:, class_id] if cls.shape[-1] > 1 else conf
        j = int(np.argmax(score))
        pts = kp[j].astype(np.float64)
        return ZoomResult(pts[:NUM_KP], float(score[j]), A, pts[NUM_KP:] if self.num_kp > NUM_KP else None)

    @classmethod
    def from_checkpoint(cls, ckpt: dict, device: torch.device | str = "cpu", fast: bool = False) -> "ZoomStage | None":
        """The stage a checkpoint holds under ``zoom``, or None for a whole-frame-only checkpoint. ``fast``: Conv+BN
        fused, channels-last (the ``fast`` engine's arithmetic)."""
        z = ckpt.get("zoom")
        if not z:
            return None
        from xray6d.model.checkpoint import build_model
        from xray6d.model.network import fast_inference

        model = build_model(z).to(device)
        if fast:
            model = fast_inference(model)
        hyp = {**HYP, **(ckpt.get("hyp") or {})}
        return cls(module_forward(model, device, fast), model.detect.anchors.detach().cpu(), z["img"], z["context"],
                   hyp["alpha"], hyp["beta"], model.cfg.num_kp)
