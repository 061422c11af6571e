"""The checkpoint format of ``train-pose`` (``best.pt``, ``last.pt``): what it holds, how it is written and read.

A checkpoint is a plain dict of tensors and primitives, so ``torch.load(path, weights_only=True)`` reads it and no
code in a file is ever run:

- ``format``: :data:`FORMAT`;
- ``net``: :class:`xray6d.model.network.NetConfig` as a dict; ``model``: the EMA weights;
- ``img``: the input size inference scales the long side to;
- ``objects``: per class ``name``, ``diameter_mm``, ``keypoints_mm`` (9, 3), ``symmetric``, ``symmetry_axis``,
  ``fiducials``: None or ``centres_mm`` (M, 3), ``diameter_mm``, ``body_symmetries`` (S, 3, 3) (absent in older
  checkpoints);
- ``epoch``, ``best_fitness``, ``opts``, ``hyp``, ``summary`` (the validation table);
- where trained, ``zoom`` (:mod:`xray6d.model.zoom`) and ``points`` (:mod:`xray6d.model.points`): the later
  stages, each with its ``net``, ``model``, ``img`` and ``context``;
- in ``last.pt`` also ``train``: raw weights, optimiser, EMA update count, AMP scaler, for ``--resume``.
"""

from __future__ import annotations

import io
from pathlib import Path

import torch

from xray6d.atomic import write_bytes_atomic
from xray6d.errors import ConfigError
from xray6d.model.network import NetConfig, YoloPose

FORMAT = "xray6d-yolov5-6d/1"


def save_checkpoint(path: Path, obj: dict) -> None:
    """Write ``obj`` atomically (a killed run never leaves half a checkpoint)."""
    buf = io.BytesIO()
    torch.save(obj, buf)
    write_bytes_atomic(path, buf.getvalue())


def load_checkpoint(path: str | Path) -> dict:
    path = Path(path)
    if not path.is_file():
        raise ConfigError(path, "weights", "file not found")
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises pickle and zip errors of many kinds
        # torch's own message advises turning the safe load off for a file that holds code; that advice is not
        # passed on: a checkpoint of this toolkit holds tensors and numbers only.
        why = ("it holds Python objects beyond tensors and numbers, which are never unpickled"
               if "weights_only" in str(exc) or "Unsupported global" in str(exc) else type(exc).__name__)
        raise ConfigError(path, "weights", f"not a loadable checkpoint ({why})") from None
    if not isinstance(ckpt, dict) or ckpt.get("format") != FORMAT:
        raise ConfigError(path, "weights", f"not an xray6d YOLOv5-6D checkpoint (format {FORMAT})")
    missing = [k for k in ("net", "model", "img", "objects") if k not in ckpt]
    if missing:
        raise ConfigError(path, "weights", f"checkpoint lacks {', '.join(missing)}; it is damaged or not from "
                          "train-pose")
    build_model(ckpt, path)  # weights that do not fit their network fail here, one line, not at first use
    if ckpt.get("points"):
        from xray6d.model.points import build_points

        build_points(ckpt["points"], path)
    return ckpt


def build_model(ckpt: dict, path: str | Path | None = None) -> YoloPose:
    """The network of a checkpoint with its weights; a checkpoint whose weights do not fit its network is a
    :class:`ConfigError` summarising what does not fit (not torch's list of every tensor)."""
    try:
        model = YoloPose(NetConfig.from_dict(ckpt["net"]))
    except Exception as exc:  # noqa: BLE001 - a damaged net section fails in many ways
        raise ConfigError(path, "weights: net", f"does not describe a network ({type(exc).__name__})") from None
    own = model.state_dict()
    given = ckpt["model"] if isinstance(ckpt.get("model"), dict) else {}
    missing = [k for k in own if k not in given]
    unexpected = [k for k in given if k not in own]
    shapes = [k for k in own if k in given and tuple(getattr(given[k], "shape", ())) != tuple(own[k].shape)]
    if missing or unexpected or shapes:
        first = (missing or unexpected or shapes)[0]
        raise ConfigError(path, "weights: model", f"do not fit the network it names: {len(missing)} missing, "
                          f"{len(unexpected)} unexpected, {len(shapes)} of another shape (first: {first})")
    model.load_state_dict(given)
    return model.eval()
