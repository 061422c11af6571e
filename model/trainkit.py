"""What the trainers of the bundled networks share (:mod:`xray6d.model.train`'s YOLOv5-6D stages and
:mod:`xray6d.model.train_points`' point stage): the result of a run, EMA weights, the run folder's name, the
learning-rate schedule and its wall-clock budget, the checkpoint's plain state, and results.csv's truncation and
plot."""

from __future__ import annotations

import csv
import io
import math
import os
import time
from copy import deepcopy
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch import nn

from xray6d.atomic import write_bytes_atomic


@dataclass
class TrainResult:
    run_dir: Path
    best_fitness: float
    last_summary: dict
    #: why the run ended before its epochs (:meth:`Budget.stop_after`), else None
    stopped: str | None = None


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


def lr_factor(share: float, lrf: float) -> float:
    """Cosine from 1 to ``lrf`` as the run's ``share`` of its schedule (:meth:`Budget.share`) goes from 0 to 1."""
    return ((1 - math.cos(min(max(share, 0.0), 1.0) * math.pi)) / 2) * (lrf - 1) + 1


class Budget:
    """A run's schedule: its ``epochs`` and, with ``minutes``, a wall-clock budget (``spent_s`` of it already
    spent, by the run a ``--resume`` continues).

    Why the clock drives the schedule: a budget's epoch count is planned from a probe's speed, and epochs that
    come out slower (validation of a trained stage costs more than an untrained one's; a shared machine slows)
    would end the run at the budget with the learning rate still high. Two 60-minute screw runs stopped their
    point stage at 22 of 43 and 30 of 68 planned epochs, at 60 % of the initial rate (bench/RESULTS.md)."""

    def __init__(self, epochs: int, minutes: float | None = None, spent_s: float = 0.0):
        self.epochs = int(epochs)
        self.limit_s = float(minutes) * 60.0 if minutes else None
        self._t0 = time.monotonic() - float(spent_s)

    @classmethod
    def of_run(cls, opts, ckpt: dict | None) -> "Budget":
        """The schedule of a run of ``opts`` (:class:`xray6d.model.config.TrainConfig`), resumed from the
        checkpoint ``ckpt`` (its training state's ``spent_s``) or new (None)."""
        return cls(opts.epochs, opts.budget_min, float(ckpt["train"].get("spent_s", 0.0)) if ckpt else 0.0)

    def spent_s(self) -> float:
        """Wall seconds of the run so far, resumed runs' included."""
        return time.monotonic() - self._t0

    def share(self, epoch_float: float) -> float:
        """How far the run is through its schedule, 0 to 1: the epochs' share, or the budget's where that is
        ahead, so that the learning rate reaches its floor by the budget's end whatever the epochs' speed."""
        share = epoch_float / self.epochs
        if self.limit_s:
            share = max(share, self.spent_s() / self.limit_s)
        return min(share, 1.0)

    def stop_after(self, epoch: int, took_s: float) -> str | None:
        """Why the run ends after ``epoch`` (0-based), which took ``took_s`` s: another as long would end past the
        budget; None while it fits or the epochs are done."""
        if not self.limit_s or epoch + 1 >= self.epochs:
            return None
        over = self.spent_s() + took_s - self.limit_s
        if over <= 0:
            return None
        return (f"stopped after epoch {epoch + 1} of {self.epochs}: the next would end {over:.0f} s past the "
                f"{self.limit_s / 60:.3g}-minute budget")


def _cpu_state(model: nn.Module) -> dict:
    return {k: v.detach().float().cpu().clone() if v.dtype.is_floating_point else v.detach().cpu().clone()
            for k, v in model.state_dict().items()}


def _plain(summary: dict) -> dict:
    return {k: {kk: (float(vv) if isinstance(vv, (float, np.floating, int)) else vv) for kk, vv in v.items()}
            for k, v in summary.items()}


def append_result(path: Path, fields: list[str], row: dict) -> None:
    """Append one epoch's ``row`` to results.csv (columns ``fields``; the header when the file is new), fsynced: a
    killed run keeps every finished epoch."""
    new = not path.exists()
    with open(path, "a", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=fields)
        if new:
            w.writeheader()
        w.writerow(row)
        fh.flush()
        os.fsync(fh.fileno())


def truncate_results(path: Path, last_epoch: int, fields: list[str]) -> None:
    """Drop the rows of ``path`` (results.csv, columns ``fields``) of epochs after ``last_epoch``, the checkpoint's:
    last.pt may be written less often than results.csv, and a run killed between them resumes from last.pt."""
    if not path.exists():
        return
    with open(path, newline="") as fh:
        rows = [r for r in csv.DictReader(fh) if int(r["epoch"]) <= last_epoch]
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=fields)
    w.writeheader()
    w.writerows(rows)
    write_bytes_atomic(path, buf.getvalue().encode())


def plot_curves(csv_path: Path, out: Path, keys: list[str], columns: int) -> None:
    """The columns ``keys`` of results.csv per epoch as one PNG of ``columns`` plots a row."""
    # A Figure of its own, not pyplot: no backend is switched in the caller's process (a notebook keeps its own).
    from matplotlib.figure import Figure
    from matplotlib.ticker import MaxNLocator

    with open(csv_path) as fh:
        rows = list(csv.DictReader(fh))
    if not rows:
        return
    ep = [int(r["epoch"]) + 1 for r in rows]  # counted from 1, as the console counts them
    nrows = -(-len(keys) // columns)
    fig = Figure(figsize=(22 * columns / 7, 3 * nrows))
    for ax, k in zip(fig.subplots(nrows, columns, squeeze=False).ravel(), keys):
        ax.plot(ep, [float(r.get(k) or "nan") for r in rows], marker=".")
        ax.set_title(k)
        ax.set_xlabel("epoch")
        ax.xaxis.set_major_locator(MaxNLocator(integer=True))
    fig.tight_layout()
    tmp = out.with_name(f".{out.name}.tmp.png")
    fig.savefig(tmp, dpi=80)
    tmp.replace(out)
