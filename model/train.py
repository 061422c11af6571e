"""Training YOLOv5-6D (DESIGN §9, paper § Training Details): Adam with warm-up and a cosine schedule, EMA weights,
AMP on CUDA, resume, and DistributedDataParallel under ``torchrun`` (NCCL on CUDA, gloo on CPU).

A run folder ``<project>/<name>/`` holds ``opts.yaml`` (the resolved options, hyper-parameters and anchors),
``results.csv`` (one row per epoch: losses, learning rate, validation metrics), ``results.png``, ``best.pt`` (by
ADD(-S) at 0.1d on the validation split) and ``last.pt`` (with the optimiser state for ``--resume``).
"""

from __future__ import annotations

import csv
import math
import os
import time
from copy import deepcopy
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np
import torch
import yaml
from torch import nn

from calibration.atomic import write_bytes_atomic
from calibration.errors import ConfigError
from labeling.reader import read_dataset
from model.data import PoseDataset, collate, read_backgrounds
from model.evaluate import evaluate, object_records, overall_fitness
from model.checkpoint import FORMAT, load_checkpoint, save_checkpoint
from model.infer import parse_device
from model.precision import autocast, cpu_isa, resolve as resolve_precision
from model.loss import PoseLoss, dataset_anchors
from model.network import VARIANTS, NetConfig, YoloPose

HYP = {
    "lr0": 1e-3, "lrf": 0.01, "momentum": 0.937, "weight_decay": 5e-4,
    "warmup_epochs": 3.0, "warmup_bias_lr": 0.1,
    "kp": 1.0, "obj": 1.0, "cls": 0.5,
    "alpha": 2.0, "beta": 0.2,  # confidence sharpness; d_T = beta * grid diagonal (the paper's 0.2)
    "anchor_t": 4.0,
    "ema_decay": 0.9999, "ema_tau": 2000.0,
    # Fraction of the last epochs trained with BatchNorm statistics frozen (eval-mode BN), so that the weights fit
    # the statistics inference will use. Off by default; tiny batches (an overfit check, fine-tuning on a few
    # frames) need it, as batch statistics of 4 images differ from the running ones by pixels of keypoint error.
    "bn_freeze": 0.0,
    # Before each validation the EMA model's BatchNorm statistics are recomputed on this many un-augmented training
    # images ("precise BN"): running averages lag weights that Adam moves quickly, and they average augmented
    # images, which inference never sees; on the simulated cube that gap moved the best prediction by 230 px.
    "bn_recal_images": 256,
}


@dataclass
class TrainOptions:
    data: str
    cfg: str = "s"
    img: int = 640
    epochs: int = 100
    batch: int = 16
    device: str = "cpu"
    name: str = "exp"
    project: str = "runs/train-pose"
    workers: int = 2
    seed: int = 0
    augment: bool = True
    backgrounds: str | None = None
    cache: bool = False
    exist_ok: bool = False
    save_period_s: float = 60.0  # last.pt and results.png at most this often (and after the last epoch)
    hyp: dict = field(default_factory=dict)
    aug: dict = field(default_factory=dict)
    precision: str = "auto"  # auto, fp32 or bf16 (model/precision.py)
    # > 0: train on crop x crop windows around the objects at the pixel scale of input size ``img`` (the frame's
    # long side letterboxed to img), instead of the whole frame at img x img. Inference runs on whole frames at img.
    crop: int = 0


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


def load_hyp(path: str | Path) -> tuple[dict, dict]:
    """Hyper-parameter overrides from YAML: keys of :data:`HYP`, and an optional ``aug`` mapping with keys of
    :data:`model.data.DEFAULT_AUG`. Returns (hyp, aug) overrides; unknown keys and non-numbers are errors."""
    from calibration.config import read_yaml
    from model.data import DEFAULT_AUG

    raw = read_yaml(path)
    aug = raw.pop("aug", {}) or {}
    out = []
    for where, given, allowed in (("", raw, HYP), ("aug.", aug, DEFAULT_AUG)):
        if not isinstance(given, dict):
            raise ConfigError(path, where.rstrip(".") or "hyp", "must be a mapping of names to numbers")
        for k, v in given.items():
            if k not in allowed:
                raise ConfigError(path, f"{where}{k}", f"unknown; allowed: {', '.join(allowed)}")
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v < 0:
                raise ConfigError(path, f"{where}{k}", f"is {v!r}; must be a non-negative number")
        out.append({k: float(v) for k, v in given.items()})
    return out[0], out[1]


def anchors_for(frames, img: int, seed: int = 0) -> tuple:
    """:func:`model.loss.dataset_anchors` from the frames' keypoint extents at the training input size ``img``."""
    ext = [(o.keypoints_px.max(0) - o.keypoints_px.min(0)) * img / max(fr.image_size)
           for fr in frames for o in fr.objects]
    return dataset_anchors(np.array(ext), seed)


@torch.no_grad()
def recalibrate_bn(model: nn.Module, frames, channels: int, img: int, images: int, batch: int,
                   device: torch.device) -> None:
    """Recompute every BatchNorm's running mean and variance of ``model`` as the plain average over ``images``
    un-augmented frames (evenly spread over ``frames``), at the training input size."""
    bns = [m for m in model.modules() if isinstance(m, nn.BatchNorm2d)]
    if not bns or images <= 0 or not frames:
        return
    idx = np.linspace(0, len(frames) - 1, min(images, len(frames))).round().astype(int)
    data = PoseDataset([frames[i] for i in np.unique(idx)], channels, img)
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


def next_run_dir(project: Path, name: str, exist_ok: bool) -> Path:
    d = project / name
    if exist_ok or not d.exists():
        return d
    k = 2
    while (project / f"{name}{k}").exists():
        k += 1
    return project / f"{name}{k}"


def _dist():
    """(rank, world size, local rank) under torchrun, else (0, 1, 0)."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    return int(os.environ.get("RANK", "0")), world, int(os.environ.get("LOCAL_RANK", "0"))


def lr_factor(epoch_float: float, epochs: int, lrf: float) -> float:
    """Cosine from 1 to ``lrf`` over the run."""
    return ((1 - math.cos(epoch_float * math.pi / epochs)) / 2) * (lrf - 1) + 1


CSV_FIELDS = ["epoch", "lr", "loss_kp", "loss_obj", "loss_cls", "imgs_per_s", "add_0.1d", "add_0.05d", "add_0.02d",
              "add_1mm", "proj_5px", "trans_mm_mean", "rot_deg_mean", "add_mm_mean", "kp_px_mean", "centre_px_mean",
              "fitness"]


def train(opts: TrainOptions, on_batch=None, on_epoch=None, resume: str | Path | None = None) -> TrainResult:
    """Train; ``on_batch(info)`` and ``on_epoch(row)`` receive progress dicts (the CLI draws them).

    ``resume``: a ``last.pt`` (or its run folder) to continue; its options win over ``opts``.
    """
    rank, world, local_rank = _dist()
    ckpt = None
    if resume is not None:
        rp = Path(resume)
        rp = rp / "last.pt" if rp.is_dir() else rp
        ckpt = load_checkpoint(rp)
        if "train" not in ckpt:
            raise ConfigError(rp, "weights", "holds no training state; resume from last.pt")
        opts = TrainOptions(**ckpt["opts"])
        run_dir = rp.parent
        _truncate_results(run_dir / "results.csv", int(ckpt["epoch"]))
    else:
        # Absolute, so that --resume works from any working directory.
        opts = replace(opts, data=str(Path(opts.data).resolve()), project=str(Path(opts.project).resolve()))
    if opts.cfg not in VARIANTS:
        raise ConfigError(None, "--cfg", f"is {opts.cfg!r}; allowed: {', '.join(VARIANTS)}")
    if opts.img % 32 or not 32 <= opts.img <= 4096:
        raise ConfigError(None, "--img", f"is {opts.img}; must be a multiple of 32 (the largest stride), 32 to 4096")
    if opts.crop and (opts.crop % 32 or not 64 <= opts.crop <= opts.img):
        raise ConfigError(None, "--crop", f"is {opts.crop}; a multiple of 32 from 64 to --img ({opts.img})")
    parse_device(opts.device)
    project = Path(opts.project)
    if project.exists() and not project.is_dir():
        raise ConfigError(project, "--project", "is a file; give the folder that holds run folders")
    if opts.backgrounds is not None and not Path(opts.backgrounds).is_dir():
        raise ConfigError(opts.backgrounds, "--backgrounds", "not a folder of background images")
    hyp = {**HYP, **opts.hyp}
    ds = read_dataset(opts.data)
    train_frames = ds.split("train")
    val_frames = ds.splits.get("val") or []
    if world > 1:
        import torch.distributed as dist

        backend = "nccl" if opts.device.startswith("cuda") else "gloo"
        if not dist.is_initialized():
            dist.init_process_group(backend)
        device = torch.device(f"cuda:{local_rank}" if opts.device.startswith("cuda") else "cpu")
        if device.type == "cuda":
            torch.cuda.set_device(device)
    else:
        device = torch.device(opts.device)
    torch.manual_seed(opts.seed + rank)

    if ckpt is None:
        net = NetConfig(opts.cfg, ds.channels, len(ds.objects), anchors_for(train_frames, opts.img, opts.seed))
        run_dir = next_run_dir(Path(opts.project), opts.name, opts.exist_ok)
    else:
        net = NetConfig.from_dict(ckpt["net"])
    model = YoloPose(net).to(device)
    if ckpt is not None:
        model.load_state_dict(ckpt["train"]["model"])

    # Decay on convolution weights only, not on BatchNorm or biases (YOLOv5's grouping).
    decay, no_decay = [], []
    for mod in model.modules():
        for pname, p in mod.named_parameters(recurse=False):
            (decay if pname == "weight" and not isinstance(mod, nn.BatchNorm2d) else no_decay).append(p)
    optimizer = torch.optim.Adam([{"params": no_decay, "weight_decay": 0.0},
                                  {"params": decay, "weight_decay": hyp["weight_decay"]}],
                                 lr=hyp["lr0"], betas=(hyp["momentum"], 0.999))
    ema = ModelEMA(model, hyp["ema_decay"], hyp["ema_tau"]) if rank == 0 else None
    start_epoch, best = 0, -1.0
    if ckpt is not None:
        optimizer.load_state_dict(ckpt["train"]["optimizer"])
        if ema is not None:
            ema.ema.load_state_dict(ckpt["model"])
            ema.updates = int(ckpt["train"]["ema_updates"])
        start_epoch, best = int(ckpt["epoch"]) + 1, float(ckpt["best_fitness"])

    mode = resolve_precision(opts.precision, device)
    amp = mode == "amp"
    scaler = torch.amp.GradScaler("cuda", enabled=amp)
    if mode == "bf16":
        # oneDNN's bf16 convolutions want channels-last; the weights stay fp32 (autocast casts per op).
        model = model.to(memory_format=torch.channels_last)
    if ckpt is not None and amp and ckpt["train"].get("scaler"):
        scaler.load_state_dict(ckpt["train"]["scaler"])
    backgrounds = read_backgrounds(opts.backgrounds, ds.channels) if opts.backgrounds else None
    dataset = PoseDataset(train_frames, ds.channels, opts.img, opts.augment, opts.aug, backgrounds, opts.seed,
                          cache=opts.cache, crop=opts.crop)
    per_rank = max(opts.batch // world, 1)
    shuffle = torch.Generator()
    sampler = torch.utils.data.distributed.DistributedSampler(dataset, world, rank, seed=opts.seed) \
        if world > 1 else None
    loader = torch.utils.data.DataLoader(dataset, batch_size=per_rank, shuffle=sampler is None, sampler=sampler,
                                         num_workers=opts.workers, collate_fn=collate, drop_last=False,
                                         persistent_workers=False, generator=shuffle)
    train_model = model
    if world > 1:
        train_model = nn.parallel.DistributedDataParallel(model, device_ids=[local_rank] if amp else None)
    criterion = PoseLoss(model, hyp)
    nb = len(loader)
    n_warm = min(max(round(hyp["warmup_epochs"] * nb), 1), max(opts.epochs * nb // 2, 1))

    if rank == 0:
        run_dir.mkdir(parents=True, exist_ok=True)
        resolved = {"opts": asdict(opts), "hyp": hyp, "net": net.to_dict(), "dataset": str(Path(opts.data).resolve()),
                    "world_size": world, "objects": [o.name for o in ds.objects],
                    "arithmetic": {"mode": mode, "cpu_isa": cpu_isa()}}
        write_bytes_atomic(run_dir / "opts.yaml", yaml.safe_dump(resolved, sort_keys=False).encode())
    csv_path = run_dir / "results.csv"
    summary: dict = {}
    last_save = time.monotonic()
    for epoch in range(start_epoch, opts.epochs):
        train_model.train()
        freeze_from = math.ceil(opts.epochs * (1 - hyp["bn_freeze"]))
        frozen = epoch >= freeze_from
        if frozen:
            if epoch == freeze_from:
                # Freeze at precise statistics, so that the last epochs fit the weights to what inference uses.
                recalibrate_bn(model, train_frames, ds.channels, opts.img, int(hyp["bn_recal_images"]), per_rank,
                               device)
            for mod in model.modules():
                if isinstance(mod, nn.BatchNorm2d):
                    mod.eval()
        dataset.epoch = epoch
        if sampler is not None:
            sampler.set_epoch(epoch)
        # The order of an epoch depends on (seed, epoch) only, so a resumed run repeats an uninterrupted one.
        shuffle.manual_seed(opts.seed * 1_000_003 + epoch)
        mloss = torch.zeros(3)
        t_epoch, seen = time.perf_counter(), 0
        for i, (imgs, targets, _, _) in enumerate(loader):
            it = i + nb * epoch
            lf = lr_factor(epoch + i / nb, opts.epochs, hyp["lrf"])
            for j, g in enumerate(optimizer.param_groups):
                if it < n_warm:
                    # Biases start high and fall, weights rise from zero (YOLOv5's warm-up).
                    start = hyp["warmup_bias_lr"] if j == 0 else 0.0
                    g["lr"] = float(np.interp(it, [0, n_warm], [start * hyp["lr0"], hyp["lr0"] * lf]))
                else:
                    g["lr"] = hyp["lr0"] * lf
            imgs, targets = imgs.to(device, non_blocking=True), targets.to(device)
            if mode == "bf16":
                imgs = imgs.contiguous(memory_format=torch.channels_last)
            with autocast(mode):
                raw = train_model(imgs)
            loss, parts = criterion([r.float() for r in raw], targets)  # the loss in fp32
            if world > 1:
                loss = loss * world  # DDP averages gradients over ranks; YOLOv5 scales back to the global batch
            optimizer.zero_grad(set_to_none=True)
            scaler.scale(loss).backward()
            scaler.unscale_(optimizer)
            nn.utils.clip_grad_norm_(model.parameters(), 10.0)
            scaler.step(optimizer)
            scaler.update()
            if ema is not None:
                ema.update(model)
            mloss = (mloss * i + parts.cpu()) / (i + 1)
            seen += len(imgs)
            if on_batch and rank == 0:
                on_batch({"epoch": epoch, "epochs": opts.epochs, "batch": i + 1, "batches": nb,
                          "loss_kp": float(mloss[0]), "loss_obj": float(mloss[1]), "loss_cls": float(mloss[2]),
                          "lr": optimizer.param_groups[1]["lr"], "imgs": int(len(imgs)) * world,
                          "arithmetic": mode})
        imgs_per_s = seen * world / max(time.perf_counter() - t_epoch, 1e-9)
        if rank == 0:
            fit = float("nan")
            summary = {}
            if not frozen:  # frozen statistics are the ones the weights now fit; the EMA converges to them
                recalibrate_bn(ema.ema, train_frames, ds.channels, opts.img, int(hyp["bn_recal_images"]),
                               per_rank, device)
            if val_frames:
                _, summary = evaluate(ema.ema, ds, val_frames, opts.img, per_rank, device, bop=False)
                fit = overall_fitness(summary)
            s0 = next(iter(summary.values()), {})
            row = {"epoch": epoch, "lr": optimizer.param_groups[1]["lr"], "loss_kp": float(mloss[0]),
                   "loss_obj": float(mloss[1]), "loss_cls": float(mloss[2]), "imgs_per_s": imgs_per_s,
                   **{k: s0.get(k, float("nan")) for k in CSV_FIELDS[6:-1]}, "fitness": fit}
            new = not csv_path.exists()
            with open(csv_path, "a", newline="") as fh:
                w = csv.DictWriter(fh, fieldnames=CSV_FIELDS)
                if new:
                    w.writeheader()
                w.writerow(row)
                fh.flush()
                os.fsync(fh.fileno())
            improved = not val_frames or (np.isfinite(fit) and fit > best)
            if improved:
                best = fit if np.isfinite(fit) else best
            state = {"format": FORMAT, "net": net.to_dict(), "model": _cpu_state(ema.ema), "img": opts.img,
                     "objects": object_records(ds), "epoch": epoch, "best_fitness": best, "opts": asdict(opts),
                     "hyp": hyp, "summary": _plain(summary)}
            final = epoch == opts.epochs - 1
            # Epochs of a few batches would spend most of their time writing; a resume loses at most the period.
            if final or time.monotonic() - last_save >= opts.save_period_s:
                save_checkpoint(run_dir / "last.pt", {**state, "train": {
                    "model": _cpu_state(model), "optimizer": optimizer.state_dict(), "ema_updates": ema.updates,
                    "scaler": scaler.state_dict() if amp else {}}})
                plot_results(csv_path, run_dir / "results.png")
                last_save = time.monotonic()
            if improved and (val_frames or final):
                save_checkpoint(run_dir / "best.pt", state)
            if on_epoch:
                on_epoch(row)
        if world > 1:
            import torch.distributed as dist

            dist.barrier()
    if world > 1:
        import torch.distributed as dist

        dist.destroy_process_group()
    return TrainResult(run_dir, best, summary)


def _truncate_results(path: Path, last_epoch: int) -> None:
    """Drop rows of epochs after the checkpoint: last.pt is written at most once a period, results.csv every epoch."""
    if not path.exists():
        return
    with open(path, newline="") as fh:
        rows = [r for r in csv.DictReader(fh) if int(r["epoch"]) <= last_epoch]
    import io

    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=CSV_FIELDS)
    w.writeheader()
    w.writerows(rows)
    write_bytes_atomic(path, buf.getvalue().encode())


def _cpu_state(model: nn.Module) -> dict:
    return {k: v.detach().float().cpu().clone() if v.dtype.is_floating_point else v.detach().cpu().clone()
            for k, v in model.state_dict().items()}


def _plain(summary: dict) -> dict:
    return {k: {kk: (float(vv) if isinstance(vv, (float, np.floating, int)) else vv) for kk, vv in v.items()}
            for k, v in summary.items()}


def plot_results(csv_path: Path, out: Path) -> None:
    """Losses and validation metrics per epoch as one PNG."""
    # A Figure of its own, not pyplot: no backend is switched in the caller's process (a notebook keeps its own).
    from matplotlib.figure import Figure

    with open(csv_path) as fh:
        rows = list(csv.DictReader(fh))
    if not rows:
        return
    ep = [int(r["epoch"]) for r in rows]
    keys = ["loss_kp", "loss_obj", "loss_cls", "lr", "add_0.1d", "add_0.05d", "add_0.02d", "add_1mm",
            "trans_mm_mean", "rot_deg_mean", "kp_px_mean", "centre_px_mean"]
    fig = Figure(figsize=(19, 6))
    axes = fig.subplots(2, 6)
    for ax, k in zip(axes.ravel(), keys):
        ax.plot(ep, [float(r[k]) for r in rows], marker=".")
        ax.set_title(k)
        ax.set_xlabel("epoch")
    fig.tight_layout()
    tmp = out.with_name(f".{out.name}.tmp.png")
    fig.savefig(tmp, dpi=80)
    tmp.replace(out)
