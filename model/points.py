"""The point stage: a second network of the bundled module that finds an instrument's fiducials in a window at
about the source's own pixel scale, as heatmaps, to a fraction of a pixel; the pose is then solved on them.

Why a second network. The box keypoints that YOLOv5-6D regresses from one grid cell reached 16 px in the zoom-in
window after an hour of this CPU (bench/RESULTS.md), where the cube's true pose needs a fraction of a pixel: its
depth shows only as scale, 0.1 d moving a keypoint by 0.3 px. Dense heatmaps with a sub-cell offset (CenterNet's
head) learn a steel ball's centre to a tenth of a pixel in minutes, because each output pixel answers only for
what it sees, and the balls look alike, so one map holds all of a class's balls: no order, hence no symmetry for
the network to resolve. Which ball is which follows from the geometry (:func:`xray6d.model.fiducials.resolve` with
the points in place of the image's blobs): the pose P3P finds on three points that explains them all, or else the
pose among those the body cannot tell apart (:func:`xray6d.model.geometry.view_poses`) whose balls the points fit
best, re-solved on them. No pixel
of the X-ray is read by anything but a network: this is the network's pose, not a refinement.

The network (:class:`PointNet`) is a small U-Net: four strided levels (1/2 to 1/16), skips, and at 1/2 of the
window ``3 M`` outputs for ``M`` maps, one per class: a peak logit and the sub-pixel offset (dx, dy) of the point
from that output pixel's centre, in output pixels. Targets (:func:`point_targets`): a Gaussian of :data:`SIGMA`
output pixels at each point, 1 at its nearest output pixel, the offset at the 3 x 3 pixels around it. Loss
(:func:`point_loss`): CenterNet's penalty-reduced focal loss on the logits plus L1 on the offsets.

A checkpoint with the stage holds it under ``points``: ``net`` (:class:`PointConfig`), ``model`` (EMA weights),
``img`` (the window's side, px) and ``context`` (the window over the box keypoints' extent); the stages it runs
after (``net``, ``model``, ``img`` and, where trained, ``zoom``) stay as they were, so one ``best.pt`` runs all.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from xray6d.calibration.xray import project
from xray6d.model.axis import KINDS as AXIS_KINDS, MAPS as AXIS_MAPS, POINTS as AXIS_POINTS, AxisFit, AxisProfile, \
    axis_profile, consensus, distinct, solve_axes
from xray6d.model.geometry import apply_affine_2d, zoom_matrix
from xray6d.model.config import VIEWS, check_views
from xray6d.model.data import relevel, resample, to_chw
from xray6d.model.network import Conv, module_forward

#: The default window: 256 px, 1.5 times the first stage's box keypoints' extent (as the zoom-in's).
POINTS_IMG = 256
POINTS_CONTEXT = 1.5
#: output pixels per window pixel: the maps are at half the window's resolution
STRIDE = 2
#: the targets' Gaussian, output pixels
SIGMA = 1.0
#: how precise a trained point stage's points are, window px: their p90 distance from the truth over the
#: validation windows of the 60-minute cube run (0.10-0.12 over its last epochs, bench/RESULTS.md); the pose's fit
#: on them is judged against it (:func:`xray6d.model.fiducials.resolve`, ``precision_px``)
PRECISION_PX = 0.12
#: a peak counts as a point above this probability; at most :data:`TOP` a map
THRESHOLD = 0.2
TOP = 12
#: Beside the window the first stage's keypoints give, windows this many times larger are read for a class of
#: revolution's first poses (:meth:`PointStage.axis`): a first stage that squashes a screw seen along its axis, or
#: cut by the image's edge, puts its keypoints within a fraction of its box, and the window then holds only part
#: of it (in 117 of the 180 validation frames of the 60-minute screw run the larger windows give another pose).
GROW = (2.0, 4.0)
#: A class of revolution's pose is solved in :data:`xray6d.model.config.VIEWS` windows by default
#: (:meth:`PointStage.axis`): turned evenly over a full turn, each at the two sides of VIEW_SCALES, the training's
#: jitter of both.
VIEW_SCALES = (0.9, 1.1)
#: Where the first windows leave several starts, each one's probe: this many of its views' turns, evenly spread, at
#: each scale (4 of 12 windows by default).
PROBE_TURNS = 2


def point_layout(objects) -> list[tuple[int, int]]:
    """Per class of ``objects`` (:class:`xray6d.calibration.instrument.ObjectModel`), its maps as (first, count): one
    for a class with fiducials (its balls look alike), :data:`xray6d.model.axis.MAPS` for one of revolution (a
    screw: :mod:`xray6d.model.axis`), none for any other."""
    out, first = [], 0
    for o in objects:
        n = 1 if o.fiducials is not None else AXIS_MAPS if axis_profile(o) is not None else 0
        out.append((first, n))
        first += n
    return out


def point_slots(objects) -> int:
    """E: the most points a target row of ``objects`` holds (a class's fiducials, or the six of a screw's view)."""
    return max([len(o.fiducials.centres_mm) if o.fiducials is not None else
                AXIS_POINTS if axis_profile(o) is not None else 0 for o in objects], default=0)


def slot_maps(layout: list[tuple[int, int]], classes: np.ndarray, slots: int) -> np.ndarray:
    """(T, E) the map each target point of rows of ``classes`` (T,) belongs to (-1: no map)."""
    out = np.full((len(classes), slots), -1, dtype=np.int64)
    for row, c in enumerate(np.asarray(classes, dtype=np.int64)):
        first, n = layout[c]
        if n == 1:
            out[row] = first
        elif n == AXIS_MAPS:
            out[row, :AXIS_POINTS] = first + np.asarray(AXIS_KINDS)
    return out


@dataclass(frozen=True)
class PointConfig:
    """What defines a :class:`PointNet`: input ``channels``, ``maps`` (:func:`point_layout`: one for a class with
    fiducials, four for a screw), ``width`` (channels of the first level; the others 2, 4 and 8 times it) and
    ``relevel``: whether its X-ray windows have their median taken out (:func:`xray6d.model.data.relevel`), in
    training and at inference alike. Checkpoints from before it were trained on windows as they come."""

    channels: int
    maps: int
    width: int = 16
    relevel: bool = False

    def to_dict(self) -> dict:
        return {"channels": self.channels, "maps": self.maps, "width": self.width, "relevel": self.relevel}

    @classmethod
    def from_dict(cls, d: dict) -> "PointConfig":
        return cls(int(d["channels"]), int(d["maps"]), int(d.get("width", 16)), bool(d.get("relevel", False)))


class PointNet(nn.Module):
    """(B, C, H, W) float in [0, 1] (about [-1, 1] where ``cfg.relevel``), H and W multiples of 16 ->
    (B, 3 M, H / 2, W / 2): per map a peak logit, then the offset (dx, dy) in output pixels."""

    def __init__(self, cfg: PointConfig):
        super().__init__()
        self.cfg = cfg
        w = cfg.width
        self.e0 = nn.Sequential(Conv(cfg.channels, w, 3, 2), Conv(w, w, 3))  # 1/2
        self.e1 = nn.Sequential(Conv(w, 2 * w, 3, 2), Conv(2 * w, 2 * w, 3))  # 1/4
        self.e2 = nn.Sequential(Conv(2 * w, 4 * w, 3, 2), Conv(4 * w, 4 * w, 3))  # 1/8
        self.e3 = nn.Sequential(Conv(4 * w, 8 * w, 3, 2), Conv(8 * w, 8 * w, 3), Conv(8 * w, 8 * w, 3))  # 1/16
        self.d2 = Conv(8 * w + 4 * w, 4 * w, 3)
        self.d1 = Conv(4 * w + 2 * w, 2 * w, 3)
        self.d0 = nn.Sequential(Conv(2 * w + w, w, 3), Conv(w, w, 3))
        self.out = nn.Conv2d(w, 3 * cfg.maps, 1)
        with torch.no_grad():
            # Few pixels hold a point: start every one at p = 0.01 (CenterNet's prior), offsets at zero.
            self.out.bias.zero_()
            self.out.bias[0::3].fill_(-4.6)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        a = self.e0(x)
        b = self.e1(a)
        c = self.e2(b)
        d = self.e3(c)
        u = self.d2(torch.cat((F.interpolate(d, scale_factor=2.0), c), 1))
        u = self.d1(torch.cat((F.interpolate(u, scale_factor=2.0), b), 1))
        u = self.d0(torch.cat((F.interpolate(u, scale_factor=2.0), a), 1))
        with torch.autocast(x.device.type, enabled=False):
            # fp32 under autocast: the offsets are a fraction of a pixel
            return self.out(u.float())


def build_points(rec: dict, path=None) -> PointNet:
    """The point network of a checkpoint's ``points`` entry with its weights, in eval mode; weights that do not
    fit are a :class:`xray6d.errors.ConfigError` naming the first that does not."""
    from xray6d.errors import ConfigError

    try:
        model = PointNet(PointConfig.from_dict(rec["net"]))
    except Exception as exc:  # noqa: BLE001 - a damaged section fails in many ways
        raise ConfigError(path, "weights: points.net", f"does not describe a point network ({type(exc).__name__})"
                          ) from None
    own, given = model.state_dict(), rec.get("model") if isinstance(rec.get("model"), dict) else {}
    bad = [k for k in own if k not in given or tuple(getattr(given[k], "shape", ())) != tuple(own[k].shape)]
    bad += [k for k in given if k not in own]
    if bad:
        raise ConfigError(path, "weights: points.model", f"do not fit the network it names ({len(bad)} tensors; "
                          f"first: {bad[0]})")
    model.load_state_dict(given)
    layout = rec.get("layout")
    if layout is not None:
        try:
            fits = sum(int(n) for _, n in layout) == model.cfg.maps
        except (TypeError, ValueError):
            fits = False
        if not fits:
            raise ConfigError(path, "weights: points.layout", f"does not split the network's {model.cfg.maps} maps "
                              "among the classes: (first map, count) per class")
    for c, a in (rec.get("axes") or {}).items():
        try:
            AxisProfile.from_record(a)
        except (KeyError, TypeError, ValueError):
            raise ConfigError(path, f"weights: points.axes.{c}", "is not an axis profile (axis, head_s, tip_s, "
                              "rim_s, rim_r, shaft_s, shaft_r)") from None
    return model.eval()


def point_targets(points: torch.Tensor, images: torch.Tensor, maps: torch.Tensor, shape: tuple[int, int, int, int],
                  stride: int = STRIDE, sigma: float = SIGMA) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Targets of one batch: ``points`` (T, E, 2) window px (NaN rows skipped) of target rows whose image index is
    ``images`` (T,) and map ``maps`` (T,), or (T, E) a map per point (-1: none); ``shape`` (B, M, h, w) of the
    maps. Returns the heatmap (B, M, h, w) in [0, 1], the offsets (B, M, 2, h, w) and their mask (B, M, h, w):
    the 3 x 3 output pixels around each point."""
    B, M, h, w = shape
    heat = torch.zeros(shape)
    offset = torch.zeros(B, M, 2, h, w)
    mask = torch.zeros(shape)
    pts = points.detach().cpu().double().reshape(len(points), -1, 2)
    per = torch.as_tensor(maps).long().reshape(len(pts), -1).expand(len(pts), pts.shape[1])
    r = int(math.ceil(3 * sigma))
    for row in range(len(pts)):
        b = int(images[row])
        for p, m in zip(pts[row], per[row].tolist()):
            if m < 0 or not bool(torch.isfinite(p).all()):
                continue
            g = (p + 0.5) / stride - 0.5  # output-pixel coordinates (pixel centres at integers)
            cx, cy = int(round(float(g[0]))), int(round(float(g[1])))
            if not (0 <= cx < w and 0 <= cy < h):
                continue
            x0, x1, y0, y1 = max(cx - r, 0), min(cx + r + 1, w), max(cy - r, 0), min(cy + r + 1, h)
            yy, xx = torch.meshgrid(torch.arange(y0, y1, dtype=torch.float64), torch.arange(x0, x1,
                                                                                          dtype=torch.float64),
                                    indexing="ij")
            gauss = torch.exp(-((xx - g[0]) ** 2 + (yy - g[1]) ** 2) / (2 * sigma ** 2)).float()
            heat[b, m, y0:y1, x0:x1] = torch.maximum(heat[b, m, y0:y1, x0:x1], gauss)
            heat[b, m, cy, cx] = 1.0
            for y in range(max(cy - 1, 0), min(cy + 2, h)):
                for x in range(max(cx - 1, 0), min(cx + 2, w)):
                    offset[b, m, 0, y, x] = float(g[0]) - x
                    offset[b, m, 1, y, x] = float(g[1]) - y
                    mask[b, m, y, x] = 1.0
    return heat, offset, mask


def point_loss(out: torch.Tensor, heat: torch.Tensor, offset: torch.Tensor, mask: torch.Tensor,
               offset_weight: float = 1.0) -> tuple[torch.Tensor, torch.Tensor]:
    """(total, parts (2,) = focal, offset): CenterNet's focal loss (alpha 2, beta 4) on the peak logits, summed and
    divided by the number of points, plus ``offset_weight`` times the mean L1 of the offsets under ``mask``."""
    B, _, h, w = out.shape
    o = out.view(B, -1, 3, h, w)
    p = torch.sigmoid(o[:, :, 0]).clamp(1e-4, 1 - 1e-4)
    pos = heat.ge(1.0).to(p.dtype)
    n = pos.sum().clamp(min=1.0)
    focal = -(torch.log(p) * (1 - p) ** 2 * pos).sum() / n - (
        torch.log(1 - p) * p ** 2 * (1 - heat) ** 4 * (1 - pos)).sum() / n
    m = mask[:, :, None]
    off = ((o[:, :, 1:] - offset).abs() * m).sum() / (2 * m.sum()).clamp(min=1.0)
    total = focal + offset_weight * off
    return total, torch.stack((focal, off)).detach()


def decode_points(out: torch.Tensor, stride: int = STRIDE, threshold: float = THRESHOLD, top: int = TOP
                  ) -> list[list[tuple[np.ndarray, np.ndarray]]]:
    """Per image, per map: (points (N, 2) window px, scores (N,)), strongest first: the local maxima of the peak
    probability over 3 x 3 above ``threshold``, at most ``top``, each moved by its offset."""
    B, _, h, w = out.shape
    o = out.detach().float().cpu().view(B, -1, 3, h, w)
    M = o.shape[1]
    p = torch.sigmoid(o[:, :, 0])
    peak = (p == _max3(p)) & (p > threshold)
    # every window's and map's peaks gathered at once, then split: a loop of small tensor operations per window and
    # map cost more than the network's output is large (15 windows of 4 maps a screw's frame)
    b, m, ys, xs = torch.nonzero(peak, as_tuple=True)
    s = p[b, m, ys, xs].numpy()
    g = torch.stack((xs + o[b, m, 1, ys, xs], ys + o[b, m, 2, ys, xs]), 1).double().numpy()
    g = (g + 0.5) * stride - 0.5
    group = (b * M + m).numpy()
    order = np.lexsort((-s, group))
    group, s, g = group[order], s[order], g[order]
    starts = np.searchsorted(group, np.arange(B * M + 1))
    res = []
    for bi in range(B):
        per = []
        for mi in range(M):
            lo, hi = starts[bi * M + mi], starts[bi * M + mi + 1]
            hi = min(hi, lo + top)
            per.append((g[lo:hi].reshape(-1, 2), s[lo:hi]))
        res.append(per)
    return res


def _max3(p: torch.Tensor) -> torch.Tensor:
    """The maximum over each pixel's 3 x 3 neighbourhood of ``p`` (..., h, w), as ``F.max_pool2d(p, 3, 1, 1)``
    gives it, bit for bit: as two 3-tap maxima, one along each axis. PyTorch's CPU pooling took 33 ms on a frame's
    screw windows' maps (17 x 4 x 128 x 128, 2 threads), this 1.7 ms."""
    q = F.pad(p, (1, 1, 1, 1), value=float("-inf"))
    h = torch.maximum(torch.maximum(q[..., :, :-2], q[..., :, 1:-1]), q[..., :, 2:])
    return torch.maximum(torch.maximum(h[..., :-2, :], h[..., 1:-1, :]), h[..., 2:, :])


@dataclass
class PointResult:
    """What the point stage found in one window: ``points_px`` (N, 2) in the source image and their ``scores``
    (N,) of the class's first map, ``maps`` the same per map of the class (a screw's four kinds:
    :data:`xray6d.model.axis.KINDS`), and ``A`` (3, 3) from the source image to the window."""

    points_px: np.ndarray
    scores: np.ndarray
    A: np.ndarray
    maps: list[tuple[np.ndarray, np.ndarray]] = field(default_factory=list)

    @property
    def precision_px(self) -> float:
        """:data:`PRECISION_PX` in source pixels."""
        return PRECISION_PX / math.sqrt(abs(float(np.linalg.det(self.A[:2, :2]))))


def default_layout(maps: int) -> list[tuple[int, int]]:
    """The layout of a checkpoint from before screws had maps: one per class."""
    return [(c, 1) for c in range(maps)]


class PointStage:
    """``stage(image, kp_src, class_id) -> PointResult | None``: the window around ``kp_src`` (9, 2), a box's
    keypoints in the source ``image`` (h, w[, 3]) float32, and the points of ``class_id``'s maps found in it.
    ``layout``: per class (first map, count) (:func:`point_layout`); ``axes``: per class of revolution its
    :class:`xray6d.model.axis.AxisProfile`; ``views``: the windows its pose is solved in (:meth:`axis`)."""

    def __init__(self, model: PointNet, img: int = POINTS_IMG, context: float = POINTS_CONTEXT,
                 device: torch.device | str = "cpu", channels_last: bool = False,
                 layout: list[tuple[int, int]] | None = None, axes: dict[int, AxisProfile] | None = None,
                 views: int = VIEWS):
        self.model, self.img, self.context = model, int(img), float(context)
        #: the windows a class of revolution's pose is solved in (:meth:`axis`)
        self.views = int(views)
        self.layout = layout if layout is not None else default_layout(model.cfg.maps)
        self.axes = dict(axes or {})
        self.forward = module_forward(model, device, channels_last)

    def __call__(self, image: np.ndarray, kp_src: np.ndarray, class_id: int) -> PointResult | None:
        if not np.all(np.isfinite(kp_src)) or class_id >= len(self.layout) or not self.layout[class_id][1]:
            return None
        A = zoom_matrix(kp_src, self.img, self.context)
        maps = self.maps_in(image, [A], class_id)[0]
        return PointResult(maps[0][0], maps[0][1], A, maps)

    def maps_in(self, image: np.ndarray, windows: list[np.ndarray], class_id: int
                ) -> list[list[tuple[np.ndarray, np.ndarray]]]:
        """``class_id``'s maps (per map: points (N, 2) source px, scores (N,)) in each of ``windows`` (A (3, 3) each,
        source image -> window) of the source ``image``, the windows run as one batch."""
        first, n = self.layout[class_id]
        if not windows:  # every view was a probe (views 4 with two probe turns)
            return []
        relevel_x = self.model.cfg.relevel and image.ndim == 2
        x = np.stack([to_chw(relevel(w) if relevel_x else w)
                      for w in (resample(image, A, (self.img, self.img)) for A in windows)])
        out = []
        for A, dec in zip(windows, decode_points(self.forward(x))):
            A_inv = np.linalg.inv(A)
            out.append([(apply_affine_2d(A_inv, pts), scores) for pts, scores in dec[first:first + n]])
        return out

    def view_windows(self, kp_src: np.ndarray, views: int) -> list[np.ndarray]:
        """The ``views`` windows (A (3, 3) each) around ``kp_src`` (9, 2): 1, the plain one; an even count, turned
        evenly over a full turn about its centre, each at the scales :data:`VIEW_SCALES`."""
        check_views(views)
        if views == 1:
            return [zoom_matrix(kp_src, self.img, self.context)]
        kp = np.asarray(kp_src, dtype=np.float64)
        return [zoom_matrix(kp[0] + scale * (kp - kp[0]), self.img, self.context, turn_deg=turn)
                for scale in VIEW_SCALES for turn in np.arange(views // 2) * 720.0 / views]

    def axis(self, image: np.ndarray, kp_src: np.ndarray, class_id: int, K: np.ndarray, keypoints_mm: np.ndarray,
             T_start: np.ndarray, views: int | None = None) -> AxisFit | None:
        """A class of revolution's pose from its points (:func:`xray6d.model.axis.solve_axis`), or None.

        First the poses in the window around ``kp_src`` (9, 2) px of the source ``image`` and in the :data:`GROW`
        times larger ones, run as one batch; those that disagree (:func:`xray6d.model.axis.distinct`) are the
        starts. Each start's box (``keypoints_mm`` (9, 3) in ``obj``, projected with ``K`` (3, 3) of the source)
        gives ``views`` windows (:meth:`view_windows`), whose fits are brought to one
        (:func:`xray6d.model.axis.consensus`). Where the starts are several, a quarter of each one's views
        (:data:`PROBE_TURNS` turns at both scales) is read first, and only the start whose probe agrees most goes
        on to the rest of its views. With one view, the start of the lowest residual. ``views`` None: the stage's
        :attr:`views`.

        Why the starts' boxes: the stage was trained on windows jittered about the true box, and a first stage's
        box is off by more than that where its depth is (PnP on a thin object's keypoints); the fit's box is not,
        since its image is the points'. Why several starts: a first stage that squashes a screw seen along its
        axis leaves a window that holds only part of it, and the part may still give a pose, metres off, with a
        residual as low as the true one's; the views around a wrong pose agree less. Why several views: one
        window's width is read to about 0.8 % (median), where 0.1d of the screw's depth is 0.5 %; the views' errors
        are mostly their own. On the 60-minute screw run, the network alone, ADD-S 0.1d val / phantom test: 58.9 %
        val in the first window; 87.2 / 80.5 % over 12 views around the first window's pose; 89.4 / 83.5 % from
        the starts (bench/RESULTS.md)."""
        prof = self.axes.get(class_id)
        if prof is None or not np.all(np.isfinite(kp_src)):
            return None
        views = self.views if views is None else views
        check_views(views)

        def solved(windows):
            return [f for f in solve_axes(K, prof, self.maps_in(image, windows, class_id), T_start) if f is not None]

        kp = np.asarray(kp_src, dtype=np.float64)
        starts = distinct(solved([zoom_matrix(kp[0] + grow * (kp - kp[0]), self.img, self.context)
                                  for grow in (1.0,) + GROW]), prof)
        if not starts:
            return None

        turns = views // 2
        # view_windows lists each scale's turns in order: the probe is PROBE_TURNS of them, evenly spread, per scale
        probe = sorted({scale * turns + turn * turns // PROBE_TURNS for scale in range(len(VIEW_SCALES))
                        for turn in range(PROBE_TURNS)}) if turns >= PROBE_TURNS and len(starts) > 1 else []
        chosen = None
        for start in starts if probe else starts[:1]:
            windows = self.view_windows(project(K, start.T_src_from_obj, keypoints_mm), views)
            fits = solved([windows[i] for i in probe]) if probe else []
            c = consensus(fits, prof, T_start)
            key = (-(c.agreeing if c else 0), c.residual_px if c else np.inf)
            if chosen is None or key < chosen[0]:
                chosen = (key, start, windows, fits)
        _, start, windows, fits = chosen
        fits = fits + solved([w for i, w in enumerate(windows) if i not in probe])
        return consensus(fits, prof, T_start) or start

    @classmethod
    def from_checkpoint(cls, ckpt: dict, device: torch.device | str = "cpu", fast: bool = False,
                        views: int = VIEWS) -> "PointStage | None":
        """The stage a checkpoint holds under ``points``, or None. ``fast``: Conv+BN fused, channels-last."""
        rec = ckpt.get("points")
        if not rec:
            return None
        from xray6d.model.network import fast_inference

        model = build_points(rec).to(device)
        layout = [tuple(int(x) for x in pair) for pair in rec["layout"]] if rec.get("layout") else None
        axes = {int(c): AxisProfile.from_record(a) for c, a in (rec.get("axes") or {}).items()}
        return cls(fast_inference(model) if fast else model, rec["img"], rec["context"], device, fast, layout, axes,
                   views)
