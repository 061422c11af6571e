"""An int8 ONNX model for the ``onnxruntime`` engine: static QDQ quantisation (u8 activations, per-channel 7-bit
s8 weights) calibrated on the frames it will see, with the head's output convolutions kept in fp32.

The keypoints are regressed by the last convolution of each scale; quantising it would round the offsets
themselves, so those three convolutions stay fp32 and everything before them runs in int8. The model takes one
fixed input size (the calibration frames' letterbox, :func:`xray6d.model.geometry.rect_size`): the activation ranges
are measured there.
"""

from __future__ import annotations

import tempfile
from pathlib import Path

import numpy as np

from xray6d.errors import ConfigError

MAX_CALIBRATION_FRAMES = 32
CALIBRATION_PERCENTILE = 99.9999  # of each activation's histogram: its range (the two tails are clipped)


def head_convolutions(model_path: str | Path) -> list[str]:
    """Names of the Conv nodes that produce the graph's outputs (through reshapes and transposes only)."""
    import onnx

    graph = onnx.load(str(model_path)).graph
    producer = {o: n for n in graph.node for o in n.output}
    names = []
    for out in graph.output:
        node = producer.get(out.name)
        while node is not None and node.op_type != "Conv":
            node = producer.get(node.input[0])
        if node is not None:
            names.append(node.name)
    return names


def export_onnx_int8(ckpt: dict, out: str | Path, images: list[np.ndarray],
                     max_frames: int = MAX_CALIBRATION_FRAMES, fp32_nodes: list[str] | None = None,
                     **overrides) -> Path:
    """Write ``out``: the network quantised to int8, calibrated on ``images`` (each (h, w) or (h, w, 3) float32
    in [0, 1], all of one size; at most ``max_frames`` are used, evenly spread).

    For experiments (``bench/quant.py``): ``fp32_nodes`` are more Conv node names to keep in fp32 besides the
    head's, and ``overrides`` replace keyword arguments of onnxruntime's ``quantize_static`` (its ``extra_options``
    are merged into the default ones)."""
    import onnx
    from onnxruntime.quantization import (CalibrationDataReader, CalibrationMethod, QuantFormat, QuantType,
                                          quantize_static)
    from onnxruntime.quantization.shape_inference import quant_pre_process

    from xray6d.atomic import write_bytes_atomic
    from xray6d.model.infer import export_onnx, preprocess

    if not images:
        raise ConfigError(None, "SOURCE", "int8 export needs frames to calibrate on: give DICOM files or images")
    sizes = {im.shape[:2] for im in images}
    if len(sizes) > 1:
        raise ConfigError(None, "SOURCE", f"int8 export calibrates one input size; frames of {len(sizes)} sizes "
                                          f"given ({', '.join(f'{w}x{h}' for h, w in sorted(sizes))})")
    img = int(ckpt["img"])
    pick = np.unique(np.linspace(0, len(images) - 1, min(len(images), max_frames)).round().astype(int))
    batches = [preprocess(images[i], img)[0][None] for i in pick]
    h, w = batches[0].shape[2:]
    with tempfile.TemporaryDirectory() as d:
        fp32 = export_onnx(ckpt, Path(d) / "fp32.onnx", (w, h), dynamic=False)
        pre = Path(d) / "pre.onnx"
        quant_pre_process(str(fp32), str(pre))

        class Frames(CalibrationDataReader):
            def __init__(self):
                self.it = iter(batches)

            def get_next(self):
                x = next(self.it, None)
                return None if x is None else {"images": x}

        q = Path(d) / "int8.onnx"
        # 7-bit weights (reduce_range): without VNNI, onnxruntime's u8 x s8 kernels sum pairs of products in int16
        # (vpmaddubsw), which saturates at full 8-bit range; measured on an AVX2 CPU, full range gave outputs off
        # by more than the signal (127 px of keypoint), 7 bits 1.2 px. Activation ranges from percentiles rather
        # than the extremes, and the 99.9999th rather than onnxruntime's 99.999th: on the trained screw model
        # (bench/quant.py) keypoints 2.4 px median, 6.4 max, against 3.0 and 18 at 99.999 and worse with min-max;
        # on the cube model 6.8 / 14.5 against 7.2 / 96. The clipped tail is where the large activations are.
        known = {n.name for n in onnx.load(str(pre)).graph.node}
        unknown = sorted(set(fp32_nodes or []) - known)
        if unknown:
            raise ValueError(f"fp32_nodes: no such nodes in the graph: {unknown[:5]}")
        kw = dict(quant_format=QuantFormat.QDQ, activation_type=QuantType.QUInt8, weight_type=QuantType.QInt8,
                  per_channel=True, reduce_range=True, calibrate_method=CalibrationMethod.Percentile,
                  extra_options={"CalibPercentile": CALIBRATION_PERCENTILE, **overrides.pop("extra_options", {})},
                  nodes_to_exclude=head_convolutions(pre) + list(fp32_nodes or []))
        kw.update(overrides)
        quantize_static(str(pre), str(q), Frames(), **kw)
        onnx.checker.check_model(str(q))
        return write_bytes_atomic(out, q.read_bytes())
