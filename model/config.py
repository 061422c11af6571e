"""The training configuration: one typed, validated schema for every option of ``train-pose``, its
hyper-parameters and the augmentation ranges, with their defaults in one place.

``train-pose --write-config FILE`` writes :func:`defaults_yaml` (every key, its default and what it means) for the
user to copy and edit; ``train-pose --config FILE`` reads any subset of it back through :func:`load_config`.
Precedence: the defaults here < the file < ``--hyp`` < options given on the command line.
"""

from __future__ import annotations

from pathlib import Path
from typing import Literal, Optional

import yaml
from pydantic import Field, ValidationError, field_validator

from xray6d.config import Strict, read_yaml, validation_error_to_config_error
from xray6d.errors import ConfigError

#: The one detection threshold of ``predict-pose``, ``eval-pose`` and training's validation: an object is reported
#: where its score (confidence, times the class probability with several classes) is above it. With the loss's
#: alpha = 2 and beta = 0.2, a confidence of 0.1 stands for keypoints about 15 % of the input's diagonal off
#: (:func:`xray6d.model.zoom.predicted_error_px`): a loose bar, which a trained model clears on every frame that
#: shows the object and a model of a few epochs may not.
CONF_THRES = 0.1

# The choices of eval-pose and predict-pose, here (no torch) so that the commands check them before importing it.
ENGINES = ("auto", "torch", "fast", "bf16", "onnxruntime")  # model.infer.PoseEstimator runs them
FIDUCIAL_MODES = ("refine", "choose", "off")  # model.infer.detections
REGISTER_MODES = ("on", "off")
#: the windows a screw's pose is solved in (model.points.PointStage.axis): 1, or an even count (turns x 2 scales)
VIEWS = 12


def views_allowed(views: int) -> bool:
    """Whether a count of views is one :meth:`xray6d.model.points.PointStage.view_windows` takes: 1, or an even
    count (turns x 2 scales)."""
    return views == 1 or (views >= 2 and views % 2 == 0)


def check_views(views: int) -> None:
    """``--views`` as :meth:`xray6d.model.points.PointStage.view_windows` takes it, else a ConfigError."""
    if not views_allowed(views):
        raise ConfigError(None, "--views", f"is {views}; allowed: 1 or an even count (default {VIEWS})")


VARIANTS = ("n", "s", "m", "l", "x")  # model.network.VARIANTS holds their depth and width multipliers
PRECISIONS = ("auto", "fp32", "bf16")  # model.precision.resolve maps them to the arithmetic that runs


class Augment(Strict):
    """The paper's augmentation. Probabilities in [0, 1]; intensity ranges as fractions of the full scale."""

    background: float = Field(0.5, ge=0, le=1, description="probability of background replacement through the mask")
    gain: float = Field(0.3, ge=0, le=1, description="intensity gain drawn from 1 +- gain")
    bias: float = Field(0.1, ge=0, le=1, description="intensity offset drawn from +- bias")
    gamma: float = Field(0.3, ge=0, le=1, description="gamma drawn from 1 +- gamma")
    noise: float = Field(0.03, ge=0, le=1, description="largest sigma of added Gaussian noise")
    degrees: float = Field(180.0, ge=0, le=180, description="in-plane rotation drawn from +- degrees")
    translate: float = Field(0.3, ge=0, le=1, description="shift drawn from +- translate x image size")
    scale: float = Field(0.3, ge=0, lt=1, description="zoom drawn from 1 +- scale")
    shear: float = Field(2.0, ge=0, le=45, description="shear drawn from +- shear, degrees")
    occlusion: float = Field(0.5, ge=0, le=1, description="probability of an occluder (RGB) or an "
                                                          "intensity-reduced region (X-ray)")
    # Off by default, as in the paper (whose clutter came from background replacement): a user whose instruments
    # will be seen inside patients or phantoms turns it on (docs/training.md).
    clutter: float = Field(0.0, ge=0, le=1, description="probability of synthetic anatomy laid over an X-ray "
                                                         "(model.data.clutter); no effect on RGB")


class Hyper(Strict):
    """Optimiser, schedule, loss and BatchNorm settings (YOLOv5's names where it has one)."""

    lr0: float = Field(1e-3, gt=0, le=1, description="initial learning rate (Adam)")
    lrf: float = Field(0.01, gt=0, le=1, description="final learning rate as a fraction of lr0 (cosine)")
    momentum: float = Field(0.937, ge=0, lt=1, description="Adam beta1")
    weight_decay: float = Field(5e-4, ge=0, le=1, description="on convolution weights only")
    warmup_epochs: float = Field(3.0, ge=0, description="linear warm-up, epochs")
    warmup_bias_lr: float = Field(0.1, ge=0, le=1, description="biases start at this fraction of lr0 and fall")
    kp: float = Field(1.0, ge=0, description="weight of the keypoint loss")
    obj: float = Field(1.0, ge=0, description="weight of the confidence loss")
    cls: float = Field(0.5, ge=0, description="weight of the class loss")
    alpha: float = Field(2.0, gt=0, description="sharpness of the paper's confidence target")
    beta: float = Field(0.2, gt=0, description="d_T of the confidence target, as a fraction of the grid diagonal")
    anchor_t: float = Field(4.0, gt=1, description="largest size ratio between a target and its anchor")
    ema_decay: float = Field(0.9999, gt=0, lt=1, description="EMA of the weights")
    ema_tau: float = Field(2000.0, gt=0, description="EMA warm-up, updates")
    # Frozen (eval-mode) BatchNorm over the last epochs fits the weights to the statistics inference uses; tiny
    # batches (an overfit check, fine-tuning on a few frames) need it.
    bn_freeze: float = Field(0.0, ge=0, le=1, description="fraction of the last epochs with BatchNorm frozen")
    # Running averages lag weights that Adam moves quickly and average augmented images, which inference never
    # sees; on the simulated cube that gap moved the best prediction by 230 px.
    bn_recal_images: int = Field(256, ge=0, description="un-augmented training images that recompute BatchNorm "
                                                        "statistics before each validation (precise BN)")
    # The zoom-in stage's windows in training are placed as a first stage errs: a 12-minute whole-frame cube model
    # (img 256) put the window's centre 0.056 of its side off and its extent exp(0.186) off, 90th percentiles over
    # 180 validation frames (bench/RESULTS.md, the zoom-in); a better first stage errs less.
    zoom_shift: float = Field(0.06, ge=0, le=0.5, description="zoom-in windows: centre jitter, up to this "
                                                              "fraction of the side")
    zoom_scale: float = Field(0.19, ge=0, le=1, description="zoom-in windows: side jitter, a factor up to "
                                                            "exp(+-zoom_scale)")
    # Trained on the true pose alone (zoom_true 1), a zoom-in stage starts at the average of the cube's 24
    # corner assignments and stays there (the balls that break the tie are a late feature): its keypoints sat
    # 109 px off after 6 epochs. With the whole frame's set beside it the average is no minimum.
    zoom_true: float = Field(0.33, ge=0, le=1, description="zoom-in stage: weight w of the true pose's keypoint "
                             "loss beside (1 - w) times the smallest over the poses the whole frame cannot tell "
                             "apart")
    # The zoom-in stage of a class with fiducials also predicts where they are (its extra points); their set loss
    # is added to the keypoint loss with this weight (model.loss.PoseLoss).
    # The point stage is a small U-Net trained from scratch (model.points): Adam at twice YOLO's rate found the
    # cube's balls to 0.09 window px in 6 minutes of this CPU (bench/RESULTS.md).
    points_lr0: float = Field(2e-3, gt=0, le=1, description="point stage: initial learning rate (Adam)")
    fiducial: float = Field(1.0, ge=0, description="zoom-in stage: weight of the fiducials' set loss beside the "
                                                   "keypoint loss")
    aug: Augment = Field(default_factory=Augment, description="augmentation ranges")


class TrainConfig(Strict):
    """Everything one ``train-pose`` run is made of. Paths are as given (relative to where the command runs)."""

    data: Optional[str] = Field(None, description="D/dataset.yaml from `label project` (or a LINEMOD .data file)")
    cfg: Literal[VARIANTS] = Field("s", description="variant: depth and width multipliers")
    img: int = Field(640, ge=32, le=4096, description="input size, pixels, a multiple of 32")
    epochs: int = Field(100, ge=1, description="epochs")
    budget_min: Optional[float] = Field(None, gt=0, description="wall-clock minutes for the run: the learning rate's "
                                        "cosine follows the elapsed share of them where that is ahead of the "
                                        "epochs', and the run ends after the epoch past which another would "
                                        "overrun them; none: the epochs alone")
    batch: int = Field(16, ge=1, description="global batch size (split over torchrun processes)")
    device: str = Field("cpu", description="cpu or cuda")
    name: str = Field("exp", min_length=1, description="run name under project (exp2, exp3, ... if taken)")
    project: str = Field("runs/train-pose", description="folder of run folders")
    workers: int = Field(2, ge=0, description="data-loading processes")
    seed: int = Field(0, ge=0, description="seeds weights, data order and augmentation")
    augment: bool = Field(True, description="the augmentation pipeline (hyp.aug)")
    backgrounds: Optional[str] = Field(None, description="folder of background images for replacement")
    cache: bool = Field(False, description="keep decoded images in memory")
    precision: Literal[PRECISIONS] = Field("auto", description="CPU arithmetic: auto is bf16 where the "
                                                                           "CPU has AMX or AVX512-BF16")
    crop: int = Field(0, ge=0, description="train on crop x crop windows at the scale of img; 0: whole frames")
    symmetric_targets: Literal["view", "canonical", "as-labeled"] = Field(
        "view", description="keypoint targets: the nearest of the poses the stage's view cannot tell apart "
                            "(model.geometry.view_poses: symmetries, a body's that only small fiducials break, "
                            "the mirror in depth; canonical is its older name), or the labeled pose")
    zoom: int = Field(0, ge=0, description="train the zoom-in stage (model.zoom) on windows of zoom x zoom pixels "
                                           "around the objects, against their true pose; needs first; 0: the "
                                           "whole-frame stage")
    zoom_context: float = Field(1.5, ge=1, le=4, description="zoom-in (and point-stage) window side over the "
                                                            "keypoints' extent")
    points: int = Field(0, ge=0, description="train the point stage (model.points): a network that finds each "
                                             "class's fiducials in windows of points x points pixels around the "
                                             "objects; needs first (a whole-frame or zoom-in run's best.pt); 0: "
                                             "not this stage")
    points_width: int = Field(16, ge=4, le=64, description="with points: channels of the point network's first "
                              "level (the others 2, 4 and 8 times it); its cost per window goes as the square")
    val_views: int = Field(1, ge=1, description="with points: the windows a screw's pose is solved in by each "
                           "epoch's validation, which chooses best.pt (as eval-pose --views: 1, or an even count); "
                           "12 scores what eval-pose reports, at several times one view's cost")
    zoom_fiducials: bool = Field(True, description="with zoom: the stage also predicts where a class's fiducials "
                                 "are (its balls), and the pose is chosen among those its body allows by them")
    first: Optional[str] = Field(None, description="with zoom: best.pt of the whole-frame stage, which the zoom-in "
                                                   "stage runs after; the run's checkpoints hold both")
    save_period_s: float = Field(0.0, ge=0, description="last.pt and results.png at most this often (s); 0, the "
                                 "default, writes them after every epoch, so that --resume always has the last "
                                 "finished one")
    exist_ok: bool = Field(False, description="reuse the run folder of this name instead of numbering")
    hyp: Hyper = Field(default_factory=Hyper, description="hyper-parameters")

    @field_validator("img", "crop", "zoom", "points")
    @classmethod
    def _stride(cls, v: int) -> int:
        if v % 32:
            raise ValueError("must be a multiple of 32 (the largest stride)")
        return v

    @field_validator("val_views")
    @classmethod
    def _views(cls, v: int) -> int:
        if not views_allowed(v):
            raise ValueError("must be 1 or an even count (turns x 2 scales)")
        return v


#: The defaults as plain dicts, for code that indexes them (the loss, the data pipeline).
HYP: dict = Hyper().model_dump(exclude={"aug"})
DEFAULT_AUG: dict = Augment().model_dump()


def merge(base: dict, over: dict) -> dict:
    """``over`` into ``base``, nested mappings merged key by key."""
    out = dict(base)
    for k, v in over.items():
        out[k] = merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def _allowed(model: type[Strict], loc: tuple) -> list[str]:
    """The keys allowed beside the unknown one at ``loc`` (its dotted path) in ``model``."""
    for part in loc[:-1]:
        ann = model.model_fields[part].annotation
        if not (isinstance(ann, type) and issubclass(ann, Strict)):
            return []
        model = ann
    return list(model.model_fields)


def _validate(model: type[Strict], data: dict, path: str | Path | None, flag: bool = False) -> Strict:
    """``model`` from ``data``, or one :class:`ConfigError` naming the file (or, for ``flag``, the option) and the
    key; an unknown key lists the allowed ones."""
    try:
        return model.model_validate(data)
    except ValidationError as exc:
        err = validation_error_to_config_error(path, exc)
        first = exc.errors()[0]
        detail = err.detail
        if first["type"] == "extra_forbidden":
            detail = f"unknown key; allowed: {', '.join(_allowed(model, first['loc']))}"
        field = "--" + err.field.split(".")[0].replace("_", "-") if flag else err.field
        raise ConfigError(path, field, detail) from None


def build_config(file: str | Path | None = None, hyp_file: str | Path | None = None,
                 **given) -> TrainConfig:
    """The run's configuration: defaults < ``file`` (any subset of :class:`TrainConfig`) < ``hyp_file`` (any
    subset of :class:`Hyper`) < ``given`` (options given on the command line; None means not given).

    Each layer is validated where it comes from, so an error names the file (or the option) and the key.
    """
    raw: dict = {}
    if file is not None:
        raw = read_yaml(file)
        _validate(TrainConfig, raw, file)
    if hyp_file is not None:
        h = read_yaml(hyp_file)
        _validate(Hyper, h, hyp_file)
        raw = merge(raw, {"hyp": h})
    return _validate(TrainConfig, merge(raw, {k: v for k, v in given.items() if v is not None}), None, flag=True)


def defaults_yaml() -> str:
    """Every key of :class:`TrainConfig` with its default and its description as a comment: a file to copy."""
    lines = ["# train-pose configuration: every option with its default. Keep the keys you change, delete the rest,",
             "# and pass the file with --config; options given on the command line win over it. Written by",
             "# train-pose --write-config; the schema is model/config.py."]

    def emit(model, indent: str) -> None:
        for name, f in type(model).model_fields.items():
            value = getattr(model, name)
            if isinstance(value, Strict):
                lines.append(f"{indent}{name}:  # {f.description}")
                emit(value, indent + "  ")
                continue
            text = yaml.safe_dump({name: value}, default_flow_style=True).strip().removeprefix("{").removesuffix("}")
            lines.append(f"{indent}{text:<28} # {f.description}")

    emit(TrainConfig(), "")
    return "\n".join(lines) + "\n"
