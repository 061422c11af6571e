"""What the trainers of the bundled networks share (:mod:`xray6d.model.train`'s YOLOv5-6D stages and
:mod:`xray6d.model.train_points`' point stage): the result of a run, EMA weights, the run folder's name, the
learning-rate schedule, the checkpoint's plain state."""

from __future__ import annotations

import math
from copy import deepcopy
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch import nn


@dataclass
class TrainResult:
    run_dir: Path
    best_fitness: float
    last_summary: dict


class ModelEMA:
    """Exponential moving average of the weights, decay ramped up over the first updates (YOLOv5's)."""

    def __init__(self, model: nn.Module, decay: float, tau: float, updates: int = 0):
        self.ema = deepcopy(model).eval()
        self.decay, self.tau, self.updates = decay, tau, updates
        for p in self.ema.parameters():
            p.requires_grad_(False)

    @torch.no_grad()
    def update(self, model: nn.Module) -> None:
        self.updates += 1
        d = self.decay * (1 - math.exp(-self.updates / self.tau))
        msd = model.state_dict()
        for k, v in self.ema.state_dict().items():
            if v.dtype.is_floating_point:
                v.mul_(d).add_(msd[k].detach(), alpha=1 - d)
            else:
                v.copy_(msd[k])


def fiducial_count(objects) -> int:
    """E: the most fiducials any class of ``objects`` has (0 where none has any)."""
    return max((len(o.fiducials.centres_mm) for o in objects if o.fiducials is not None), default=0)


def next_run_dir(project: Path, name: str, exist_ok: bool) -> Path:
    d = project / name
    if exist_ok or not d.exists():
        return d
    k = 2
    while (project / f"{name}{k}").exists():
        k += 1
    return project / f"{name}{k}"


def lr_factor(epoch_float: float, epochs: int, lrf: float) -> float:
    """Cosine from 1 to ``lrf`` over the run."""
    return ((1 - math.cos(epoch_float * math.pi / epochs)) / 2) * (lrf - 1) + 1


def _cpu_state(model: nn.Module) -> dict:
    return {k: v.detach().float().cpu().clone() if v.dtype.is_floating_point else v.detach().cpu().clone()
            for k, v in model.state_dict().items()}


def _plain(summary: dict) -> dict:
    return {k: {kk: (float(vv) if isinstance(vv, (float, np.floating, int)) else vv) for kk, vv in v.items()}
            for k, v in summary.items()}
