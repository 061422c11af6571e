"""``train-pose``, ``eval-pose`` and ``predict-pose`` (DESIGN §10): argument parsing and progress only."""

from __future__ import annotations

import csv
import json
import time
from pathlib import Path
from typing import Optional

import numpy as np
import typer

from xray6d.cli_errors import error_line, exits_2_on_bad_input, make_app, progress, progress_done, run_app
from xray6d.model.config import CONF_THRES, VIEWS, check_views


train_app = make_app("Train the YOLOv5-6D pose model on a labeled dataset (DESIGN §8).")
eval_app = make_app("Evaluate a trained model: ADD(-S), 2D projection, translation and angle error.")
predict_app = make_app("Predict 6-DoF poses in DICOM X-ray frames or images with a K file; export ONNX.")


def _bar(done: int, total: int, width: int = 24) -> str:
    k = int(width * done / max(total, 1))
    return "[" + "#" * k + "." * (width - k) + "]"


def _h(key: str, extra: str = "") -> str:
    """An option's help from the config schema (model/config.py): its meaning and its default, in one place."""
    from xray6d.model.config import TrainConfig

    f = TrainConfig.model_fields[key]
    default = f.get_default(call_default_factory=True)
    return f"{f.description}{extra} (default: {default})."


@train_app.command()
@exits_2_on_bad_input
def train_pose(
    data: Optional[Path] = typer.Option(None, "--data", help="The dataset from `label project`: its folder or its "
                                                             "dataset.yaml (or a LINEMOD .data file); required "
                                                             "unless --config gives it."),
    config: Optional[Path] = typer.Option(None, "--config", help="YAML with any subset of the options and "
                                                                 "hyper-parameters (--write-config writes them "
                                                                 "all); options given here win over it."),
    write_config: Optional[Path] = typer.Option(None, "--write-config", help="Write every option with its "
                                                                             "default and meaning to this YAML "
                                                                             "file, to copy and edit, and exit."),
    cfg: Optional[str] = typer.Option(None, "--cfg", help=_h("cfg", " (n, s, m, l, x)")),
    img: Optional[int] = typer.Option(None, "--img", help=_h("img", "; training letterboxes are square")),
    epochs: Optional[int] = typer.Option(None, "--epochs", help=_h("epochs")),
    budget_min: Optional[float] = typer.Option(None, "--budget-min", help=_h(
        "budget_min", "; give --epochs too, as many as could fit: the run ends at whichever comes first")),
    batch: Optional[int] = typer.Option(None, "--batch", help=_h("batch")),
    device: Optional[str] = typer.Option(None, "--device", help=_h("device", " (AMP is used on cuda)")),
    name: Optional[str] = typer.Option(None, "--name", help=_h("name")),
    project: Optional[Path] = typer.Option(None, "--project", help=_h("project")),
    workers: Optional[int] = typer.Option(None, "--workers", help=_h("workers")),
    backgrounds: Optional[Path] = typer.Option(None, "--backgrounds", help=_h("backgrounds", " through masks")),
    augment: Optional[bool] = typer.Option(None, "--augment/--no-augment", help=_h("augment")),
    cache: Optional[bool] = typer.Option(None, "--cache/--no-cache", help=_h("cache")),
    precision: Optional[str] = typer.Option(None, "--precision", help=_h("precision", "; fp32 or bf16 force one; "
                                                                                      "CUDA uses fp16 AMP")),
    crop: Optional[int] = typer.Option(None, "--crop", help=_h("crop", " (e.g. --img 960 --crop 384: native "
                                                                       "resolution at the cost of 384x384)")),
    seed: Optional[int] = typer.Option(None, "--seed", help=_h("seed")),
    hyp: Optional[Path] = typer.Option(None, "--hyp", help="YAML of hyper-parameter overrides (the hyp: section "
                                                           "of --write-config's file: lr0, lrf, kp, obj, cls, "
                                                           "alpha, beta, ...; aug: {degrees, scale, ...}); wins "
                                                           "over --config."),
    zoom: Optional[int] = typer.Option(None, "--zoom", help=_h("zoom", " (e.g. 256)")),
    points: Optional[int] = typer.Option(None, "--points", help=_h("points", " (e.g. 256)")),
    points_width: Optional[int] = typer.Option(None, "--points-width", help=_h("points_width")),
    val_views: Optional[int] = typer.Option(None, "--val-views", help=_h("val_views")),
    first: Optional[Path] = typer.Option(None, "--first", help="With --zoom or --points: best.pt of the run it "
                                                               "follows; this run's best.pt then holds every "
                                                               "stage."),
    resume: Optional[Path] = typer.Option(None, "--resume", help="Continue a run from its last.pt (or run folder)."),
):
    """Train YOLOv5-6D. Writes results.csv, results.png, opts.yaml, best.pt (by ADD(-S) 0.1d on val) and last.pt.

    Two stages, as predict-pose runs them. The whole-frame stage (the default) learns what the letterboxed frame
    shows: the poses its view cannot tell apart (symmetries, a body whose fiducials are too small to read, the
    mirror in depth), and is chosen by ADD 0.1d modulo them. The zoom-in stage (--zoom 256 --first RUN/best.pt)
    learns the true pose on windows around the object at about native scale; its best.pt runs both stages. The
    point stage (--points 256 --first RUN/best.pt), for a class with fiducials, finds them in such windows to a
    fraction of a pixel, and the pose is solved on them: the network's pose, to the cube's balls' precision.

    Every option and hyper-parameter has a default (--write-config FILE writes them all, with what they mean);
    --config FILE takes any subset back, and options given here win over it.
    Several processes or GPUs: torchrun --nproc_per_node N $(which train-pose) --device cuda ...

    Examples:

        train-pose --data data/cube --cfg n --img 384 --epochs 50

        train-pose --data data/cube --cfg n --zoom 256 --first runs/train-pose/exp/best.pt --epochs 50

        train-pose --data data/cube --points 256 --first runs/train-pose/exp/best.pt --epochs 20

        train-pose --resume runs/train-pose/exp
    """
    from xray6d.model.config import build_config, defaults_yaml

    if write_config is not None:
        from xray6d.atomic import write_bytes_atomic

        write_bytes_atomic(write_config, defaults_yaml().encode())
        typer.echo(f"{write_config}: every train-pose option with its default; edit it and pass --config")
        return
    opts = build_config(config, hyp, data=None if data is None else str(data), cfg=cfg, img=img, epochs=epochs,
                        budget_min=budget_min, batch=batch, device=device, name=name,
                        project=None if project is None else str(project),
                        workers=workers, seed=seed, augment=augment,
                        backgrounds=None if backgrounds is None else str(backgrounds), cache=cache,
                        crop=crop, precision=precision, zoom=zoom, points=points, points_width=points_width,
                        val_views=val_views,
                        first=None if first is None else str(first))
    t0 = time.monotonic()

    from xray6d.model.precision import cpu_isa
    from xray6d.model.train import train  # torch: after the options are known to be good

    said = []

    def on_batch(i):
        if not said:  # the arithmetic the run resolved, said once it has started (bad options fail before)
            said.append(True)
            mode = i["arithmetic"]
            typer.echo(f"arithmetic: {mode} ({'CUDA' if mode == 'amp' else 'CPU ' + cpu_isa()})", err=True)
        if i.get("phase") == "val":
            progress(f"epoch {i['epoch'] + 1}/{i['epochs']} validation {_bar(i['batch'], i['batches'])} "
                     f"{i['batch']}/{i['batches']} frames  {time.monotonic() - t0:.0f}s")
            return
        losses = (f"focal {i['loss_focal']:.4f}  offset {i['loss_offset']:.4f}" if "loss_focal" in i else
                  f"kp {i['loss_kp']:.4f}  obj {i['loss_obj']:.4f}  cls {i['loss_cls']:.4f}")
        progress(f"epoch {i['epoch'] + 1}/{i['epochs']} {_bar(i['batch'], i['batches'])} {losses}  "
                 f"lr {i['lr']:.2e}  {time.monotonic() - t0:.0f}s")

    def on_epoch(r):
        val = "" if not np.isfinite(r["fitness"]) else (
            f"  val ADD(-S) 0.1d {r['add_0.1d']:.1f}%  0.05d {r['add_0.05d']:.1f}%  1mm {r['add_1mm']:.1f}%  "
            f"t {r['trans_mm_mean']:.2f} mm  R {r['rot_deg_mean']:.2f} deg  modulo the view: "
            f"0.1d {r['add_0.1d_view']:.1f}%  R {r['rot_view_deg_median']:.2f} deg (median)")
        if "points_found_1px" in r and np.isfinite(r["points_px_median"]):
            val += (f"  points: {r['points_found_1px']:.1f}% found within 1 px, {r['points_px_median']:.3f} px "
                    f"(median), {r['points_stray']:.2f} stray a window")
        progress_done()
        typer.echo(f"  {r['imgs_per_s']:.1f} img/s{val}", err=True)

    res = train(opts, on_batch, on_epoch, resume=resume)
    if res.stopped:
        typer.echo(res.stopped, err=True)
    typer.echo(f"{res.run_dir}: best.pt, last.pt, results.csv, results.png")


def _print_table(summary: dict, refine: str = "", conf: float | None = None) -> None:
    above = "" if conf is None else f" (score above --conf {conf:g})"
    for name, s in summary.items():
        m = s["metric"]
        typer.echo(f"{name} ({m}, d = {s['diameter_mm']:g} mm): {s['frames']} frames, {s['detected']} detected{above}"
                   + (f"; refined by {refine}" if "network" in s else "; the network alone"))
        if "network" in s:
            n = s["network"]
            typer.echo(f"  {'':<14} {'network':>8} {'refined':>8}")
            for key, label in (("add_0.1d", "0.1d"), ("add_0.05d", "0.05d"), ("add_0.02d", "0.02d"),
                               ("add_1mm", "1.0 mm")):
                typer.echo(f"  {m} {label:<9} {n[key]:7.2f}% {s[key]:7.2f}%")
            typer.echo(f"  angle err. med {n['rot_view_deg_median']:7.2f}° {s['rot_view_deg_median']:7.2f}°")
            typer.echo(f"  depth err. med {n['depth_pct_median']:+7.2f}% {s['depth_pct_median']:+7.2f}%  (signed; "
                       f"|err| {n['depth_abs_pct_median']:.2f}% and {s['depth_abs_pct_median']:.2f}%)")
            continue
        for key, label in (("add_0.1d", "0.1d"), ("add_0.05d", "0.05d"), ("add_1mm", "1.0 mm"),
                           ("add_0.02d", "0.02d")):
            typer.echo(f"  {m} {label:<7} {s[key]:6.2f} %")
        typer.echo(f"  2D proj 5 px {s['proj_5px']:6.2f} %")
        typer.echo(f"  3D transl. err. {s['trans_mm_mean']:.2f} ± {s['trans_mm_std']:.2f} mm")
        typer.echo(f"  3D angle err.   {s['rot_deg_mean']:.2f} ± {s['rot_deg_std']:.2f} deg")
        typer.echo(f"  depth err.      {s['depth_pct_median']:+.2f} % median, signed (|err| "
                   f"{s['depth_abs_pct_median']:.2f} %): near the |err|, a bias the frames share")
        typer.echo(f"  2D keypoint err. {s['kp_px_mean']:.2f} ± {s['kp_px_std']:.2f} px "
                   f"(centroid {s['centre_px_mean']:.2f} px)")
        typer.echo(f"  modulo what the view cannot tell apart: {m} 0.1d {s['add_0.1d_view']:.2f} %, "
                   f"angle err. {s['rot_view_deg_median']:.2f} deg (median)")
        if "ar_mssd" in s:
            typer.echo(f"  BOP AR_MSSD {s['ar_mssd']:6.2f} %  AR_MSPD {s['ar_mspd']:6.2f} %  (symmetry-aware, "
                       f"BOP thresholds)")


FIDUCIALS_HELP = ("Refinement of a class with fiducials (the cube's steel balls), read in the source image: refine "
                  "(the pose among those its body cannot tell apart, re-solved on the balls' centres; with only "
                  "three balls in view, as at the image's edge, the pose they allow whose body shadow fits the "
                  "image best), choose (that pose, as the network's keypoints place it) or off (the network's pose). "
                  "Default: refine with --refine, else off.")


REGISTER_HELP = ("on: refine the pose of a class without fiducials (the screw) by registering its mesh to the X-ray "
                 "at full resolution, where its depth shows (seconds a frame on 2 cores); the pose is kept only "
                 "where the fit explains the pixels better. off: the network's pose. Default: on with --refine, "
                 "else off.")

CONF_HELP = ("Report an object only where its score (confidence; times the class probability with several "
             "classes) is above this, 0 to 1. eval-pose and predict-pose share the default, so that the same "
             "weights on the same frame give the same detections in both; an object below it is a miss in "
             "eval-pose's table and absent from predict-pose's files.")

ENGINE_HELP = ("The network's engine: auto (bf16 on CPUs with AMX or AVX512-BF16, else fast), torch (eager fp32), "
               "fast (fused Conv+BN, channels-last, fp32), bf16, or onnxruntime with --onnx. eval-pose and "
               "predict-pose share the default.")

DEVICE_HELP = "cpu, cuda or cuda:N: where the network runs (decoding and PnP stay on the CPU)."

VIEWS_HELP = ("A screw's pose (a class of revolution) is solved in this many windows of the point stage, turned "
              "over a full turn at two scales, and brought to one: 1 for one window (faster, less precise), else an "
              f"even count. Default {VIEWS}.")


REFINE_HELP = ("Refine the network's pose by the classical steps: read a cube's fiducials (--fiducials refine) and "
               "register a mesh (--register on). Off by default: the pose is the network's, both stages.")


def _refinement(refine: bool, fiducials: Optional[str], register: Optional[str]) -> tuple[str, str]:
    """(fiducials mode, register mode): the ones given, else --refine's."""
    fiducials = fiducials or ("refine" if refine else "off")
    register = register or ("on" if refine else "off")
    _check_fiducials(fiducials)
    _check_register(register)
    return fiducials, register


def _check_register(mode: str) -> None:
    from xray6d.errors import ConfigError
    from xray6d.model.config import REGISTER_MODES

    if mode not in REGISTER_MODES:
        raise ConfigError(None, "--register", f"is {mode[:40]!r}; allowed: {', '.join(REGISTER_MODES)}")


def _check_fiducials(mode: str) -> None:
    from xray6d.errors import ConfigError
    from xray6d.model.config import FIDUCIAL_MODES

    if mode not in FIDUCIAL_MODES:
        raise ConfigError(None, "--fiducials", f"is {mode[:40]!r}; allowed: {', '.join(FIDUCIAL_MODES)}")


@eval_app.command()
@exits_2_on_bad_input
def eval_pose(
    weights: Path = typer.Option(..., "--weights", help="best.pt or last.pt of a train-pose run."),
    data: Path = typer.Option(..., "--data", help="The labeled dataset: its folder or its dataset.yaml."),
    split: str = typer.Option("val", "--split", help="val or test (or train)."),
    device: str = typer.Option("cpu", "--device", help=DEVICE_HELP),
    out: Optional[Path] = typer.Option(None, "--out", help="Folder for metrics.json, frames.csv and plots "
                                                           "(default runs/eval-pose/<split>, numbered if taken)."),
    refine: bool = typer.Option(False, "--refine/--no-refine", help=REFINE_HELP),
    fiducials: Optional[str] = typer.Option(None, "--fiducials", help=FIDUCIALS_HELP),
    register: Optional[str] = typer.Option(None, "--register", help=REGISTER_HELP),
    views: int = typer.Option(VIEWS, "--views", help=VIEWS_HELP),
    conf: float = typer.Option(CONF_THRES, "--conf", min=0.0, max=1.0, help=CONF_HELP),
    engine: str = typer.Option("auto", "--engine", help=ENGINE_HELP + " An int8 export (--onnx) measures what "
                                                                      "int8 costs."),
    onnx: Optional[Path] = typer.Option(None, "--onnx", help="ONNX model for --engine onnxruntime "
                                                             "(predict-pose --export onnx or onnx-int8)."),
):
    """The paper's X-ray results table for one split, a per-frame CSV and error plots: the network alone (both
    stages, where the checkpoint has the zoom-in or the point stage), and with --refine the refined figures beside
    it.

    Each frame is read and predicted as predict-pose does (its DICOM where the dataset has one, the same engine
    and --conf): the frames it counts as detected are those predict-pose writes a detection for.

    Examples:

        eval-pose --weights runs/train-pose/exp-zoom/best.pt --data data/cube --split val

        eval-pose --weights runs/train-pose/exp-zoom/best.pt --data data/cube --split test --refine
    """
    from xray6d.errors import ConfigError
    from xray6d.model.config import ENGINES

    # Options first, before torch is imported (seconds): a typo is answered at once.
    if split not in ("train", "val", "test"):
        raise ConfigError(None, "--split", f"is {split[:40]!r}; allowed: train, val, test")
    fiducials, register = _refinement(refine, fiducials, register)
    check_views(views)
    if engine not in ENGINES:
        raise ConfigError(None, "--engine", f"is {engine[:40]!r}; allowed: {', '.join(ENGINES)}")
    if engine == "onnxruntime" and onnx is None:
        raise ConfigError(None, "--onnx", "engine onnxruntime needs an ONNX model: --onnx FILE "
                                          "(predict-pose --export onnx or onnx-int8)")
    if not np.isfinite(conf):
        raise ConfigError(None, "--conf", "is not a number; allowed: 0 to 1")
    from xray6d.dataset.reader import read_dataset
    from xray6d.model.evaluate import evaluate
    from xray6d.model.checkpoint import load_checkpoint
    from xray6d.model.infer import PoseEstimator, parse_device
    from xray6d.model.train import next_run_dir

    device = parse_device(device)
    ckpt = load_checkpoint(weights)
    ds = read_dataset(data)
    frames = ds.split(split)
    names = [o.name for o in ds.objects]
    if names != [o["name"] for o in ckpt["objects"]]:
        raise ConfigError(data, "names", f"are {names} but the model was trained on "
                          f"{[o['name'] for o in ckpt['objects']]}")
    # Through PoseEstimator, as predict-pose runs it: one engine, one reading of each frame, one threshold.
    model, zoom = PoseEstimator(ckpt, engine, device, onnx, views=views), True

    def show(i, n):
        progress(f"{_bar(i, n)} {i}/{n}")

    rows, summary = evaluate(model, ds, frames, int(ckpt["img"]), 1, device, show, fiducials=fiducials,
                             registration=register, zoom=zoom, conf_thres=conf)
    progress_done()
    out = out or next_run_dir(Path("runs/eval-pose"), split, False)
    out.mkdir(parents=True, exist_ok=True)
    meta = {"weights": str(weights), "data": str(data), "split": split, "fiducials": fiducials,
            "register": register, "views": views, "engine": model.engine, "conf": conf,
            "onnx": None if onnx is None else str(onnx), "summary": summary}
    (out / "metrics.json").write_text(json.dumps(meta, indent=1, default=float) + "\n")
    with open(out / "frames.csv", "w", newline="") as fh:
        w = csv.writer(fh)
        cols = ("add_mm", "proj_px", "trans_mm", "rot_deg", "kp_px", "centre_px", "mssd_mm", "mspd_px640",
                "depth_pct")
        w.writerow(["frame", "class", "confidence", "detected", *cols])
        for r in rows:
            w.writerow([r["frame"], r["class"], f"{r['confidence']:.6f}", int(r["detected"])]
                       + [f"{r[k]:.4f}" for k in cols])
    _plot_errors(rows, summary, out / "errors.png")
    from xray6d.model.report import write_eval_html

    write_eval_html(out, ds, frames, rows, meta)
    _print_table(summary, ", ".join(x for x, on in ((f"fiducials {fiducials}", fiducials != "off"),
                                                    ("registration", register == "on")) if on), conf)
    typer.echo(f"{out}: metrics.json, frames.csv, errors.png, report.html")


def _plot_errors(rows: list[dict], summary: dict, path: Path) -> None:
    # A Figure of its own (no pyplot): it renders with Agg without switching anyone's backend.
    from matplotlib.figure import Figure

    fig = Figure(figsize=(16, 3.5))
    axes = fig.subplots(1, 4)
    for ax, (key, unit) in zip(axes, (("add_mm", "mm"), ("proj_px", "px"), ("trans_mm", "mm"), ("rot_deg", "deg"))):
        v = np.array([r[key] for r in rows if r["detected"]])
        ax.hist(v, bins=40)
        ax.set_title(f"{key} [{unit}]")
    fig.tight_layout()
    fig.savefig(path, dpi=80)


def _spacing(value: Optional[str]) -> Optional[tuple[float, float]]:
    from xray6d.errors import ConfigError

    if value is None:
        return None
    parts = value.replace("\\", ",").split(",")
    try:
        ps = tuple(float(p) for p in parts)
    except ValueError:
        raise ConfigError(None, "--pixel-spacing", f"is {value[:40]!r}; give ROW,COL in mm (one value for both)"
                          ) from None
    if len(ps) == 1:
        ps = ps * 2
    if len(ps) != 2:
        raise ConfigError(None, "--pixel-spacing", f"has {len(ps)} values; give ROW,COL in mm")
    return ps


@predict_app.command()
@exits_2_on_bad_input
def predict_pose(
    source: Optional[Path] = typer.Argument(None, help="DICOM file or folder (K from the header; every frame of a "
                                                       "multi-frame file), or images with --k / a <image>.json "
                                                       "holding K."),
    weights: Path = typer.Option(..., "--weights", help="best.pt of a train-pose run."),
    out: Path = typer.Option(Path("runs/predict-pose"), "--out", help="Folder for <frame>.json and overlays "
                                                                       "(subfolders of SOURCE mirrored)."),
    k_file: Optional[Path] = typer.Option(None, "--k", help="YAML/JSON with K (3x3) for every image in SOURCE."),
    conf: float = typer.Option(CONF_THRES, "--conf", min=0.0, max=1.0, help=CONF_HELP),
    engine: str = typer.Option("auto", "--engine", help=ENGINE_HELP + " The one that ran is in each JSON."),
    export: Optional[str] = typer.Option(None, "--export", help="onnx: write OUT/model.onnx; onnx-int8: write "
                                                               "OUT/model_int8.onnx, quantised and calibrated on "
                                                               "SOURCE's frames (one frame size; up to 32 of "
                                                               "them). Then predicts if SOURCE is given."),
    onnx: Optional[Path] = typer.Option(None, "--onnx", help="ONNX model for --engine onnxruntime."),
    device: str = typer.Option("cpu", "--device", help=DEVICE_HELP),
    sid: Optional[float] = typer.Option(None, "--sid", help="Source-to-detector distance in mm, for DICOM files "
                                                            "whose DistanceSourceToDetector (0018,1110) is missing."),
    pixel_spacing: Optional[str] = typer.Option(None, "--pixel-spacing", metavar="ROW,COL",
                                                help="Detector pixel spacing in mm, for DICOM files whose "
                                                     "ImagerPixelSpacing (0018,1164) is missing (a CR that has "
                                                     "only PixelSpacing)."),
    refine: bool = typer.Option(False, "--refine/--no-refine", help=REFINE_HELP),
    fiducials: Optional[str] = typer.Option(None, "--fiducials", help=FIDUCIALS_HELP),
    register: Optional[str] = typer.Option(None, "--register", help=REGISTER_HELP),
    views: int = typer.Option(VIEWS, "--views", help=VIEWS_HELP),
):
    """Poses for DICOM frames or images: OUT/<frame>.json (T_src_from_obj in mm, confidence, keypoints) and
    OUT/<frame>.png overlays; a multi-frame file gives <file>_0001, <file>_0002, ...

    The pose is the network's: the whole-frame stage, then the zoom-in stage (train-pose --zoom) and the point
    stage (train-pose --points: the fiducials found by a network, the pose solved on them) where the checkpoint has
    them. --refine adds the classical refinements (fiducials read in the image, registration).

    In a folder, a file that cannot be read is listed and skipped, and the command exits 1 at the end.

    Examples:

        predict-pose data/cube/dicom --weights runs/train-pose/exp-zoom/best.pt --out predictions

        predict-pose frame.png --k K.yaml --weights best.pt --refine

        predict-pose --export onnx --weights best.pt --out export
    """
    from xray6d.errors import ConfigError
    from xray6d.model.config import ENGINES

    # Options first, before torch is imported (seconds): a typo is answered at once.
    if export not in (None, "onnx", "onnx-int8"):
        raise ConfigError(None, "--export", f"is {export[:40]!r}; allowed: onnx, onnx-int8")
    if engine not in ENGINES:
        raise ConfigError(None, "--engine", f"is {engine[:40]!r}; allowed: {', '.join(ENGINES)}")
    fiducials, register = _refinement(refine, fiducials, register)
    check_views(views)
    spacing = _spacing(pixel_spacing)
    if not np.isfinite(conf):
        raise ConfigError(None, "--conf", "is not a number; allowed: 0 to 1")
    if sid is not None and not np.isfinite(sid):
        raise ConfigError(None, "--sid", "is not a number; give the source-to-detector distance in mm")
    from xray6d.model.checkpoint import load_checkpoint
    from xray6d.model.infer import PoseEstimator, export_onnx
    from xray6d.model.predict import calibration_images, frames_of, predict_files, sources

    ckpt = load_checkpoint(weights)
    files = sources(source) if source is not None else []
    channels = int(ckpt["net"]["channels"])

    def read(f: Path):
        return frames_of(f, channels, sid_mm=sid, pixel_spacing_mm=spacing, k_file=k_file)

    if export == "onnx":
        onnx = export_onnx(ckpt, out / "model.onnx")
        typer.echo(f"{onnx}: ONNX (opset 17), input 'images' (1, {channels}, H, W)")
    elif export == "onnx-int8":
        from xray6d.model.quantize import MAX_CALIBRATION_FRAMES, export_onnx_int8

        if not files:
            raise ConfigError(None, "SOURCE", "--export onnx-int8 calibrates on frames: give DICOM files or images")
        calib = calibration_images(files, read, MAX_CALIBRATION_FRAMES)
        onnx = export_onnx_int8(ckpt, out / "model_int8.onnx", calib)
        if engine == "auto":
            engine = "onnxruntime"
        typer.echo(f"{onnx}: ONNX int8 (QDQ, head in fp32), calibrated on {len(calib)} frame(s)", err=True)
    if source is None:
        if export is None:
            raise ConfigError(None, "SOURCE", "missing: give DICOM files or images to predict on, or --export onnx")
        return
    if engine == "onnxruntime" and onnx is None:
        raise ConfigError(None, "--onnx", "engine onnxruntime needs an ONNX model: --onnx FILE or --export onnx")
    est = PoseEstimator(ckpt, engine, device, onnx, fiducials=fiducials, registration=register, views=views)
    root = source if source.is_dir() else source.parent
    res = predict_files(est, files, root, out, read, conf, skip_unreadable=source.is_dir(),
                        on_skip=lambda msg: error_line(msg, "skipped"),
                        progress=lambda n, total: progress(f"{_bar(n, total)} {n}/{total}"))
    progress_done()
    typer.echo(f"{out}: {res.written} pose file(s) and overlay(s) from {res.files} file(s)"
               + (f"; {len(res.skipped)} file(s) skipped" if res.skipped else ""))
    typer.echo(f"{res.detected} of {res.written} frames with a detection (score above --conf {conf:g})")
    if res.skipped:
        raise typer.Exit(1)


def _run(app):
    def main() -> None:
        run_app(app)
    return main


train_main = _run(train_app)
eval_main = _run(eval_app)
predict_main = _run(predict_app)

if __name__ == "__main__":  # pragma: no cover
    train_main()
