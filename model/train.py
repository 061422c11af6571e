"""Training YOLOv5-6D (DESIGN §9, paper § Training Details): Adam with warm-up and a cosine schedule, EMA weights,
AMP on CUDA, resume, and DistributedDataParallel under ``torchrun`` (NCCL on CUDA, gloo on CPU).

A run folder ``<project>/<name>/`` holds ``opts.yaml`` (the resolved options, hyper-parameters and anchors),
``results.csv`` (one row per epoch: losses, learning rate, validation metrics), ``results.png``, ``best.pt`` (by
ADD(-S) at 0.1d on the validation split) and ``last.pt`` (with the optimiser state for ``--resume``).
"""

from __future__ import annotations

import math
import os
import time
from pathlib import Path

import numpy as np
import torch
import yaml
from torch import nn

from xray6d.atomic import write_bytes_atomic
from xray6d.errors import ConfigError
from xray6d.dataset.reader import read_dataset
from xray6d.model.config import TrainConfig
from xray6d.model.data import PoseDataset, collate, read_backgrounds
from xray6d.model.evaluate import evaluate, overall_fitness
from xray6d.model.infer import object_records
from xray6d.model.checkpoint import FORMAT, load_checkpoint, save_checkpoint
from xray6d.model.infer import parse_device
from xray6d.model.precision import autocast, cpu_isa, resolve as resolve_precision
from xray6d.model.loss import PoseLoss, dataset_anchors
from xray6d.model.network import NetConfig, YoloPose
# Used here and re-exported: callers import these from model.train.
from xray6d.model.trainkit import (Budget, ModelEMA, TrainResult, _cpu_state, _plain,  # noqa: F401
                                   append_result, fiducial_count, lr_factor, next_run_dir, plot_curves,
                                   truncate_results)

def anchors_for(frames, img: int, seed: int = 0, zoom: tuple[int, float] | None = None) -> tuple:
    """:func:`xray6d.model.loss.dataset_anchors` from the frames' keypoint extents at the training input size
    ``img``, or in the zoom-in stage's windows of ``zoom`` (size, context)."""
    ext = []
    for fr in frames:
        for o in fr.objects:
            e = o.keypoints_px.max(0) - o.keypoints_px.min(0)
            ext.append(e * (zoom[0] / (zoom[1] * max(e.max(), 1.0)) if zoom else img / max(fr.image_size)))
    return dataset_anchors(np.array(ext), seed)


@torch.no_grad()
def recalibrate_bn(model: nn.Module, frames, channels: int, img: int, images: int, batch: int,
                   device: torch.device, zoom: tuple[int, float] | None = None) -> None:
    """Recompute every BatchNorm's running mean and variance of ``model`` as the plain average over ``images``
    un-augmented frames (evenly spread over ``frames``), at the training input size (or in the zoom-in stage's
    windows of ``zoom`` (size, context))."""
    bns = [m for m in model.modules() if isinstance(m, nn.BatchNorm2d)]
    if not bns or images <= 0 or not frames:
        return
    idx = np.linspace(0, len(frames) - 1, min(images, len(frames))).round().astype(int)
    data = PoseDataset([frames[i] for i in np.unique(idx)], channels, img, zoom=zoom)
    momenta = [m.momentum for m in bns]
    for m in bns:
        m.reset_running_stats()
        m.momentum = None  # cumulative average
    was_training = model.training
    model.train()
    for imgs, *_ in torch.utils.data.DataLoader(data, batch_size=max(batch, 2), collate_fn=collate):
        if len(imgs) > 1:  # a batch of one has no variance
            model(imgs.to(device))
    for m, mom in zip(bns, momenta):
        m.momentum = mom
    model.train(was_training)


def head_into(first: dict, own: dict, detect) -> dict:
    """The first stage's weights ``first`` for a network whose state is ``own``, with the keypoint head of another
    output count (the zoom-in stage's extra points, :attr:`NetConfig.extra_kp`): each anchor's 9 box keypoints,
    confidence and classes copied to their places, the extra points' outputs left as initialised."""
    out = dict(first)
    nk, nc, na = detect.num_kp, detect.nc, detect.na
    for k, v in first.items():
        if not k.startswith("detect.m.") or k not in own or own[k].shape == v.shape:
            continue
        mine = own[k].clone().view(na, 2 * nk + 1 + nc, *own[k].shape[1:])
        theirs = v.view(na, -1, *v.shape[1:])
        k0 = (theirs.shape[1] - 1 - nc) // 2
        mine[:, :2 * k0] = theirs[:, :2 * k0]
        mine[:, 2 * nk:] = theirs[:, 2 * k0:]
        out[k] = mine.view(own[k].shape)
    return out


def _dist():
    """(rank, world size, local rank) under torchrun, else (0, 1, 0)."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    return int(os.environ.get("RANK", "0")), world, int(os.environ.get("LOCAL_RANK", "0"))


CSV_FIELDS = ["epoch", "lr", "loss_kp", "loss_obj", "loss_cls", "imgs_per_s", "add_0.1d", "add_0.05d", "add_0.02d",
              "add_1mm", "proj_5px", "trans_mm_mean", "rot_deg_mean", "add_mm_mean", "kp_px_mean", "centre_px_mean",
              "add_0.1d_view", "rot_view_deg_median", "fitness"]


class Trainer:
    """One training run, cut by lifecycle as Ultralytics' engine is: :meth:`setup` (options, distribution,
    data, model, optimiser, resume state, run folder), :meth:`train_epoch`, :meth:`validate`, :meth:`save`;
    :meth:`run` drives them epoch by epoch.

    ``on_batch(info)`` and ``on_epoch(row)`` receive progress dicts on rank 0 (the CLI draws them). ``resume``: a
    ``last.pt`` (or its run folder) to continue; its configuration wins over ``opts``.
    """

    def __init__(self, opts: TrainConfig, on_batch=None, on_epoch=None, resume: str | Path | None = None):
        self.on_batch, self.on_epoch = on_batch, on_epoch
        self.setup(opts, resume)

    # -- setup --------------------------------------------------------------------------------------------------
    def setup(self, opts: TrainConfig, resume: str | Path | None) -> None:
        self.rank, self.world, local_rank = _dist()
        ckpt = None
        if resume is not None:
            rp = Path(resume)
            rp = rp / "last.pt" if rp.is_dir() else rp
            ckpt = load_checkpoint(rp)
            if "train" not in ckpt:
                raise ConfigError(rp, "weights", "holds no training state; resume from last.pt")
            opts = TrainConfig.model_validate(ckpt["opts"])
            self.run_dir = rp.parent
            truncate_results(self.run_dir / "results.csv", int(ckpt["epoch"]), CSV_FIELDS)
        else:
            if opts.data is None:
                raise ConfigError(None, "--data", "is missing: give D/dataset.yaml (or data: in --config)")
            # Absolute, so that --resume works from any working directory.
            opts = opts.model_copy(update={"data": str(Path(opts.data).resolve()),
                                           "project": str(Path(opts.project).resolve())})
        if opts.crop and not 64 <= opts.crop <= opts.img:
            raise ConfigError(None, "--crop", f"is {opts.crop}; a multiple of 32 from 64 to --img ({opts.img})")
        if opts.budget_min and self.world > 1:
            # Each rank's clock would set its own learning rate and its own last epoch: the ranks would part.
            raise ConfigError(None, "--budget-min", f"runs in one process; under torchrun ({self.world} ranks) give "
                              "--epochs alone")
        self.budget = Budget.of_run(opts, ckpt)
        self.first = None
        if opts.zoom:
            if opts.zoom < 64:
                raise ConfigError(None, "--zoom", f"is {opts.zoom}; a multiple of 32 from 64")
            if ckpt is not None:
                self.first = {k: ckpt[k] for k in ("net", "model", "img", "objects")}
            elif opts.first is None:
                raise ConfigError(None, "--first", "is missing: the zoom-in stage runs after a whole-frame stage; "
                                  "give its best.pt")
            else:
                first = load_checkpoint(opts.first)
                self.first = {k: first[k] for k in ("net", "model", "img", "objects")}
                opts = opts.model_copy(update={"first": str(Path(opts.first).resolve())})
        elif opts.first is not None:
            raise ConfigError(None, "--first", "is given without --zoom or --points; it is the first stage of "
                              "the zoom-in or the point stage")
        parse_device(opts.device)
        project = Path(opts.project)
        if project.exists() and not project.is_dir():
            raise ConfigError(project, "--project", "is a file; give the folder that holds run folders")
        if opts.backgrounds is not None and not Path(opts.backgrounds).is_dir():
            raise ConfigError(opts.backgrounds, "--backgrounds", "not a folder of background images")
        self.opts = opts
        self.hyp = opts.hyp.model_dump(exclude={"aug"})
        self.ds = ds = read_dataset(opts.data)
        if self.first is not None:
            names = [o["name"] for o in self.first["objects"]]
            if names != [o.name for o in ds.objects]:
                raise ConfigError(opts.first, "--first", f"was trained on classes {names}, this dataset has "
                                  f"{[o.name for o in ds.objects]}")
        self.zoom = (opts.zoom, opts.zoom_context) if opts.zoom else None
        self.train_frames = ds.split("train")
        self.val_frames = ds.splits.get("val") or []
        if self.world > 1:
            import torch.distributed as dist

            if not dist.is_initialized():
                dist.init_process_group("nccl" if opts.device.startswith("cuda") else "gloo")
            self.device = torch.device(f"cuda:{local_rank}" if opts.device.startswith("cuda") else "cpu")
            if self.device.type == "cuda":
                torch.cuda.set_device(self.device)
        else:
            self.device = torch.device(opts.device)
        torch.manual_seed(opts.seed + self.rank)

        if ckpt is None:
            extra = fiducial_count(ds.objects) if self.zoom and opts.zoom_fiducials else 0
            self.net = NetConfig(opts.cfg, ds.channels, len(ds.objects),
                                 anchors_for(self.train_frames, opts.img, opts.seed, self.zoom), extra)
            self.run_dir = next_run_dir(project, opts.name, opts.exist_ok)
        else:
            self.net = NetConfig.from_dict(ckpt["zoom"]["net"] if opts.zoom else ckpt["net"])
        model = YoloPose(self.net).to(self.device)
        if ckpt is not None:
            model.load_state_dict(ckpt["train"]["model"])
        elif self.first is not None and self.first["net"]["variant"] == self.net.variant:
            # The zoom-in stage starts from the first stage's weights: the object's outline and the view's poses,
            # which it already reads, are most of what it has to learn (from scratch it spends its budget there).
            # Its anchors are its windows' own.
            state = {k: v for k, v in self.first["model"].items() if not k.endswith("anchors")}
            model.load_state_dict(head_into(state, model.state_dict(), model.detect), strict=False)
        self._setup_optimiser(model, ckpt)
        self._setup_data()
        self.train_model = self.model
        if self.world > 1:
            self.train_model = nn.parallel.DistributedDataParallel(
                self.model, device_ids=[local_rank] if self.amp else None)
        self.criterion = PoseLoss(self.model, self.hyp, self.hyp["zoom_true"] if self.zoom else 0.0)
        nb = len(self.loader)
        self.n_warm = min(max(round(self.hyp["warmup_epochs"] * nb), 1), max(opts.epochs * nb // 2, 1))
        self.csv_path = self.run_dir / "results.csv"
        if self.rank == 0:
            self.run_dir.mkdir(parents=True, exist_ok=True)
            resolved = {"opts": opts.model_dump(), "hyp": self.hyp, "net": self.net.to_dict(),
                        "dataset": str(Path(opts.data).resolve()), "world_size": self.world,
                        "objects": [o.name for o in ds.objects],
                        "arithmetic": {"mode": self.mode, "cpu_isa": cpu_isa()}}
            write_bytes_atomic(self.run_dir / "opts.yaml", yaml.safe_dump(resolved, sort_keys=False).encode())

    def _setup_optimiser(self, model: nn.Module, ckpt: dict | None) -> None:
        hyp = self.hyp
        # Decay on convolution weights only, not on BatchNorm or biases (YOLOv5's grouping).
        decay, no_decay = [], []
        for mod in model.modules():
            for pname, p in mod.named_parameters(recurse=False):
                (decay if pname == "weight" and not isinstance(mod, nn.BatchNorm2d) else no_decay).append(p)
        self.optimizer = torch.optim.Adam([{"params": no_decay, "weight_decay": 0.0},
                                           {"params": decay, "weight_decay": hyp["weight_decay"]}],
                                          lr=hyp["lr0"], betas=(hyp["momentum"], 0.999))
        self.ema = ModelEMA(model, hyp["ema_decay"], hyp["ema_tau"]) if self.rank == 0 else None
        self.start_epoch, self.best = 0, -1.0
        if ckpt is not None:
            self.optimizer.load_state_dict(ckpt["train"]["optimizer"])
            if self.ema is not None:
                self.ema.ema.load_state_dict(ckpt["zoom"]["model"] if self.opts.zoom else ckpt["model"])
                self.ema.updates = int(ckpt["train"]["ema_updates"])
            self.start_epoch, self.best = int(ckpt["epoch"]) + 1, float(ckpt["best_fitness"])
        self.mode = resolve_precision(self.opts.precision, self.device)
        self.amp = self.mode == "amp"
        self.scaler = torch.amp.GradScaler("cuda", enabled=self.amp)
        if self.mode == "bf16":
            # oneDNN's bf16 convolutions want channels-last; the weights stay fp32 (autocast casts per op).
            model = model.to(memory_format=torch.channels_last)
        if ckpt is not None and self.amp and ckpt["train"].get("scaler"):
            self.scaler.load_state_dict(ckpt["train"]["scaler"])
        self.model = model

    def _setup_data(self) -> None:
        opts, ds = self.opts, self.ds
        backgrounds = read_backgrounds(opts.backgrounds, ds.channels) if opts.backgrounds else None
        self.dataset = PoseDataset(self.train_frames, ds.channels, opts.img, opts.augment,
                                   opts.hyp.aug.model_dump(), backgrounds, opts.seed, cache=opts.cache,
                                   crop=opts.crop,
                                   objects=None if opts.symmetric_targets == "as-labeled" else ds.objects,
                                   stage="zoom" if self.zoom else "whole", zoom=self.zoom, hyp=self.hyp,
                                   fiducials=self.net.extra_kp)
        self.per_rank = max(opts.batch // self.world, 1)
        self.shuffle = torch.Generator()
        self.sampler = torch.utils.data.distributed.DistributedSampler(
            self.dataset, self.world, self.rank, seed=opts.seed) if self.world > 1 else None
        self.loader = torch.utils.data.DataLoader(
            self.dataset, batch_size=self.per_rank, shuffle=self.sampler is None, sampler=self.sampler,
            num_workers=opts.workers, collate_fn=collate, drop_last=False, persistent_workers=False,
            generator=self.shuffle)

    # -- one epoch ----------------------------------------------------------------------------------------------
    def frozen(self, epoch: int) -> bool:
        """Whether ``epoch`` trains with BatchNorm frozen (``hyp.bn_freeze``)."""
        return epoch >= math.ceil(self.opts.epochs * (1 - self.hyp["bn_freeze"]))

    def train_epoch(self, epoch: int) -> tuple[torch.Tensor, float]:
        """One pass over the training split; returns the mean (kp, obj, cls) losses and images/s (all ranks)."""
        opts, hyp, model = self.opts, self.hyp, self.model
        self.train_model.train()
        if self.frozen(epoch):
            if not self.frozen(epoch - 1):
                # Freeze at precise statistics, so that the last epochs fit the weights to what inference uses.
                recalibrate_bn(model, self.train_frames, self.ds.channels, opts.img, int(hyp["bn_recal_images"]),
                               self.per_rank, self.device, self.zoom)
            for mod in model.modules():
                if isinstance(mod, nn.BatchNorm2d):
                    mod.eval()
        self.dataset.epoch = epoch
        if self.sampler is not None:
            self.sampler.set_epoch(epoch)
        # The order of an epoch depends on (seed, epoch) only, so a resumed run repeats an uninterrupted one.
        self.shuffle.manual_seed(opts.seed * 1_000_003 + epoch)
        nb = len(self.loader)
        mloss = torch.zeros(3)
        t_epoch, seen = time.perf_counter(), 0
        for i, (imgs, targets, _, _) in enumerate(self.loader):
            self._set_lr(i + nb * epoch, epoch + i / nb)
            imgs, targets = imgs.to(self.device, non_blocking=True), targets.to(self.device)
            if self.mode == "bf16":
                imgs = imgs.contiguous(memory_format=torch.channels_last)
            with autocast(self.mode):
                raw = self.train_model(imgs)
            loss, parts = self.criterion([r.float() for r in raw], targets)  # the loss in fp32
            if self.world > 1:
                loss = loss * self.world  # DDP averages gradients over ranks; YOLOv5 scales back to the global batch
            self.optimizer.zero_grad(set_to_none=True)
            self.scaler.scale(loss).backward()
            self.scaler.unscale_(self.optimizer)
            nn.utils.clip_grad_norm_(model.parameters(), 10.0)
            self.scaler.step(self.optimizer)
            self.scaler.update()
            if self.ema is not None:
                self.ema.update(model)
            mloss = (mloss * i + parts.cpu()) / (i + 1)
            seen += len(imgs)
            if self.on_batch and self.rank == 0:
                self.on_batch({"epoch": epoch, "epochs": opts.epochs, "batch": i + 1, "batches": nb,
                               "loss_kp": float(mloss[0]), "loss_obj": float(mloss[1]),
                               "loss_cls": float(mloss[2]), "lr": self.optimizer.param_groups[1]["lr"],
                               "imgs": int(len(imgs)) * self.world, "arithmetic": self.mode})
        return mloss, seen * self.world / max(time.perf_counter() - t_epoch, 1e-9)

    def _set_lr(self, it: int, epoch_float: float) -> None:
        hyp = self.hyp
        lf = lr_factor(self.budget.share(epoch_float), hyp["lrf"])
        for j, g in enumerate(self.optimizer.param_groups):
            if it < self.n_warm:
                # Biases start high and fall, weights rise from zero (YOLOv5's warm-up).
                start = hyp["warmup_bias_lr"] if j == 0 else 0.0
                g["lr"] = float(np.interp(it, [0, self.n_warm], [start * hyp["lr0"], hyp["lr0"] * lf]))
            else:
                g["lr"] = hyp["lr0"] * lf

    # -- validation and saving (rank 0) -------------------------------------------------------------------------
    def validate(self, epoch: int) -> tuple[dict, float]:
        """The EMA model on the val split, as ``predict-pose`` runs it without refinement (the network alone; for the
        zoom-in stage, after its first stage); returns (summary, fitness or NaN). A whole-frame stage is judged by
        ADD modulo what its view cannot tell apart, the zoom-in stage by ADD against the true pose."""
        if not self.frozen(epoch):  # frozen statistics are the ones the weights now fit; the EMA converges to them
            recalibrate_bn(self.ema.ema, self.train_frames, self.ds.channels, self.opts.img,
                           int(self.hyp["bn_recal_images"]), self.per_rank, self.device, self.zoom)
        if not self.val_frames:
            return {}, float("nan")

        def shown(done: int, total: int) -> None:
            if self.on_batch and self.rank == 0:
                self.on_batch({"phase": "val", "epoch": epoch, "epochs": self.opts.epochs, "batch": done,
                               "batches": total})

        if self.zoom is None:
            _, summary = evaluate(self.ema.ema, self.ds, self.val_frames, self.opts.img, self.per_rank, self.device,
                                  shown, bop=False)
            return summary, overall_fitness(summary, "add_0.1d_view")
        from xray6d.model.checkpoint import build_model
        from xray6d.model.network import module_forward
        from xray6d.model.zoom import ZoomStage

        if not hasattr(self, "_first_model"):
            self._first_model, self._first_cache = build_model(self.first).to(self.device), {}
        stage = ZoomStage(module_forward(self.ema.ema, self.device), self.ema.ema.detect.anchors.detach().cpu(),
                          *self.zoom, self.hyp["alpha"], self.hyp["beta"], self.net.num_kp)
        _, summary = evaluate(self._first_model, self.ds, self.val_frames, int(self.first["img"]), self.per_rank,
                              self.device, shown, bop=False, zoom=stage, first_cache=self._first_cache)
        return summary, overall_fitness(summary)

    def log(self, epoch: int, mloss: torch.Tensor, imgs_per_s: float, summary: dict, fit: float) -> dict:
        """Append the epoch's row to results.csv (fsynced: a killed run keeps every finished epoch)."""
        s0 = next(iter(summary.values()), {})
        row = {"epoch": epoch, "lr": self.optimizer.param_groups[1]["lr"], "loss_kp": float(mloss[0]),
               "loss_obj": float(mloss[1]), "loss_cls": float(mloss[2]), "imgs_per_s": imgs_per_s,
               **{k: s0.get(k, float("nan")) for k in CSV_FIELDS[6:-1]}, "fitness": fit}
        append_result(self.csv_path, CSV_FIELDS, row)
        return row

    def save(self, epoch: int, summary: dict, fit: float, final: bool = False) -> None:
        """best.pt when the fitness improved; last.pt (with the training state) once a period and at the end
        (the last epoch, or ``final``: the budget's)."""
        improved = not self.val_frames or (np.isfinite(fit) and fit > self.best)
        if improved:
            self.best = fit if np.isfinite(fit) else self.best
        final = final or epoch == self.opts.epochs - 1
        # By default after every epoch: a run killed in its first minute still resumes. Epochs of a few batches,
        # which would spend most of their time writing, may set a period; a resume then loses at most that.
        due = final or time.monotonic() - self.last_save >= self.opts.save_period_s
        write_best = improved and (bool(self.val_frames) or final)
        if not (due or write_best):
            return
        if self.zoom is None:
            stages = {"net": self.net.to_dict(), "model": _cpu_state(self.ema.ema), "img": self.opts.img}
        else:
            # One file runs both stages: the whole-frame one it was given at the top, this one under zoom.
            stages = {"net": self.first["net"], "model": self.first["model"], "img": self.first["img"],
                      "zoom": {"net": self.net.to_dict(), "model": _cpu_state(self.ema.ema), "img": self.zoom[0],
                               "context": self.zoom[1]}}
        state = {"format": FORMAT, **stages, "objects": object_records(self.ds.objects), "epoch": epoch,
                 "best_fitness": self.best, "opts": self.opts.model_dump(), "hyp": self.hyp,
                 "summary": _plain(summary)}
        if due:
            save_checkpoint(self.run_dir / "last.pt", {**state, "train": {
                "model": _cpu_state(self.model), "optimizer": self.optimizer.state_dict(),
                "ema_updates": self.ema.updates, "scaler": self.scaler.state_dict() if self.amp else {},
                "spent_s": self.budget.spent_s()}})
            plot_results(self.csv_path, self.run_dir / "results.png")
            self.last_save = time.monotonic()
        if write_best:
            save_checkpoint(self.run_dir / "best.pt", state)

    # -- the loop -----------------------------------------------------------------------------------------------
    def run(self) -> TrainResult:
        summary: dict = {}
        stopped = None
        self.last_save = time.monotonic()
        for epoch in range(self.start_epoch, self.opts.epochs):
            t0 = time.monotonic()
            mloss, imgs_per_s = self.train_epoch(epoch)
            if self.rank == 0:
                summary, fit = self.validate(epoch)
                stopped = self.budget.stop_after(epoch, time.monotonic() - t0)
                row = self.log(epoch, mloss, imgs_per_s, summary, fit)
                self.save(epoch, summary, fit, final=bool(stopped))
                if self.on_epoch:
                    self.on_epoch(row)
                if stopped:
                    break
            if self.world > 1:
                import torch.distributed as dist

                dist.barrier()
        if self.world > 1:
            import torch.distributed as dist

            dist.destroy_process_group()
        return TrainResult(self.run_dir, self.best, summary, stopped)


def train(opts: TrainConfig, on_batch=None, on_epoch=None, resume: str | Path | None = None) -> TrainResult:
    """Train one run (:class:`Trainer`); ``on_batch(info)`` and ``on_epoch(row)`` receive progress dicts.

    ``resume``: a ``last.pt`` (or its run folder) to continue; its configuration wins over ``opts``. With
    ``opts.points`` the run trains the point stage (:class:`xray6d.model.train_points.PointTrainer`).
    """
    if _is_point_run(opts, resume):
        from xray6d.model.train_points import PointTrainer

        return PointTrainer(opts, on_batch, on_epoch, resume).run()
    return Trainer(opts, on_batch, on_epoch, resume).run()


def _is_point_run(opts: TrainConfig, resume: str | Path | None) -> bool:
    """Whether this run trains the point stage (``--points``, or a point run's last.pt to resume)."""
    if resume is not None:
        rp = Path(resume)
        return bool(load_checkpoint(rp / "last.pt" if rp.is_dir() else rp).get("opts", {}).get("points"))
    if opts.points and opts.zoom:
        raise ConfigError(None, "--points", "and --zoom train different stages; train one, then give its best.pt "
                          "to the other as --first")
    return bool(opts.points)


def plot_results(csv_path: Path, out: Path) -> None:
    """Losses and validation metrics per epoch as one PNG."""
    plot_curves(csv_path, out, ["loss_kp", "loss_obj", "loss_cls", "lr", "add_0.1d", "add_0.05d", "add_0.02d",
                                "add_1mm", "trans_mm_mean", "rot_deg_mean", "kp_px_mean", "centre_px_mean",
                                "add_0.1d_view", "rot_view_deg_median"], 7)
