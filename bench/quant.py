"""The int8 engine's accuracy against eager fp32 on a trained model, for each quantisation variant, and with
``--variant bf16`` the bf16 engine's (``predict-pose --engine bf16``: fused, channels-last, bf16 autocast; emulated,
and slow, on a CPU without AMX or AVX512-BF16, the inputs rounded alike).

    .venv/bin/python bench/quant.py --ckpt runs/train-pose/cube-n/best.pt --data data/cube-sim/dataset.yaml

Calibrates on the training split (as ``predict-pose --export onnx-int8`` does on the frames it is given) and
compares on the validation split, frame by frame:
- ``kp_px``: the largest keypoint difference of the reported detection (source-image pixels), as users see it;
- ``same_cell_px``: the same, with both engines read at fp32's best cell, so that only the regression's rounding
  counts and not a change of the chosen cell;
- ``switched``: frames whose best cell differs between the engines;
- ``add_mm``: ADD between the two engines' poses (mm).

Medians and maxima, one JSON line per variant. Issue 13's bar is 0.3 px and 0.05 mm.

``--pipeline N`` also runs ``eval-pose``'s evaluation on N validation frames through each engine, with the
fiducials read and the mesh registered as ``predict-pose`` does by default, and compares the poses users get:
``pipeline_add_mm_median`` (and ``_p90``) is ADD (ADD-S for a symmetric class) between the two engines' final
poses, and ``pipeline_add_01d`` and ``pipeline_add_1mm`` each engine's ADD 0.1d and within 1 mm against the
truth. Registration takes seconds a frame.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from xray6d.dataset.reader import read_dataset  # noqa: E402
from xray6d.model.checkpoint import load_checkpoint  # noqa: E402
from xray6d.model.data import read_image  # noqa: E402
from xray6d.model.infer import PoseEstimator, detections, export_onnx, preprocess  # noqa: E402
from xray6d.model.evaluate import evaluate  # noqa: E402
from xray6d.model.metrics import add, add_s  # noqa: E402
from xray6d.model.quantize import export_onnx_int8  # noqa: E402


def _conv_names(path: Path) -> list[str]:
    import onnx

    return [n.name for n in onnx.load(str(path)).graph.node if n.op_type == "Conv"]


def variants(names: list[str]) -> dict[str, dict]:
    """Keyword arguments of :func:`export_onnx_int8` per variant; ``names`` are the fused graph's Conv nodes in
    order (the last three are the head's, always fp32)."""
    from onnxruntime.quantization import CalibrationMethod, QuantType

    return {
        "shipped": {},
        "calib8": {"max_frames": 8},
        "calib128": {"max_frames": 128},
        "minmax": {"calibrate_method": CalibrationMethod.MinMax},
        "percentile99.999": {"extra_options": {"CalibPercentile": 99.999}},
        "first_conv_fp32": {"fp32_nodes": names[:1]},
        "last3_fp32": {"fp32_nodes": names[-6:-3]},
        "last9_fp32": {"fp32_nodes": names[-12:-3]},
        "symmetric_s8_act": {"activation_type": QuantType.QInt8, "extra_options": {"ActivationSymmetric": True}},
        "u8_weights_full": {"weight_type": QuantType.QUInt8, "reduce_range": False},
        "s8_weights_full": {"reduce_range": False},
        "silu_fp32": {"op_types_to_quantize": ["Conv", "Concat", "Add", "MaxPool", "Resize"]},
        "conv_only": {"op_types_to_quantize": ["Conv"]},
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--ckpt", type=Path, required=True, help="a trained checkpoint (best.pt or last.pt)")
    ap.add_argument("--data", type=Path, required=True, help="its dataset.yaml: train calibrates, val compares")
    ap.add_argument("--frames", type=int, default=40, help="validation frames compared")
    ap.add_argument("--pipeline", type=int, default=0, metavar="N",
                    help="also compare the final poses (fiducials, registration) on N validation frames")
    ap.add_argument("--variant", action="append", default=None,
                    help="variants to run (repeat); default all int8 ones: " + ", ".join(variants([""] * 12))
                    + "; bf16: the bf16 engine instead")
    a = ap.parse_args(argv)
    torch.set_num_threads(2)
    ck = load_checkpoint(a.ckpt)
    ds = read_dataset(a.data)
    calib = [read_image(f.image_path, ds.channels) for f in ds.split("train")[:128]]
    frames = ds.split("val")[:a.frames]
    images = [read_image(f.image_path, ds.channels) for f in frames]
    pts = [np.asarray(o.points_mm) for o in ds.objects]
    ref = PoseEstimator(ck, "torch")
    names = [o["name"] for o in ck["objects"]]
    if a.pipeline:
        piped = ds.split("val")[:a.pipeline]
        ref_rows, ref_sum = evaluate(ref, ds, piped, ref.img, bop=False, registration="on")
    with tempfile.TemporaryDirectory() as d:
        convs = _conv_names(export_onnx(ck, Path(d) / "fp32.onnx"))
        table = variants(convs)
        for name in a.variant or list(table):
            if name not in table and name != "bf16":
                ap.error(f"--variant {name!r}: allowed: {', '.join(table)}, bf16")
            t = time.perf_counter()
            if name == "bf16":
                fast = PoseEstimator(ck, "bf16")
            else:
                q = export_onnx_int8(ck, Path(d) / f"{name}.onnx", calib, **table[name])
                fast = PoseEstimator(ck, "onnxruntime", onnx=q)
            export_s = time.perf_counter() - t
            kp, same, adds, switched = [], [], [], 0
            for fr, im in zip(frames, images):
                x, A = preprocess(im, ref.img)
                ka, ca, cla = ref.decode(ref.raw(x[None]))
                kb, cb, clb = fast.decode(fast.raw(x[None]))
                K_in = A @ fr.K
                da = detections(ka[0], ca[0], cla[0], K_in, A, ref.objects)[0]
                db = detections(kb[0], cb[0], clb[0], K_in, A, ref.objects)[0]
                ja, jb = int(np.argmax(ca[0])), int(np.argmax(cb[0]))
                switched += ja != jb
                kp.append(float(np.abs(da.keypoints_px - db.keypoints_px).max()))
                same.append(float(np.abs(ka[0, ja] - kb[0, ja]).max() / A[0, 0]))
                if da.T_src_from_obj is not None and db.T_src_from_obj is not None:
                    adds.append(add(pts[da.class_id], da.T_src_from_obj, db.T_src_from_obj))
            row = {"variant": name, "frames": len(frames), "kp_px_median": round(float(np.median(kp)), 3),
                   "kp_px_max": round(float(np.max(kp)), 3), "same_cell_px_median": round(float(np.median(same)), 3),
                   "same_cell_px_max": round(float(np.max(same)), 3), "switched": switched,
                   "add_mm_median": round(float(np.median(adds)), 3) if adds else None,
                   "export_s": round(export_s, 1)}
            if a.pipeline:
                fast_key = "bf16" if name == "bf16" else "int8"
                rows, summary = evaluate(fast, ds, piped, ref.img, bop=False, registration="on")
                d_add = []
                for ra, rb in zip(ref_rows, rows):
                    if ra["T_pred"] is not None and rb["T_pred"] is not None:
                        c = names.index(ra["class"])
                        metric = add_s if ds.objects[c].symmetric else add
                        d_add.append(metric(pts[c], ra["T_pred"], rb["T_pred"]))
                row.update(pipeline_frames=len(piped),
                           pipeline_add_mm_median=round(float(np.median(d_add)), 4) if d_add else None,
                           pipeline_add_mm_p90=round(float(np.percentile(d_add, 90)), 4) if d_add else None,
                           pipeline_add_01d={"fp32": {k: round(v["add_0.1d"], 2) for k, v in ref_sum.items()},
                                             fast_key: {k: round(v["add_0.1d"], 2) for k, v in summary.items()}},
                           pipeline_add_1mm={"fp32": {k: round(v["add_1mm"], 2) for k, v in ref_sum.items()},
                                             fast_key: {k: round(v["add_1mm"], 2) for k, v in summary.items()}})
            print(json.dumps(row), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
