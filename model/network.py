"""The YOLOv5-6D network (DESIGN §9, paper Fig. 2): CSP backbone (C3, SPPF), a BiFPN-style neck, and a keypoint head
at strides 8, 16 and 32 with three anchors each.

Per anchor and cell the head predicts ``2 * 9`` keypoint values (the box's centroid and corners; ``2 * (9 + E)``
with ``E`` extra points, the fiducials of the zoom-in stage, :attr:`NetConfig.extra_kp`), a confidence and ``nc``
class scores. Decoding, in grid units of that scale (cell ``(gx, gy)``, anchor ``(aw, ah)`` in cells):

- centroid ``2 σ(t) - 0.5 + g``: can reach half a cell beyond its own, so neighbouring cells can be trained on it;
- corner ``i`` (and each extra point): ``g + 0.5 + t_i * a``: offsets scale with the anchor, so one output range
  serves small and large objects (anchors come from the dataset's keypoint extents,
  :func:`xray6d.model.loss.dataset_anchors`).

Input is (B, C, H, W) float in [0, 1] with C = 1 (X-ray) or 3 (RGB), H and W multiples of 32.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

STRIDES = (8, 16, 32)
NUM_KP = 9

# depth multiple, width multiple (YOLOv5's n/s/m/l/x)
VARIANTS = {"n": (0.33, 0.25), "s": (0.33, 0.50), "m": (0.67, 0.75), "l": (1.0, 1.0), "x": (1.33, 1.25)}


class Conv(nn.Module):
    """Conv2d, BatchNorm, SiLU ("ConvBNSiLU" in the paper)."""

    def __init__(self, c1: int, c2: int, k: int = 1, s: int = 1, p: int | None = None):
        super().__init__()
        self.conv = nn.Conv2d(c1, c2, k, s, k // 2 if p is None else p, bias=False)
        self.bn = nn.BatchNorm2d(c2, eps=1e-3, momentum=0.03)
        self.act = nn.SiLU()

    def forward(self, x):
        return self.act(self.bn(self.conv(x)))


class Bottleneck(nn.Module):
    """BT1 (with the residual) or BT2 (without)."""

    def __init__(self, c1: int, c2: int, shortcut: bool = True):
        super().__init__()
        self.cv1 = Conv(c1, c2, 1)
        self.cv2 = Conv(c2, c2, 3)
        self.add = shortcut and c1 == c2

    def forward(self, x):
        y = self.cv2(self.cv1(x))
        return x + y if self.add else y


class C3(nn.Module):
    """CSP bottleneck with three convolutions."""

    def __init__(self, c1: int, c2: int, n: int = 1, shortcut: bool = True):
        super().__init__()
        c_ = c2 // 2
        self.cv1 = Conv(c1, c_, 1)
        self.cv2 = Conv(c1, c_, 1)
        self.cv3 = Conv(2 * c_, c2, 1)
        self.m = nn.Sequential(*(Bottleneck(c_, c_, shortcut) for _ in range(n)))

    def forward(self, x):
        return self.cv3(torch.cat((self.m(self.cv1(x)), self.cv2(x)), 1))


class SPPF(nn.Module):
    """Spatial pyramid pooling, fast: three chained 5x5 max-pools."""

    def __init__(self, c1: int, c2: int, k: int = 5):
        super().__init__()
        c_ = c1 // 2
        self.cv1 = Conv(c1, c_, 1)
        self.cv2 = Conv(c_ * 4, c2, 1)
        self.m = nn.MaxPool2d(k, 1, k // 2)

    def forward(self, x):
        x = self.cv1(x)
        y1 = self.m(x)
        y2 = self.m(y1)
        return self.cv2(torch.cat((x, y1, y2, self.m(y2)), 1))


@dataclass(frozen=True)
class NetConfig:
    """What defines a network: variant, input channels, classes, anchors ``(3 scales, 3, 2)`` in pixels, and
    ``extra_kp``: points predicted after the 9 box keypoints (the zoom-in stage's fiducials; 0 elsewhere)."""

    variant: str
    channels: int
    nc: int
    anchors: tuple
    extra_kp: int = 0

    @property
    def num_kp(self) -> int:
        return NUM_KP + self.extra_kp

    def to_dict(self) -> dict:
        return {"variant": self.variant, "channels": self.channels, "nc": self.nc,
                "anchors": [[list(map(float, a)) for a in s] for s in self.anchors], "extra_kp": self.extra_kp}

    @classmethod
    def from_dict(cls, d: dict) -> "NetConfig":
        return cls(d["variant"], int(d["channels"]), int(d["nc"]), tuple(tuple(tuple(a) for a in s)
                                                                         for s in d["anchors"]),
                   int(d.get("extra_kp", 0)))


class Detect(nn.Module):
    """The keypoint head: one 1x1 convolution per scale."""

    def __init__(self, nc: int, anchors, chs: tuple[int, int, int], num_kp: int = NUM_KP):
        super().__init__()
        self.nc = nc
        self.num_kp = int(num_kp)
        self.no = 2 * self.num_kp + 1 + nc
        self.na = len(anchors[0])
        self.register_buffer("stride", torch.tensor(STRIDES, dtype=torch.float32), persistent=False)
        # anchors in grid units of their scale
        a = torch.tensor(anchors, dtype=torch.float32) / self.stride.view(-1, 1, 1)
        self.register_buffer("anchors", a)
        self.m = nn.ModuleList(nn.Conv2d(c, self.na * self.no, 1) for c in chs)
        self._init_biases()

    def _init_biases(self):
        # Start the confidence low (few cells hold an object) so that early training is not swamped by
        # false positives -- YOLOv5's prior; keypoint offsets start at zero.
        for conv, s in zip(self.m, STRIDES):
            b = conv.bias.view(self.na, -1).detach().clone()
            b[:, 2 * self.num_kp] = math.log(8 / (640 / s) ** 2)
            b[:, 2 * self.num_kp + 1:] = math.log(0.6 / max(self.nc - 0.99, 1.0))
            conv.bias = nn.Parameter(b.view(-1))

    def forward(self, feats: list[torch.Tensor]) -> list[torch.Tensor]:
        """Raw outputs per scale, each (B, na, ny, nx, no).

        Always in fp32, under bf16 or fp16 autocast too: the keypoints are regressed to a fraction of a pixel in
        coordinates of hundreds, beyond a 16-bit float's 8 or 11 mantissa bits; the 1x1 head is ~1 % of the work.
        """
        out = []
        for i, x in enumerate(feats):
            b, _, ny, nx = x.shape
            with torch.autocast(x.device.type, enabled=False):
                y = self.m[i](x.float())
            out.append(y.view(b, self.na, self.no, ny, nx).permute(0, 1, 3, 4, 2).contiguous())
        return out


def decode_scale(raw: torch.Tensor, anchors: torch.Tensor,
                 num_kp: int = NUM_KP) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Decode one scale's raw output (B, na, ny, nx, no) with anchors (na, 2) in grid units, ``num_kp`` points a
    prediction (:attr:`NetConfig.num_kp`).

    Returns keypoints (B, na, ny, nx, num_kp, 2) in grid units, confidence logits (B, na, ny, nx) and class logits
    (B, na, ny, nx, nc).
    """
    b, na, ny, nx, _ = raw.shape
    gy, gx = torch.meshgrid(torch.arange(ny, device=raw.device, dtype=raw.dtype),
                            torch.arange(nx, device=raw.device, dtype=raw.dtype), indexing="ij")
    g = torch.stack((gx, gy), -1).view(1, 1, ny, nx, 1, 2)
    t = raw[..., :2 * num_kp].reshape(b, na, ny, nx, num_kp, 2)
    kp = decode_keypoints(t, g, anchors.view(1, na, 1, 1, 1, 2))
    return kp, raw[..., 2 * num_kp], raw[..., 2 * num_kp + 1:]


def decode_keypoints(t: torch.Tensor, cell: torch.Tensor, anchor: torch.Tensor) -> torch.Tensor:
    """Raw keypoint outputs (..., 9 [+ E], 2) to grid units, given each row's cell (x, y) and anchor (w, h) in grid
    units, both broadcastable to (..., 1, 2)."""
    centre = 2 * torch.sigmoid(t[..., :1, :]) - 0.5 + cell
    corners = cell + 0.5 + t[..., 1:, :] * anchor
    return torch.cat((centre, corners), -2)


class YoloPose(nn.Module):
    """YOLOv5-6D. ``forward`` returns the raw per-scale outputs for the loss; :meth:`predict` decodes them."""

    def __init__(self, cfg: NetConfig):
        super().__init__()
        if cfg.variant not in VARIANTS:
            raise ValueError(f"unknown variant {cfg.variant!r}; allowed: {', '.join(VARIANTS)}")
        self.cfg = cfg
        gd, gw = VARIANTS[cfg.variant]

        def c(ch):  # width multiple, kept a multiple of 8
            return max(8, int(math.ceil(ch * gw / 8) * 8))

        def n(k):
            return max(round(k * gd), 1)

        c1, c2, c3, c4, c5 = c(64), c(128), c(256), c(512), c(1024)
        # backbone
        self.stem = Conv(cfg.channels, c1, 6, 2, 2)
        self.b1 = nn.Sequential(Conv(c1, c2, 3, 2), C3(c2, c2, n(3)))
        self.b2 = nn.Sequential(Conv(c2, c3, 3, 2), C3(c3, c3, n(6)))  # P3, stride 8
        self.b3 = nn.Sequential(Conv(c3, c4, 3, 2), C3(c4, c4, n(9)))  # P4, stride 16
        self.b4 = nn.Sequential(Conv(c4, c5, 3, 2), C3(c5, c5, n(3)), SPPF(c5, c5))  # P5, stride 32
        # neck, top-down
        self.lat5 = Conv(c5, c4, 1)
        self.td4 = C3(2 * c4, c4, n(3), shortcut=False)
        self.lat4 = Conv(c4, c3, 1)
        self.td3 = C3(2 * c3, c3, n(3), shortcut=False)  # out P3
        # neck, bottom-up; BiFPN: the P4 node also takes the backbone's P4 directly
        self.down3 = Conv(c3, c3, 3, 2)
        self.bu4 = C3(c3 + c3 + c4, c4, n(3), shortcut=False)  # out P4
        self.down4 = Conv(c4, c4, 3, 2)
        self.bu5 = C3(c4 + c4, c5, n(3), shortcut=False)  # out P5
        self.up = nn.Upsample(scale_factor=2, mode="nearest")
        self.detect = Detect(cfg.nc, cfg.anchors, (c3, c4, c5), cfg.num_kp)

    def forward(self, x: torch.Tensor) -> list[torch.Tensor]:
        p3 = self.b2(self.b1(self.stem(x)))
        p4 = self.b3(p3)
        p5 = self.b4(p4)
        l5 = self.lat5(p5)
        t4 = self.td4(torch.cat((self.up(l5), p4), 1))
        l4 = self.lat4(t4)
        o3 = self.td3(torch.cat((self.up(l4), p3), 1))
        o4 = self.bu4(torch.cat((self.down3(o3), l4, p4), 1))
        o5 = self.bu5(torch.cat((self.down4(o4), l5), 1))
        return self.detect([o3, o4, o5])

    @torch.no_grad()
    def predict(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Decoded predictions over all scales: keypoints (B, N, 9 [+ E], 2) in input pixels, confidence (B, N) and
        class probabilities (B, N, nc), N = 3 * sum(ny * nx)."""
        return decode_all(self(x), self.detect.anchors, self.cfg.num_kp)


def decode_all(raw: list[torch.Tensor], anchors: torch.Tensor, num_kp: int = NUM_KP):
    """:meth:`YoloPose.predict` on raw outputs (shared with the ONNX graph, which ends at the raw outputs)."""
    kps, confs, clss = [], [], []
    for i, r in enumerate(raw):
        kp, conf, cls = decode_scale(r, anchors[i], num_kp)
        b = r.shape[0]
        kps.append(kp.reshape(b, -1, num_kp, 2) * STRIDES[i])
        confs.append(torch.sigmoid(conf).reshape(b, -1))
        clss.append(torch.sigmoid(cls).reshape(b, -1, cls.shape[-1]))
    return torch.cat(kps, 1), torch.cat(confs, 1), torch.cat(clss, 1)


def fuse_conv_bn(model: nn.Module) -> nn.Module:
    """Fold each BatchNorm into its convolution, in place, for inference (the model must be in eval mode)."""
    for m in model.modules():
        if isinstance(m, Conv) and isinstance(m.bn, nn.BatchNorm2d):
            conv, bn = m.conv, m.bn
            w = conv.weight
            scale = bn.weight / torch.sqrt(bn.running_var + bn.eps)
            fused = nn.Conv2d(conv.in_channels, conv.out_channels, conv.kernel_size, conv.stride, conv.padding,
                              groups=conv.groups, bias=True).to(w.device)
            fused.weight.data = w * scale.view(-1, 1, 1, 1)
            fused.bias.data = bn.bias - bn.running_mean * scale
            m.conv = fused
            m.bn = nn.Identity()
    return model


def fast_inference(model: nn.Module) -> nn.Module:
    """``model`` (eval mode) as the ``fast`` engine runs it, in place: Conv+BN fused, channels-last."""
    return fuse_conv_bn(model).to(memory_format=torch.channels_last)


def module_forward(model: torch.nn.Module, device: torch.device | str = "cpu", channels_last: bool = False):
    """A forward function, (B, C, H, W) float32 array -> the network's raw outputs in fp32 on the CPU (a list per
    scale for YOLOv5-6D, one tensor for the point network), evaluated in eval mode whatever mode ``model`` is in:
    for :class:`xray6d.model.zoom.ZoomStage` and :class:`xray6d.model.points.PointStage`."""

    @torch.inference_mode()
    def forward(x: np.ndarray):
        t = torch.from_numpy(x).to(device)
        if channels_last:
            t = t.contiguous(memory_format=torch.channels_last)
        was = model.training
        model.eval()
        out = model(t)
        model.train(was)
        return out.float().cpu() if isinstance(out, torch.Tensor) else [r.float().cpu() for r in out]

    return forward


def count_parameters(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())
