"""Training the point stage (:mod:`xray6d.model.points`): ``train-pose --points 256 --first RUN/best.pt``.

The stage runs after the checkpoint it is given (whole frame, and zoom-in where that has one), which stays fixed:
windows of ``--points`` px around each object, jittered as a first stage errs (``hyp.zoom_shift``,
``zoom_scale``) and augmented as the other stages are, with the true fiducials' projections as targets (a
screw's: the six points of its view, :mod:`xray6d.model.axis`). Adam,
warm-up-free cosine schedule, EMA weights. Each epoch is validated as ``predict-pose`` runs the whole model (the
network alone, every stage), and the points themselves are scored in windows on the truth: found within 1 px,
their distance, stray peaks. ``best.pt`` is chosen by ADD(-S) 0.1d.

The run folder holds what a YOLOv5-6D run's does (``opts.yaml``, ``results.csv``, ``results.png``, ``best.pt``,
``last.pt`` with the state ``--resume`` needs); its checkpoints carry the first checkpoint's stages beside
``points``.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import torch
import yaml
from torch import nn

from xray6d.atomic import write_bytes_atomic
from xray6d.dataset.reader import read_dataset
from xray6d.errors import ConfigError
from xray6d.model.checkpoint import FORMAT, build_model, load_checkpoint, save_checkpoint
from xray6d.model.config import TrainConfig
from xray6d.model.data import PoseDataset, collate, read_backgrounds
from xray6d.model.evaluate import evaluate, overall_fitness
from xray6d.model.infer import object_records, parse_device
from xray6d.model.axis import axis_profile
from xray6d.model.points import (PointConfig, PointNet, PointStage, decode_points, point_layout, point_loss,
                                  point_slots, point_targets, slot_maps)
from xray6d.model.precision import cpu_isa
from xray6d.model.trainkit import (Budget, ModelEMA, TrainResult, _cpu_state, _plain, lr_factor, next_run_dir,
                                   plot_curves, truncate_results, append_result)

#: the first checkpoint's stages a point run carries over
STAGE_KEYS = ("net", "model", "img", "zoom")

POINT_FIELDS = ["epoch", "lr", "loss_focal", "loss_offset", "imgs_per_s", "points_found_1px", "points_px_median",
                "points_px_p90", "points_stray", "add_0.1d", "add_0.05d", "add_0.02d", "add_1mm", "trans_mm_mean",
                "rot_deg_mean", "add_0.1d_view", "rot_view_deg_median", "fitness"]


class PointTrainer:
    """One run of the point stage; ``on_batch(info)`` and ``on_epoch(row)`` as :class:`xray6d.model.train.Trainer`'s.
    ``resume``: a ``last.pt`` (or its run folder) to continue; its configuration wins over ``opts``."""

    def __init__(self, opts: TrainConfig, on_batch=None, on_epoch=None, resume: str | Path | None = None):
        self.on_batch, self.on_epoch = on_batch, on_epoch
        ckpt = None
        if resume is not None:
            rp = Path(resume)
            rp = rp / "last.pt" if rp.is_dir() else rp
            ckpt = load_checkpoint(rp)
            if "train" not in ckpt or "points" not in ckpt:
                raise ConfigError(rp, "weights", "holds no point-stage training state; resume from its last.pt")
            opts = TrainConfig.model_validate(ckpt["opts"])
            self.run_dir = rp.parent
            truncate_results(self.run_dir / "results.csv", int(ckpt["epoch"]), POINT_FIELDS)
            self.first = {k: ckpt[k] for k in STAGE_KEYS if k in ckpt}
        else:
            if opts.data is None:
                raise ConfigError(None, "--data", "is missing: give D/dataset.yaml (or data: in --config)")
            if opts.first is None:
                raise ConfigError(None, "--first", "is missing: the point stage runs after a whole-frame stage; "
                                  "give its best.pt (or the zoom-in run's)")
            first = load_checkpoint(opts.first)
            self.first = {k: first[k] for k in STAGE_KEYS if k in first}
            opts = opts.model_copy(update={"data": str(Path(opts.data).resolve()),
                                           "project": str(Path(opts.project).resolve()),
                                           "first": str(Path(opts.first).resolve())})
        if opts.points < 64:
            raise ConfigError(None, "--points", f"is {opts.points}; a multiple of 32 from 64")
        self.opts, self.hyp = opts, opts.hyp.model_dump(exclude={"aug"})
        self.device = parse_device(opts.device)
        torch.manual_seed(opts.seed)
        self.ds = ds = read_dataset(opts.data)
        names = [o["name"] for o in (ckpt if ckpt is not None else first)["objects"]]
        if names != [o.name for o in ds.objects]:
            raise ConfigError(opts.first, "--first", f"was trained on classes {names}, this dataset has "
                              f"{[o.name for o in ds.objects]}")
        self.layout = point_layout(ds.objects)
        self.slots = point_slots(ds.objects)
        if not self.slots:
            raise ConfigError(opts.data, "objects", "no class has fiducials or a symmetry axis along its length; the "
                              "point stage finds a calibration cube's balls or a screw's ends and widths")
        self.axes = {c: axis_profile(o) for c, o in enumerate(ds.objects) if axis_profile(o) is not None}
        self.window = (opts.points, opts.zoom_context)
        self.train_frames, self.val_frames = ds.split("train"), ds.splits.get("val") or []
        # An X-ray's windows re-levelled: a uniform attenuator behind the instrument must not move its points.
        self.cfg = PointConfig.from_dict(ckpt["points"]["net"]) if ckpt else PointConfig(
            ds.channels, sum(n for _, n in self.layout), opts.points_width, relevel=ds.channels == 1)
        model = PointNet(self.cfg).to(self.device)
        if ckpt is not None:
            model.load_state_dict(ckpt["train"]["model"])
        self.model = model
        self.optimizer = torch.optim.Adam(model.parameters(), lr=self.hyp["points_lr0"])
        self.ema = ModelEMA(model, self.hyp["ema_decay"], self.hyp["ema_tau"])
        self.start_epoch, self.best = 0, -1.0
        if ckpt is not None:
            self.optimizer.load_state_dict(ckpt["train"]["optimizer"])
            self.ema.ema.load_state_dict(ckpt["points"]["model"])
            self.ema.updates = int(ckpt["train"]["ema_updates"])
            self.start_epoch, self.best = int(ckpt["epoch"]) + 1, float(ckpt["best_fitness"])
        else:
            self.run_dir = next_run_dir(Path(opts.project), opts.name, opts.exist_ok)
        self.budget = Budget.of_run(opts, ckpt)
        backgrounds = read_backgrounds(opts.backgrounds, ds.channels) if opts.backgrounds else None
        self.dataset = PoseDataset(self.train_frames, ds.channels, opts.img, opts.augment, opts.hyp.aug.model_dump(),
                                   backgrounds, opts.seed, cache=opts.cache, objects=ds.objects, stage="zoom",
                                   zoom=self.window, hyp=self.hyp, fiducials=self.slots, axis=True,
                                   relevel=self.cfg.relevel)
        self.val_windows = PoseDataset(self.val_frames, ds.channels, opts.img, cache=opts.cache,
                                       objects=ds.objects, stage="zoom", zoom=self.window, hyp=self.hyp,
                                       fiducials=self.slots, axis=True, relevel=self.cfg.relevel
                                       ) if self.val_frames else None
        self.shuffle = torch.Generator()
        self.loader = torch.utils.data.DataLoader(self.dataset, batch_size=opts.batch, shuffle=True,
                                                  num_workers=opts.workers, collate_fn=collate, generator=self.shuffle)
        self.csv_path = self.run_dir / "results.csv"
        self.run_dir.mkdir(parents=True, exist_ok=True)
        resolved = {"opts": opts.model_dump(), "hyp": self.hyp, "points": self.cfg.to_dict(),
                    "dataset": str(Path(opts.data).resolve()), "objects": [o.name for o in ds.objects],
                    "arithmetic": {"mode": "fp32", "cpu_isa": cpu_isa()}}
        write_bytes_atomic(self.run_dir / "opts.yaml", yaml.safe_dump(resolved, sort_keys=False).encode())

    def targets(self, t: torch.Tensor, n: int, size: int):
        """Heatmap, offsets and mask for a batch of ``n`` windows from the dataset's target rows."""
        g = self.dataset.groups
        pts = t[:, 2 + 18 * g:].reshape(len(t), self.slots, 2)
        maps = torch.from_numpy(slot_maps(self.layout, t[:, 1].long().numpy(), self.slots))
        h = size // 2
        return point_targets(pts, t[:, 0].long(), maps, (n, self.cfg.maps, h, h))

    def train_epoch(self, epoch: int) -> tuple[torch.Tensor, float]:
        self.model.train()
        self.dataset.epoch = epoch
        self.shuffle.manual_seed(self.opts.seed * 1_000_003 + epoch)
        nb = len(self.loader)
        mloss, seen, t0 = torch.zeros(2), 0, time.perf_counter()
        for i, (imgs, t, _, _) in enumerate(self.loader):
            lr = self.hyp["points_lr0"] * lr_factor(self.budget.share(epoch + i / nb), self.hyp["lrf"])
            for grp in self.optimizer.param_groups:
                grp["lr"] = lr
            heat, off, mask = (x.to(self.device) for x in self.targets(t, len(imgs), imgs.shape[-1]))
            out = self.model(imgs.to(self.device))
            loss, parts = point_loss(out, heat, off, mask)
            self.optimizer.zero_grad(set_to_none=True)
            loss.backward()
            nn.utils.clip_grad_norm_(self.model.parameters(), 10.0)
            self.optimizer.step()
            self.ema.update(self.model)
            mloss = (mloss * i + parts.cpu()) / (i + 1)
            seen += len(imgs)
            if self.on_batch:
                self.on_batch({"epoch": epoch, "epochs": self.opts.epochs, "batch": i + 1, "batches": nb,
                               "loss_focal": float(mloss[0]), "loss_offset": float(mloss[1]), "lr": lr,
                               "imgs": len(imgs), "arithmetic": "fp32"})
        return mloss, seen / max(time.perf_counter() - t0, 1e-9)

    @torch.no_grad()
    def point_errors(self) -> dict:
        """The EMA network's points in validation windows placed on the truth: the share of the points in view
        found within 1 px (window px) on their own map, the distance of those found (median, p90) and the peaks
        near no point of their map, per window."""
        if self.val_windows is None:
            return {}
        model, g = self.ema.ema.eval(), self.val_windows.groups
        near, found, stray = [], [], []
        for imgs, t, _, _ in torch.utils.data.DataLoader(self.val_windows, batch_size=self.opts.batch,
                                                         collate_fn=collate):
            dec = decode_points(model(imgs.to(self.device)))
            truth = t[:, 2 + 18 * g:].reshape(len(t), self.slots, 2).numpy()
            per = slot_maps(self.layout, t[:, 1].long().numpy(), self.slots)
            for row in range(len(t)):
                hits, n_true, n_stray = [], 0, 0
                for m in np.unique(per[row][per[row] >= 0]):
                    pts, _ = dec[int(t[row, 0])][int(m)]
                    tr = truth[row][(per[row] == m) & np.isfinite(truth[row]).all(1)]
                    tr = tr[((tr >= 0) & (tr < imgs.shape[-1])).all(1)]
                    if not len(tr):
                        continue
                    d = np.linalg.norm(tr[:, None] - pts[None], axis=2) if len(pts) else np.full((len(tr), 1),
                                                                                                 np.inf)
                    hits += list(d.min(1))
                    n_true += len(tr)
                    n_stray += int((d.min(0) > 2.0).sum()) if len(pts) else 0
                if not n_true:
                    continue
                best = np.asarray(hits)
                found.append(float((best < 1.0).mean()))
                near += list(best[best < 1.0])
                stray.append(n_stray)
        return {"points_found_1px": 100.0 * float(np.mean(found)) if found else 0.0,
                "points_px_median": float(np.median(near)) if near else float("nan"),
                "points_px_p90": float(np.percentile(near, 90)) if near else float("nan"),
                "points_stray": float(np.mean(stray)) if stray else float("nan")}

    def validate(self) -> tuple[dict, dict, float]:
        """(the network alone's summary per class, the points' errors, fitness): every stage as ``predict-pose``
        runs them, the first ones fixed (their outputs computed once)."""
        if not self.val_frames:
            return {}, {}, float("nan")
        from xray6d.model.zoom import ZoomStage

        if not hasattr(self, "_first_model"):
            self._first_model, self._first_cache = build_model(self.first).to(self.device), {}
            self._zoom = ZoomStage.from_checkpoint({**self.first, "hyp": self.hyp}, self.device)
        stage = PointStage(self.ema.ema, *self.window, self.device, layout=self.layout, axes=self.axes,
                           views=self.opts.val_views)
        _, summary = evaluate(self._first_model, self.ds, self.val_frames, int(self.first["img"]), self.opts.batch,
                              self.device, bop=False, zoom=self._zoom, first_cache=self._first_cache, points=stage)
        return summary, self.point_errors(), overall_fitness(summary)

    def log(self, epoch: int, mloss: torch.Tensor, ips: float, summary: dict, pts: dict, fit: float) -> dict:
        s0 = next(iter(summary.values()), {})
        row = {"epoch": epoch, "lr": self.optimizer.param_groups[0]["lr"], "loss_focal": float(mloss[0]),
               "loss_offset": float(mloss[1]), "imgs_per_s": ips,
               **{k: pts.get(k, float("nan")) for k in POINT_FIELDS[5:9]},
               **{k: s0.get(k, float("nan")) for k in POINT_FIELDS[9:-1]}, "fitness": fit}
        append_result(self.csv_path, POINT_FIELDS, row)
        return row

    def save(self, epoch: int, summary: dict, fit: float) -> None:
        improved = not self.val_frames or (np.isfinite(fit) and fit > self.best)
        if improved and np.isfinite(fit):
            self.best = fit
        state = {"format": FORMAT, **self.first,
                 "points": {"net": self.cfg.to_dict(), "model": _cpu_state(self.ema.ema), "img": self.window[0],
                            "context": self.window[1], "layout": [list(p) for p in self.layout],
                            "axes": {str(c): a.record() for c, a in self.axes.items()}},
                 "objects": object_records(self.ds.objects), "epoch": epoch, "best_fitness": self.best,
                 "opts": self.opts.model_dump(), "hyp": self.hyp, "summary": _plain(summary)}
        save_checkpoint(self.run_dir / "last.pt", {**state, "train": {
            "model": _cpu_state(self.model), "optimizer": self.optimizer.state_dict(),
            "ema_updates": self.ema.updates, "spent_s": self.budget.spent_s()}})
        if improved:
            save_checkpoint(self.run_dir / "best.pt", state)
        plot(self.csv_path, self.run_dir / "results.png")

    def run(self) -> TrainResult:
        summary: dict = {}
        stopped = None
        for epoch in range(self.start_epoch, self.opts.epochs):
            t0 = time.monotonic()
            mloss, ips = self.train_epoch(epoch)
            summary, pts, fit = self.validate()
            row = self.log(epoch, mloss, ips, summary, pts, fit)
            self.save(epoch, summary, fit)
            if self.on_epoch:
                self.on_epoch(row)
            stopped = self.budget.stop_after(epoch, time.monotonic() - t0)
            if stopped:
                break
        return TrainResult(self.run_dir, self.best, summary, stopped)


def plot(csv_path: Path, out: Path) -> None:
    """The point run's losses and validation figures per epoch as one PNG."""
    plot_curves(csv_path, out, ["loss_focal", "loss_offset", "points_found_1px", "points_px_median", "add_0.1d",
                                "add_1mm", "rot_deg_mean", "trans_mm_mean"], 4)
