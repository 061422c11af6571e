"""Training throughput on CPU, and a fixed-budget run on a simulated dataset reporting ADD(-S) 0.1d on its
validation split (and test split, where there is one).

    .venv/bin/python bench/train.py                     # throughput only (about a minute)
    .venv/bin/python bench/train.py --budget-min 30     # plus the fixed-budget run (variant n, reduced size)
    .venv/bin/python bench/train.py --budget-min 60 --plan screw_train.yaml --test-plan screw_phantom_test.yaml \
        --frames 600 --test-frames 200 --backgrounds 0  # the screw protocol: phantom test split never seen

The budget run renders a cube dataset at the C-arm geometry of the paper (960x742, SID 900-1200 mm, FOV 250-400 mm,
cube 600-800 mm from the source), or, with ``--plan``, acquires the plan's distribution in the simulator (its
``samples`` set to ``--frames``) and labels it from the truth, with ``--test-plan`` as the test split. It measures
images/s at the run's settings, sets the epoch counts that fill the budget, trains with the paper's augmentation
(backgrounds rendered by the simulator) the whole-frame stage (``--first-share`` of the budget) and then the second
stage on ``--zoom`` px windows (``--second``: the point network for a class with fiducials or a screw's axis, the
zoom-in for one without; ``--zoom 0`` trains the whole-frame stage alone, ``--first`` reuses one), stopped after
the epoch past which another would overrun the budget (unless ``--zoom-epochs`` fixes its count), and evaluates best.pt: the network alone (both stages, no
refinement: ``val_add_01d_net``, ``val_add_1mm_net``, ``val_rot_deg_net``, the median rotation error modulo what the
view cannot tell apart) beside the refined pipeline (fiducials read, meshes registered: ``val_add_01d``,
``val_add_1mm``). Prints one JSON object on its last line.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from xray6d.dataset.reader import read_dataset  # noqa: E402
from xray6d.model.data import PoseDataset, collate  # noqa: E402
from xray6d.model.register import Mesh  # noqa: E402
from xray6d.model.evaluate import evaluate  # noqa: E402
from xray6d.model.checkpoint import build_model, load_checkpoint  # noqa: E402
from xray6d.model.loss import PoseLoss  # noqa: E402
from xray6d.model.network import NetConfig, YoloPose  # noqa: E402
from xray6d.model.config import HYP, TrainConfig  # noqa: E402
from xray6d.model.train import anchors_for, next_run_dir, train  # noqa: E402
from xray6d.hardware.sim.oracle import SimGeometry, make_sim_dataset, render_backgrounds  # noqa: E402
from xray6d.labeling.oracle import dataset_from_session  # noqa: E402
from xray6d.config import read_yaml  # noqa: E402
from xray6d.resources import resolve  # noqa: E402


def plan_variant(plan: str, out: Path, samples: int, sid=None, fov=None, seed: int | None = None) -> Path:
    """A copy of ``plan`` (a file or a bundled name) with ``samples`` poses drawn from the same grid, optionally
    other SID and FOV ranges (mm) and seed; its lab and object paths made absolute. The poses of a random grid
    are a sample of its distribution, so fewer samples keep the distribution (a --limit would keep the first frames
    of the nearest-neighbour path instead). A stepped axis becomes uniform over its span, since a product grid
    visited ``samples`` times would hold ``samples`` times its size; ``samples`` is shared among the placements."""
    import yaml

    src = resolve(plan, "plans", "--plan")
    doc = read_yaml(src)
    for key in ("lab", "object"):
        if key in doc and not Path(doc[key]).is_absolute():
            doc[key] = str((src.parent / doc[key]).resolve())
    for key, axis in doc["grid"].items():
        if isinstance(axis, dict) and "step" in axis:
            doc["grid"][key] = {"uniform": [float(axis["start"]), float(axis["stop"])]}
    doc["grid"]["samples"] = max(1, -(-samples // max(1, len(doc.get("placements") or [None]))))
    for key, rng in (("sid", sid), ("fov", fov)):
        if rng is not None:
            doc["grid"][key] = {"uniform": [float(rng[0]), float(rng[1])]}
    if seed is not None:
        doc["seed"] = seed
    out.write_text(yaml.safe_dump(doc, sort_keys=False))
    return out


def acquire_sim(plan: Path, session: Path) -> Path:
    """Run ``plan`` on the simulated lab into ``session`` (the acquire command, as a user runs it)."""
    acquire = Path(sys.executable).with_name("acquire")
    p = subprocess.run([str(acquire), "run", "--plan", str(plan), "--out", str(session)], capture_output=True,
                       text=True)
    if p.returncode != 0:
        raise SystemExit(f"acquire run --plan {plan} failed:\n{p.stderr[-2000:]}")
    return session


def images_per_s(data: Path, variant: str, img: int, batch: int, steps: int = 6, augment: bool = True,
                 crop: int = 0, zoom: tuple[int, float] | None = None) -> float:
    """Steady-state training images/s (data loading in the main process, as --workers 0), with the targets
    training uses (the whole frame's view poses, or the zoom-in stage's windows)."""
    ds = read_dataset(data)
    frames = ds.split("train")
    model = YoloPose(NetConfig(variant, ds.channels, len(ds.objects), anchors_for(frames, img, zoom=zoom)))
    loss_fn = PoseLoss(model, HYP)
    opt = torch.optim.Adam(model.parameters(), 1e-3)
    loader = torch.utils.data.DataLoader(PoseDataset(frames, ds.channels, img, augment=augment, crop=crop,
                                                     objects=ds.objects, stage="zoom" if zoom else "whole",
                                                     zoom=zoom, hyp=HYP),
                                         batch_size=batch,
                                         shuffle=True, num_workers=0, collate_fn=collate, drop_last=True)
    it = iter(loader)
    n, t0 = 0, None
    for step in range(steps + 2):
        try:
            imgs, targets, _, _ = next(it)
        except StopIteration:
            it = iter(loader)
            imgs, targets, _, _ = next(it)
        if step == 2:  # the first steps allocate and warm caches
            t0, n = time.perf_counter(), 0
        loss, _ = loss_fn(model(imgs), targets)
        opt.zero_grad()
        loss.backward()
        opt.step()
        n += len(imgs)
    return n / (time.perf_counter() - t0)


def _epoch_row(t0: float, stage: str, epochs: int, curve: list, last: dict):
    """on_epoch for train(): the learning curve [stage, epoch, wall s, val ADD 0.1d %, rot modulo view (median)]
    and a line on stderr."""

    def on_epoch(row):
        last.update(row)
        curve.append([stage, row["epoch"] + 1, round(time.perf_counter() - t0), round(row["add_0.1d"], 2),
                      round(row["rot_view_deg_median"], 2)])
        print(f"{stage} epoch {row['epoch'] + 1}/{epochs}  kp {row['loss_kp']:.4f}  "
              f"ADD 0.1d {row['add_0.1d']:.1f} % (modulo the view {row['add_0.1d_view']:.1f} %)  "
              f"kp {row['kp_px_mean']:.2f} px  centre {row['centre_px_mean']:.2f} px  t {row['trans_mm_mean']:.2f} mm  "
              f"R {row['rot_view_deg_median']:.2f} deg median modulo the view  lr {row['lr']:.2e}  "
              f"{time.perf_counter() - t0:.0f} s", file=sys.stderr, flush=True)

    return on_epoch


def _point_row(t0: float, epochs: int, curve: list, last: dict):
    """on_epoch for a point-stage run: as :func:`_epoch_row`, with the points' own figures on the line."""

    def on_epoch(row):
        now = time.perf_counter()
        last.update(row)
        curve.append(["points", row["epoch"] + 1, round(now - t0), round(row["add_0.1d"], 2),
                      round(row["rot_view_deg_median"], 3)])
        print(f"points epoch {row['epoch'] + 1}/{epochs}  focal {row['loss_focal']:.4f}  offset "
              f"{row['loss_offset']:.4f}  found {row['points_found_1px']:.1f} % within 1 px, "
              f"{row['points_px_median']:.3f} px median  ADD 0.1d {row['add_0.1d']:.1f} %  1 mm {row['add_1mm']:.1f} %"
              f"  R {row['rot_view_deg_median']:.3f} deg median  lr {row['lr']:.2e}  {now - t0:.0f} s",
              file=sys.stderr, flush=True)

    return on_epoch


def _stage_budget(fixed, deadline: float) -> float | None:
    """A stage's ``budget_min`` (:class:`xray6d.model.config.TrainConfig`): what is left until ``deadline`` (a
    ``time.perf_counter()`` value), or None where its epoch count is ``fixed``. The trainer's cosine then ends at the
    budget whatever the epochs' speed, and the probe's epoch count is only their most."""
    return None if fixed else max(deadline - time.perf_counter(), 1.0) / 60.0


def _stopped(res, out: dict, key: str) -> None:
    if res.stopped:
        print(res.stopped, file=sys.stderr, flush=True)
        out[key] = res.stopped


def point_images_per_s(data: Path, window: int, batch: int, width: int = 16, steps: int = 6) -> float:
    """Training images/s of the point stage of ``width`` (forward, targets, backward) on augmented windows."""
    from xray6d.model.points import (PointConfig, PointNet, point_layout, point_loss, point_slots, point_targets,
                                     slot_maps)

    ds = read_dataset(data)
    frames = ds.split("train")
    e, layout = point_slots(ds.objects), point_layout(ds.objects)
    maps = sum(n for _, n in layout)
    data_ = PoseDataset(frames, ds.channels, window, True, objects=ds.objects, stage="zoom", zoom=(window, 1.5),
                        hyp=HYP, fiducials=e, axis=True, relevel=ds.channels == 1)
    model = PointNet(PointConfig(ds.channels, maps, width, relevel=ds.channels == 1))
    opt = torch.optim.Adam(model.parameters(), 1e-3)
    loader = torch.utils.data.DataLoader(data_, batch_size=batch, shuffle=True, collate_fn=collate)
    t, n, step = time.perf_counter(), 0, 0
    while step < steps:
        for imgs, tg, _, _ in loader:
            if step == 2:  # the first steps allocate and warm caches
                t, n = time.perf_counter(), 0
            pts = tg[:, 2 + 18 * data_.groups:].reshape(len(tg), e, 2)
            per = torch.from_numpy(slot_maps(layout, tg[:, 1].long().numpy(), e))
            heat, off, mask = point_targets(pts, tg[:, 0].long(), per, (len(imgs), maps, window // 2, window // 2))
            loss, _ = point_loss(model(imgs), heat, off, mask)
            opt.zero_grad()
            loss.backward()
            opt.step()
            n, step = n + len(imgs), step + 1
            if step >= steps:
                break
    return n / (time.perf_counter() - t)


def first_stage_errors(ckpt_path: Path, ds, frames, context: float) -> dict:
    """How far the whole-frame stage puts the zoom-in window from where the truth would: the centroid's offset as a
    fraction of the window's side and the log ratio of the keypoints' extent (90th percentiles of the absolute
    values), against which the training jitter (hyp zoom_shift, zoom_scale) is set."""
    import numpy as np

    from xray6d.model.data import read_image
    from xray6d.model.infer import PoseEstimator

    est = PoseEstimator(load_checkpoint(ckpt_path), "fast", zoom=False)
    shift, scale = [], []
    for fr in frames:
        dets = {d.class_id: d for d in est.predict(read_image(fr.image_path, ds.channels), fr.K, 0.0)}
        for o in fr.objects:
            d = dets.get(o.class_id)
            if d is None:
                continue
            ext_t = float(np.ptp(o.keypoints_px, axis=0).max())
            ext_p = float(np.ptp(d.keypoints_px, axis=0).max())
            shift.append(float(np.abs(d.keypoints_px[0] - o.keypoints_px[0]).max()) / (context * ext_t))
            scale.append(abs(np.log(max(ext_p, 1e-3) / ext_t)))
    if not shift:
        return {}
    return {"first_shift_p90": round(float(np.percentile(shift, 90)), 4),
            "first_scale_p90": round(float(np.percentile(scale, 90)), 4), "first_frames": len(shift)}


def budget_run(a, data: Path, work: Path, ips: float, geo) -> dict:
    """The fixed-budget run: whole-frame stage, zoom-in stage, the network alone and refined on val (and test)."""
    out: dict = {}
    ds0 = read_dataset(data)
    n_train = len(ds0.split("train"))
    # Validation runs on whole frames at --img every epoch: time one pass (an untrained net costs the same)
    # and give each epoch its training and its validation (plus the precise-BN pass, about as long).
    probe = YoloPose(NetConfig("n", ds0.channels, 1, anchors_for(ds0.split("train"), a.img))).eval()
    tv = time.perf_counter()
    evaluate(probe, ds0, ds0.split("val"), a.img, bop=False)
    val_s = (time.perf_counter() - tv) * 1.5
    # The second stage: the point network for a class with fiducials (it finds them to a tenth of a pixel, where
    # the zoom-in's keypoints stayed 16 px off in an hour) or a screw (its ends and widths), the zoom-in else.
    from xray6d.model.points import point_slots

    second = a.second if a.second != "auto" else ("points" if point_slots(ds0.objects[:1]) else "zoom")
    out["second_stage"] = second if a.zoom else None
    out["seed"] = a.seed
    share = a.first_share if a.zoom else 1.0
    epochs = a.epochs or max(int(a.budget_min * 60 * share / (n_train / ips + val_s)), 1)
    out["budget_val_s_per_epoch_estimate"] = round(val_s, 1)
    bg = render_backgrounds(work / "backgrounds", a.backgrounds, SimGeometry(), seed=1) if a.backgrounds else None
    hyp = {} if a.bn_recal is None else {"bn_recal_images": a.bn_recal}
    if a.clutter:
        hyp["aug"] = {"clutter": a.clutter}
    common = dict(data=str(data / "dataset.yaml"), cfg="n", batch=a.batch, workers=0, project=str(work / "runs"),
                  backgrounds=bg and str(bg), cache=True, augment=not a.no_augment, hyp=hyp, seed=a.seed)
    t = time.perf_counter()
    curve: list = []
    last: dict = {}
    if a.first:
        # A whole-frame stage trained before on this dataset: its share of the budget counts as spent.
        best = Path(a.first)
        t -= a.budget_min * 60 * share
        out["first_minutes"] = None
        out["first"] = str(best.resolve())
    else:
        # The probe times validation on an untrained net, which detects nothing; once it detects, each frame's
        # pose and errors cost more (on 12-24 epochs of 33-50 s where 25 were planned). The stage's schedule is
        # then its share of the budget (its learning rate at the floor by the share's end) and it stops there, as
        # the second does at the budget, unless --epochs fixes its count.
        whole_dir = next_run_dir(work / "runs", "budget", False)
        res = train(TrainConfig(img=a.img, epochs=epochs, name=whole_dir.name, exist_ok=True, crop=a.crop,
                                budget_min=_stage_budget(a.epochs, t + a.budget_min * 60 * share), **common),
                    on_epoch=_epoch_row(t, "whole", epochs, curve, last))
        _stopped(res, out, "first_stopped")
        best = whole_dir / "best.pt"
        out["first_minutes"] = round((time.perf_counter() - t) / 60, 1)
    zoom_epochs = 0
    if a.zoom and second == "points":
        zips = point_images_per_s(data / "dataset.yaml", a.zoom, a.batch, a.points_width)
        out[f"train_imgs_per_s_points{a.zoom}"] = round(zips, 2)
        left = a.budget_min * 60 - (time.perf_counter() - t)
        # Its validation: the cached first stage, a window and the pose per frame, and the points in windows on
        # the truth; about half the whole frame's (measured: 9 s for 180 frames).
        zoom_epochs = a.zoom_epochs or max(int(left / (n_train / zips + 0.5 * val_s)), 1)
        points_dir = next_run_dir(work / "runs", "budget-points", False)
        res = train(TrainConfig(img=a.img, epochs=zoom_epochs, name=points_dir.name, exist_ok=True, points=a.zoom,
                                points_width=a.points_width, val_views=a.val_views, first=str(best),
                                budget_min=_stage_budget(a.zoom_epochs, t + a.budget_min * 60),
                                **common),
                    on_epoch=_point_row(t, zoom_epochs, curve, last))
        _stopped(res, out, "budget_stopped")
        best = points_dir / "best.pt"
    elif a.zoom:
        out.update(first_stage_errors(best, ds0, ds0.split("val"), 1.5))
        zoom = (a.zoom, 1.5)
        zips = images_per_s(data / "dataset.yaml", "n", a.img, a.batch, zoom=zoom)
        out[f"train_imgs_per_s_n_zoom{a.zoom}"] = round(zips, 2)
        left = a.budget_min * 60 - (time.perf_counter() - t)
        # The zoom-in stage's validation (the cached first stage, a window per frame, precise BN on windows) took as
        # long as the whole frame's: a third of it, as first assumed, planned 79 epochs of 35 s for 34 minutes.
        zoom_val_s = val_s
        zoom_epochs = a.zoom_epochs or max(int(left / (n_train / zips + zoom_val_s)), 1)
        zoom_dir = next_run_dir(work / "runs", "budget-zoom", False)
        res = train(TrainConfig(img=a.img, epochs=zoom_epochs, name=zoom_dir.name, exist_ok=True, zoom=a.zoom,
                                first=str(best), budget_min=_stage_budget(a.zoom_epochs, t + a.budget_min * 60),
                                **common),
                    on_epoch=_epoch_row(t, "zoom", zoom_epochs, curve, last))
        _stopped(res, out, "budget_stopped")
        best = zoom_dir / "best.pt"
    wall = time.perf_counter() - t
    ds = read_dataset(data)
    name = ds.objects[0].name
    ckpt = load_checkpoint(best)
    from xray6d.model.points import PointStage
    from xray6d.model.zoom import ZoomStage

    model, zstage, pstage = build_model(ckpt), ZoomStage.from_checkpoint(ckpt), PointStage.from_checkpoint(ckpt)
    refined_by = "fiducials" if ds.objects[0].fiducials_mm is not None else (
        "registration" if Mesh.of(ds.objects[0]) is not None else None)
    splits = [("val", ds.split("val"))] + ([("test", ds.split("test"))] if ds.splits.get("test") else [])
    for split, frames in splits:
        # The network alone (both stages), as predict-pose runs by default; then --refine beside it.
        _, net = evaluate(model, ds, frames, a.img, zoom=zstage, points=pstage)
        n = net[name]
        out.update({f"{split}_add_01d_net": round(n["add_0.1d"], 2), f"{split}_add_1mm_net": round(n["add_1mm"], 2),
                    f"{split}_add_005d_net": round(n["add_0.05d"], 2),
                    f"{split}_add_002d_net": round(n["add_0.02d"], 2),
                    f"{split}_rot_deg_net": round(n["rot_view_deg_median"], 3),
                    f"{split}_kp_px_net": round(n["kp_px_mean"], 2)})
        if refined_by:
            _, ref = evaluate(model, ds, frames, a.img, zoom=zstage, points=pstage, fiducials="refine",
                              registration="on", bop=False)
            r = ref[name]
            out.update({f"{split}_add_01d": round(r["add_0.1d"], 2), f"{split}_add_1mm": round(r["add_1mm"], 2),
                        f"{split}_rot_deg": round(r["rot_view_deg_median"], 3)})
        else:
            out.update({f"{split}_add_01d": round(n["add_0.1d"], 2), f"{split}_add_1mm": round(n["add_1mm"], 2)})
        out[f"budget_{split}"] = {k: (round(v, 3) if isinstance(v, float) else v) for k, v in n.items()}
    out.update({"object": name, "metric": net[name]["metric"], "plan": a.plan, "test_plan": a.test_plan,
                "refined_by": refined_by, "minutes": round(wall / 60, 1), "imgs_per_s": ips,
                "settings": {"variant": "n", "img": a.img, "crop": a.crop, "zoom": a.zoom, "second": second, "batch": a.batch,
                             "frames": a.frames, "epochs": epochs, "zoom_epochs": zoom_epochs,
                             "augment": not a.no_augment,
                             "sid_mm": a.sid or (None if a.plan else list(geo.sid_mm)),
                             "fov_mm": a.fov or (None if a.plan else list(geo.fov_mm)),
                             "test_sid_mm": a.test_sid, "test_fov_mm": a.test_fov,
                             "backgrounds": a.backgrounds, "clutter": a.clutter},
                "curve_stage_epoch_s_add01d_rotdeg": curve, "budget_wall_s": round(wall, 1),
                "budget_train_frames": n_train, "budget_val_frames": net[name]["frames"]})
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--budget-min", type=float, default=0.0, help="minutes of the fixed-budget run; 0 skips it")
    ap.add_argument("--frames", type=int, default=600, help="frames of the budget run's dataset (70/30 split)")
    ap.add_argument("--img", type=int, default=384, help="input size of the budget run")
    ap.add_argument("--batch", type=int, default=16)
    ap.add_argument("--out", type=Path, default=None, help="keep the dataset and run here")
    ap.add_argument("--max-rotation", type=float, default=None, metavar="DEG",
                    help="orientations within DEG of one pose instead of any (a one-side-up protocol)")
    ap.add_argument("--sid", type=float, nargs=2, default=None, metavar=("LO", "HI"),
                    help="SID range of the dataset, mm (default SimGeometry's 900-1200; cube_sides.yaml: 950 1230)")
    ap.add_argument("--fov", type=float, nargs=2, default=None, metavar=("LO", "HI"),
                    help="detector field of view range, mm (default 250-400; cube_sides.yaml: 156 484)")
    ap.add_argument("--no-augment", action="store_true", help="train without the augmentation pipeline")
    ap.add_argument("--crop", type=int, default=0, help="train on CROP x CROP windows around the cube at the scale "
                                                         "of --img (model.data.prepare); 0: whole frames")
    ap.add_argument("--bn-recal", type=int, default=None, help="images of the precise-BN pass before each "
                                                                "validation (HYP bn_recal_images)")
    ap.add_argument("--plan", default=None, help="acquire this plan's distribution in the simulator instead of the "
                                                 "cube oracle (--frames samples; --sid/--fov override its ranges)")
    ap.add_argument("--test-plan", default=None, help="with --plan: a plan whose frames become the test split")
    ap.add_argument("--test-frames", type=int, default=200, help="samples of --test-plan")
    ap.add_argument("--test-sid", type=float, nargs=2, default=None, metavar=("LO", "HI"),
                    help="SID range of --test-plan, mm (out-of-geometry protocol)")
    ap.add_argument("--test-fov", type=float, nargs=2, default=None, metavar=("LO", "HI"),
                    help="FOV range of --test-plan, mm")
    ap.add_argument("--backgrounds", type=int, default=40, help="phantom backgrounds rendered for background "
                    "replacement; 0: none (keeps a phantom test split unseen)")
    ap.add_argument("--clutter", type=float, default=0.0, help="probability of synthetic anatomy over a training "
                    "X-ray (hyp aug.clutter, model.data.clutter): clutter that is not the phantom test's")
    ap.add_argument("--epochs", type=int, default=None, help="epochs of the budget run instead of the probe's "
                    "count, e.g. the count an idle machine's probe gave when this one is shared")
    ap.add_argument("--zoom", type=int, default=256, help="window size of the second stage (--second); 0: the "
                    "whole-frame stage alone")
    ap.add_argument("--points-width", type=int, default=16, help="channels of the point network's first level "
                    "(train-pose --points-width)")
    ap.add_argument("--val-views", type=int, default=1, help="views of a screw's pose in the point stage's "
                    "validation, which chooses best.pt (train-pose --val-views)")
    ap.add_argument("--second", choices=("auto", "zoom", "points"), default="auto",
                    help="the stage after the whole frame, on --zoom windows: the point network (model.points) "
                    "or the zoom-in (model.zoom); auto: points for a class with fiducials or a screw's axis, else "
                    "the zoom-in")
    ap.add_argument("--first", type=Path, default=None,
                    help="a whole-frame best.pt trained on this --out's dataset (a run of --zoom 0): train only the "
                         "second stage, in the budget's share after --first-share")
    ap.add_argument("--first-share", type=float, default=0.35, help="share of the budget for the whole-frame stage")
    ap.add_argument("--zoom-epochs", type=int, default=None, help="epochs of the second stage instead of the "
                    "probe's count")
    ap.add_argument("--seed", type=int, default=0, help="seeds both stages' weights, data order and augmentation "
                    "(train-pose --seed); the datasets keep their own seeds, so runs of two seeds share their frames")
    a = ap.parse_args(argv)
    torch.set_num_threads(2)
    torch.set_flush_denormal(True)
    out: dict = {"threads": torch.get_num_threads(), "torch": torch.__version__}
    with tempfile.TemporaryDirectory() as d:
        work = a.out or Path(d)
        work.mkdir(parents=True, exist_ok=True)
        t = time.perf_counter()
        frames = a.frames if a.budget_min > 0 else 24
        ranges = {k: tuple(v) for k, v in (("sid_mm", a.sid), ("fov_mm", a.fov)) if v is not None}
        geo = SimGeometry(max_rotation_deg=a.max_rotation, **ranges)
        reuse = a.first is not None and (work / "plan-sim" / "dataset.yaml").is_file()
        if reuse:
            # --first was trained on this folder's dataset: the same frames, not a new draw.
            data = work / "plan-sim"
        elif a.plan:
            train_s = acquire_sim(plan_variant(a.plan, work / "plan-train.yaml", frames, a.sid, a.fov),
                                  work / "session-train")
            test_s = None
            if a.test_plan:
                same = resolve(a.test_plan, "plans", "--test-plan") == resolve(a.plan, "plans", "--plan")
                test_plan = plan_variant(a.test_plan, work / "plan-test.yaml", a.test_frames, a.test_sid,
                                         a.test_fov, seed=(read_yaml(resolve(a.plan, "plans", "--plan"))["seed"]
                                                           + 1000) if same else None)
                test_s = acquire_sim(test_plan, work / "session-test")
            data = dataset_from_session(train_s, work / "plan-sim", test_session=test_s)
        else:
            data = make_sim_dataset(work / "cube-sim", [ROOT / "fixtures/objects/cube.yaml"], frames, geo, seed=0)
        out["render_s_per_frame"] = round((time.perf_counter() - t) / frames, 3)
        for variant, img, batch in (() if reuse else (("s", 640, 8), ("n", 640, 8))):
            out[f"train_imgs_per_s_{variant}_{img}"] = round(images_per_s(data / "dataset.yaml", variant, img,
                                                                          batch), 2)
        key = f"train_imgs_per_s_n_{a.img}" + (f"_crop{a.crop}" if a.crop else "")
        out[key] = round(images_per_s(data / "dataset.yaml", "n", a.img, a.batch, crop=a.crop), 2)
        if a.budget_min > 0:
            out.update(budget_run(a, data, work, out[key], geo))
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
