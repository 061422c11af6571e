"""The YOLOv5-6D training objective (DESIGN §9, paper § Training Objective) and the anchors it assigns against.

Targets are (T, 2 + 18 G + 2 E) rows ``image index, class, G x 9 x (x, y)`` keypoints in input pixels: the keypoints
of each of the G poses the image cannot tell apart (:func:`xray6d.model.geometry.view_poses`; G = 1 for an object
the view determines), then for a network with ``E`` extra points (the zoom-in stage's, :attr:`NetConfig.extra_kp`)
the true projections of the object's E fiducials, NaN where its class has fewer. Each target goes to every scale and
anchor whose size matches the first keypoints' extent within ``anchor_t`` (ratio either way), at the cell that holds
its centroid and the two neighbours nearest to it (the decoded centroid reaches half a cell out).

Per assignment:
- keypoint loss: L1 between decoded and target keypoints in grid units of the scale, the smallest over the G (the
  minimum over admissible assignments: the prediction is pulled to the nearest pose the image allows, never to the
  midpoint of two);
- fiducial loss (E > 0): L1 between the E decoded extra points and the fiducials' projections as a set, the smallest
  over the E! ways to pair them: the balls look alike, and which is which follows from the pose the loss would
  have the network find, so a fixed order would again ask for a discontinuous map;
- confidence target: ``c = (exp(α (1 - D / d_T)) - 1) / (exp(α) - 1)`` for ``D < d_T``, else 0, with ``D`` the mean
  L1 distance of the 9 decoded points from the target (grid units, detached) and ``d_T = β sqrt(W² + H²)`` of the
  scale's grid. The paper writes ``exp(α(1 - D/d_T))``, which is ``e^α`` at a perfect prediction; the normalisation
  (YOLO6D's) maps it onto [0, 1] as a BCE target must be, keeping its shape and its zero at ``D = d_T``;
- class BCE when there is more than one class.
The confidence BCE runs over every cell and anchor, weighted per scale.
"""

from __future__ import annotations

import itertools
import math

import numpy as np
import torch
from torch import nn

from xray6d.model.network import NUM_KP, STRIDES, decode_keypoints

BALANCE = (4.0, 1.0, 0.4)  # confidence-loss weight per scale, P3..P5 (YOLOv5's)


def dataset_anchors(extents_px: np.ndarray, seed: int = 0) -> tuple:
    """Nine anchors (3 scales, 3, 2) in pixels from keypoint extents (N, 2) (x-range, y-range) at the training
    input size: k-means (scipy) on the extents when there are enough distinct ones, else their quantiles; sorted
    by area so that the smallest go to stride 8."""
    from scipy.cluster.vq import kmeans

    ext = np.asarray(extents_px, dtype=np.float64).reshape(-1, 2)
    ext = ext[np.all(ext > 1, axis=1)]
    if len(ext) == 0:
        raise ValueError("no keypoint extents to compute anchors from (empty or degenerate labels)")
    if len(np.unique(np.round(ext), axis=0)) >= 18:
        rng = np.random.default_rng(seed)
        centres, _ = kmeans(ext, 9, iter=30, seed=rng)
    else:
        centres = np.empty((0, 2))
    if len(centres) < 9:
        order = np.argsort(ext.prod(1))
        q = np.linspace(0, len(ext) - 1, 9)
        centres = ext[order][np.round(q).astype(int)]
    centres = centres[np.argsort(centres.prod(1))]
    return tuple(tuple(tuple(float(v) for v in a) for a in centres[3 * s:3 * s + 3]) for s in range(3))


class PoseLoss:
    """Callable ``loss(raw_outputs, targets) -> (total, parts (3,) = keypoint, confidence, class)``.

    ``hyp``: ``kp``, ``obj``, ``cls`` weights, ``alpha``, ``beta``, ``anchor_t``. ``first_weight`` w: the keypoint
    term is ``(1 - w) min_g L1_g + w L1_0``, the first target weighed beside the smallest (the zoom-in stage's true
    pose beside the whole frame's set, :func:`xray6d.model.data.stage_keypoints`); 0 for the whole frame.
    ``hyp["fiducial"]`` weighs the fiducial term against the keypoint term, for a network with extra points.
    """

    def __init__(self, model: nn.Module, hyp: dict, first_weight: float = 0.0):
        det = model.module.detect if hasattr(model, "module") else model.detect
        self.anchors = det.anchors  # (3, na, 2) grid units
        self.nc = det.nc
        self.nk = int(getattr(det, "num_kp", NUM_KP))
        self.extra = self.nk - NUM_KP
        if self.extra > 7:
            raise ValueError(f"{self.extra} fiducials; the set loss pairs at most 7 (7! = 5040 pairings)")
        # (P, E): every pairing of the E predicted points with the E fiducials
        self.perms = torch.tensor(list(itertools.permutations(range(self.extra))), dtype=torch.long)
        self.hyp = hyp
        self.first_weight = float(first_weight)
        self.bce = nn.BCEWithLogitsLoss()

    def confidence_target(self, dist: torch.Tensor, grid_wh: tuple[int, int]) -> torch.Tensor:
        alpha, beta = self.hyp["alpha"], self.hyp["beta"]
        d_t = beta * math.hypot(*grid_wh)
        c = (torch.exp(alpha * (1 - dist / d_t)) - 1) / (math.exp(alpha) - 1)
        return torch.where(dist < d_t, c, torch.zeros_like(c))

    def fiducial_l1(self, pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
        """Mean over rows of the set L1 (grid units) between ``pred`` and ``target`` (n, E, 2): the smallest over the
        pairings :attr:`perms` of the mean |pred_k - target_perm(k)|. Rows with a NaN target (a class with fewer
        fiducials, or none) are left out."""
        ok = torch.isfinite(target).all(2).all(1)
        if not bool(ok.any()):
            return pred.sum() * 0.0
        p, t = pred[ok], target[ok]
        cost = (p[:, :, None] - t[:, None]).abs().mean(-1)  # (n, E pred, E target)
        perms = self.perms.to(cost.device)
        k = torch.arange(self.extra, device=cost.device)
        paired = cost[:, k[None].expand(len(perms), -1), perms]  # (n, P, E)
        return paired.mean(-1).min(1).values.mean()

    def assign(self, raw: list[torch.Tensor], targets: torch.Tensor):
        """Per scale: (image, anchor, gy, gx) indices, the targets' keypoints (n, G, 9, 2) and fiducials (n, E, 2) in
        grid units, classes."""
        out = []
        cols = targets.shape[1] - 2 - 2 * self.extra
        for i, r in enumerate(raw):
            _, na, ny, nx, _ = r.shape
            if len(targets) == 0:
                out.append(None)
                continue
            kp = targets[:, 2:2 + cols].reshape(len(targets), -1, NUM_KP, 2) / STRIDES[i]  # (T, G, 9, 2)
            fid = targets[:, 2 + cols:].reshape(len(targets), self.extra, 2) / STRIDES[i]  # (T, E, 2)
            ext = (kp[:, 0].amax(1) - kp[:, 0].amin(1)).clamp(min=1e-3)  # (T, 2)
            ratio = ext[None] / self.anchors[i][:, None]  # (na, T, 2)
            match = torch.max(ratio, 1 / ratio).amax(2) < self.hyp["anchor_t"]  # (na, T)
            a_idx, t_idx = match.nonzero(as_tuple=True)
            if len(t_idx) == 0:
                out.append(None)
                continue
            c = kp[t_idx, 0, 0]  # centroids (n, 2)
            frac = c - c.floor()
            cands = [torch.zeros_like(c)]
            sel = [torch.ones(len(c), dtype=torch.bool, device=c.device)]
            # neighbour to the left/up when the centroid is in the cell's left/upper half, right/down otherwise
            for axis, size in ((0, nx), (1, ny)):
                off = torch.zeros_like(c)
                left = frac[:, axis] < 0.5
                off[:, axis] = torch.where(left, 1.0, -1.0)
                cell = c[:, axis].floor() - off[:, axis]
                cands.append(off)
                sel.append((cell >= 0) & (cell < size))
            cells, keep_a, keep_t = [], [], []
            for off, s in zip(cands, sel):
                g = (c - off).floor()
                cells.append(g[s])
                keep_a.append(a_idx[s])
                keep_t.append(t_idx[s])
            g = torch.cat(cells).long()
            a_all, t_all = torch.cat(keep_a), torch.cat(keep_t)
            gx, gy = g[:, 0].clamp(0, nx - 1), g[:, 1].clamp(0, ny - 1)
            b = targets[t_all, 0].long()
            out.append((b, a_all, gy, gx, kp[t_all], targets[t_all, 1].long(), fid[t_all]))
        return out

    def __call__(self, raw: list[torch.Tensor], targets: torch.Tensor):
        dev = raw[0].device
        lkp = torch.zeros((), device=dev)
        lobj = torch.zeros((), device=dev)
        lcls = torch.zeros((), device=dev)
        lfid = torch.zeros((), device=dev)
        for i, (r, asg) in enumerate(zip(raw, self.assign(raw, targets))):
            _, na, ny, nx, _ = r.shape
            tobj = torch.zeros(r.shape[:4], device=dev, dtype=r.dtype)
            if asg is not None:
                b, a, gy, gx, tkp, tcls, tfid = asg
                ps = r[b, a, gy, gx]  # (n, no)
                t = ps[:, :2 * self.nk].view(-1, self.nk, 2)
                cell = torch.stack((gx, gy), 1).to(t.dtype)[:, None]
                pall = decode_keypoints(t, cell, self.anchors[i][a][:, None])
                pkp = pall[:, :NUM_KP]
                if self.extra:
                    lfid = lfid + self.fiducial_l1(pall[:, NUM_KP:], tfid)
                l1 = (pkp[:, None] - tkp).abs().mean((2, 3))  # (n, G)
                best = l1.detach().argmin(1)
                w = self.first_weight
                lkp = lkp + (1.0 - w) * l1.gather(1, best[:, None]).mean() + w * l1[:, 0].mean()
                near = tkp[torch.arange(len(best), device=dev), best]
                dist = (pkp.detach() - near).abs().sum(-1).mean(-1)
                tobj[b, a, gy, gx] = self.confidence_target(dist, (nx, ny)).to(tobj.dtype)
                if self.nc > 1:
                    tc = torch.zeros_like(ps[:, 2 * self.nk + 1:])
                    tc[torch.arange(len(tcls)), tcls] = 1.0
                    lcls = lcls + self.bce(ps[:, 2 * self.nk + 1:], tc)
            lobj = lobj + BALANCE[i] * self.bce(r[..., 2 * self.nk], tobj)
        # The fiducial term joins the keypoint part: it is the keypoints' loss of the points that break the symmetry.
        lkp = lkp + float(self.hyp.get("fiducial", 1.0)) * lfid
        lkp, lobj, lcls = lkp * self.hyp["kp"], lobj * self.hyp["obj"], lcls * self.hyp["cls"]
        bs = raw[0].shape[0]
        return (lkp + lobj + lcls) * bs, torch.stack((lkp, lobj, lcls)).detach()
