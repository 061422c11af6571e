"""Inference latency of YOLOv5-6D "s" on CPU, batch 1, 2 threads: eager fp32 against the fast paths, measured in
the same run, and the end-to-end DICOM-to-pose latency split as the paper's inference table.

Weights: a fresh model whose BatchNorm statistics are recalibrated on random inputs, so that activations have unit
scale (a fresh init shrinks them towards zero, and denormal floats would distort the timing). Engines are checked to
agree on the decoded keypoints before they are timed.

    .venv/bin/python bench/infer.py [--repeats 20]

Prints one JSON object on its last line.
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from xray6d.calibration.instrument import load_instrument, object_model  # noqa: E402
from xray6d.model.checkpoint import FORMAT  # noqa: E402
from xray6d.model.geometry import rect_size  # noqa: E402
from xray6d.model.infer import PoseEstimator, export_onnx  # noqa: E402
from xray6d.model.network import NetConfig, YoloPose, count_parameters  # noqa: E402

ANCHORS = (((40, 40), (60, 50), (50, 70)), ((80, 80), (110, 90), (90, 120)), ((150, 150), (200, 180), (260, 260)))


def calibrated_checkpoint(channels: int, img: int, seed: int = 0, variant: str = "s", zoom: int = 0,
                          extra_kp: int = 0) -> dict:
    """Random weights of ``variant`` at input ``img`` with BatchNorm statistics from a few passes (timing only);
    with ``zoom``, a zoom-in stage of the same variant on ``zoom`` x ``zoom`` windows under ``zoom``, predicting the
    cube's five balls as training makes it (so its decoding chooses among the 48 by them)."""
    torch.manual_seed(seed)
    model = YoloPose(NetConfig(variant, channels, 1, ANCHORS, extra_kp))
    for m in model.modules():
        if isinstance(m, torch.nn.BatchNorm2d):
            m.reset_running_stats()
            m.momentum = None  # cumulative average over the calibration passes
    model.train()
    h, w = rect_size((img, int(img * 0.75)), img)[::-1]
    with torch.no_grad():
        for _ in range(3):
            model(torch.rand(2, channels, h, w))
    model.eval()
    cube = load_instrument(ROOT / "fixtures/objects/cube.yaml")
    out = {"format": FORMAT, "net": model.cfg.to_dict(), "model": model.state_dict(), "img": img,
           "objects": [object_model(cube).record()], "epoch": 0, "best_fitness": 0.0, "opts": {}, "hyp": {}}
    if zoom:
        z = calibrated_checkpoint(channels, zoom, seed + 1, variant, extra_kp=len(cube.fiducials_mm))
        out["zoom"] = {"net": z["net"], "model": z["model"], "img": zoom, "context": 1.5}
    return out


def cpu_isa() -> str:
    """The vector extensions that decide convolution speed (AVX2 / AVX-512 / bf16 / AMX), from /proc/cpuinfo."""
    from xray6d.model.precision import cpu_flags

    flags = cpu_flags()
    return " ".join(f for f in ("avx2", "fma", "avx512f", "avx512_vnni", "avx512_bf16", "amx_tile", "amx_bf16")
                    if f in flags) or "unknown"


def median_ms(fn, repeats: int, warmup: int = 3) -> float:
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        times.append((time.perf_counter() - t) * 1e3)
    return statistics.median(times)


def bench_size(channels: int, size: tuple[int, int], repeats: int, tmp: Path) -> dict:
    w, h = size
    img = max(w, h)
    ckpt = calibrated_checkpoint(channels, img)
    in_w, in_h = rect_size((w, h), img)
    onnx = export_onnx(ckpt, tmp / f"s_{w}.onnx", (in_w, in_h))
    x = np.random.default_rng(0).uniform(0, 1, (1, channels, in_h, in_w)).astype(np.float32)
    engines = {e: PoseEstimator(ckpt, e, onnx=onnx, threads=2) for e in ("torch", "fast", "bf16", "onnxruntime")}
    # int8: onnxruntime on the static-QDQ export (model/quantize.py), calibrated here on noise of the frame's size:
    # its speed does not depend on the ranges; its accuracy is tested on a trained model
    # (tests/model/test_train.py::test_int8_engine_against_fp32_on_a_trained_model).
    from xray6d.model.quantize import export_onnx_int8

    noise = np.random.default_rng(1).uniform(0, 1, (4, h, w) if channels == 1 else (4, h, w, 3)).astype(np.float32)
    onnx_int8 = export_onnx_int8(ckpt, tmp / f"s_{w}_int8.onnx", list(noise))
    engines["int8"] = PoseEstimator(ckpt, "onnxruntime", onnx=onnx_int8, threads=2)
    ref = engines["torch"].decode(engines["torch"].raw(x))[0]
    agree = {}
    for name, est in engines.items():
        kp = est.decode(est.raw(x))[0]
        agree[name] = float(np.abs(kp - ref).max())
    ms = {name: median_ms(lambda est=est: est.raw(x), repeats) for name, est in engines.items()}
    fast_name = min(("fast", "bf16", "onnxruntime", "int8"), key=ms.get)
    from torch.utils.flop_counter import FlopCounterMode

    with FlopCounterMode(display=False) as fc, torch.no_grad():
        engines["torch"].model(torch.from_numpy(x))
    gflop = fc.get_total_flops() / 1e9  # multiply-adds count as 2
    return {"input": [in_w, in_h, channels], "params": count_parameters(engines["torch"].model), "ms": ms,
            "gflop": gflop,
            "fast_engine": fast_name, "max_kp_diff_px": agree, "ckpt": ckpt,
            "onnx": {"onnxruntime": onnx, "int8": onnx_int8}}


def end_to_end(ckpt: dict, onnx: dict, engine: str, repeats: int, tmp: Path, views: int = 12) -> dict:
    """DICOM file on disk to pose as predict-pose reads it (calibration.dicomfile: header, K, pixels in one read),
    then preprocess, forward, filter, PnP (with the zoom-in and point stages where ``ckpt`` has them: their windows,
    forwards and solving count in ``pnp``; a screw's pose in ``views`` windows). The frame shows the checkpoint's
    classes where the fixtures have them (a screw's point stage finds nothing on a cube's frame), else the cube."""
    from xray6d.calibration.dicomfile import xray_frames
    from xray6d.hardware.sim.oracle import SimGeometry, make_sim_dataset

    shown = [ROOT / "fixtures/objects" / f"{o['name']}.yaml" for o in ckpt["objects"]]
    shown = [p for p in shown if p.is_file()] or [ROOT / "fixtures/objects/cube.yaml"]
    ds_dir = make_sim_dataset(tmp / f"e2e-{engine}-{len(list(tmp.iterdir()))}", shown, 1, SimGeometry(), seed=0,
                              val_fraction=0, dicom=True)
    path = next((ds_dir / "dicom").iterdir())
    est = PoseEstimator(ckpt, "onnxruntime" if engine == "int8" else engine, onnx=onnx.get(engine), threads=2,
                        views=views)
    parts: dict[str, list[float]] = {k: [] for k in ("read", "preprocess", "forward", "filter", "pnp", "total")}
    for k in range(repeats + 3):
        t0 = time.perf_counter()
        (frame,) = xray_frames(path)
        K, image = frame.xray.K, frame.pixels
        t1 = time.perf_counter()
        est.predict(image, K, 0.0)
        t2 = time.perf_counter()
        if k >= 3:
            tm = est.timing
            parts["read"].append((t1 - t0) * 1e3)
            parts["preprocess"].append(tm.preprocess)
            parts["forward"].append(tm.forward)
            parts["filter"].append(tm.filter)
            parts["pnp"].append(tm.pnp)
            parts["total"].append((t2 - t0) * 1e3)
    return {k: round(statistics.median(v), 2) for k, v in parts.items()}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--repeats", type=int, default=20)
    ap.add_argument("--weights", type=Path, default=None, help="also time a trained checkpoint end to end, every "
                    "stage it holds (a point stage's decoding depends on what it finds, so random weights would "
                    "not show its cost): e2e_weights_ms, e2e_fps_960_weights")
    ap.add_argument("--weights-only", action="store_true", help="with --weights: time only that checkpoint")
    ap.add_argument("--views", type=int, default=12, help="with --weights: the windows a screw's pose is solved in "
                    "(predict-pose --views)")
    a = ap.parse_args(argv)
    torch.set_num_threads(2)
    torch.set_flush_denormal(True)
    out: dict = {"machine": f"{platform.machine()} {torch.get_num_threads()} threads, torch {torch.__version__}",
                 "cpu_isa": cpu_isa()}
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        if a.weights is not None:
            from xray6d.model.checkpoint import load_checkpoint

            ck = load_checkpoint(a.weights)
            out["weights"] = str(a.weights)
            out["weights_stages"] = ["whole"] + [k for k in ("zoom", "points") if ck.get(k)]
            out["views"] = a.views
            out["e2e_weights_ms"] = end_to_end(ck, {}, "fast", a.repeats, tmp, a.views)
            out["e2e_fps_960_weights"] = round(1e3 / out["e2e_weights_ms"]["total"], 2)
            if a.weights_only:
                print(json.dumps(out))
                return 0
        r640 = bench_size(3, (640, 480), a.repeats, tmp)
        r960 = bench_size(1, (960, 742), a.repeats, tmp)
        for key, r in (("640", r640), ("960", r960)):
            out[f"eager_ms_{key}"] = round(r["ms"]["torch"], 2)
            out[f"fast_ms_{key}"] = round(r["ms"][r["fast_engine"]], 2)
            out[f"speedup_{key}"] = round(r["ms"]["torch"] / r["ms"][r["fast_engine"]], 3)
            out[f"fast_engine_{key}"] = r["fast_engine"]
            out[f"fused_channels_last_ms_{key}"] = round(r["ms"]["fast"], 2)
            out[f"onnxruntime_ms_{key}"] = round(r["ms"]["onnxruntime"], 2)
            out[f"bf16_ms_{key}"] = round(r["ms"]["bf16"], 2)
            out[f"int8_ms_{key}"] = round(r["ms"]["int8"], 2)
            out[f"input_{key}"] = r["input"]
            out[f"gflop_{key}"] = round(r["gflop"], 2)
            out[f"eager_gflops_{key}"] = round(r["gflop"] / r["ms"]["torch"] * 1e3, 1)
            out[f"fast_gflops_{key}"] = round(r["gflop"] / r["ms"][r["fast_engine"]] * 1e3, 1)
            out[f"max_kp_diff_px_{key}"] = {k: round(v, 5) for k, v in r["max_kp_diff_px"].items()}
        out["params_s"] = r960["params"]
        out["e2e_dicom_960_ms"] = end_to_end(r960["ckpt"], r960["onnx"], r960["fast_engine"], a.repeats, tmp)
        out["e2e_engine_960"] = r960["fast_engine"]
        out["e2e_dicom_960_eager_ms"] = end_to_end(r960["ckpt"], r960["onnx"], "torch", max(a.repeats // 2, 5), tmp)
        out["e2e_fps_960"] = round(1e3 / out["e2e_dicom_960_ms"]["total"], 2)
        # What the cube protocol trains on this CPU (bench/train.py): variant n, the whole frame at 384, then the
        # zoom-in stage on a 256 px window; no refinement.
        two = calibrated_checkpoint(1, 384, variant="n", zoom=256)
        out["e2e_two_stage_n384_zoom256_ms"] = end_to_end(two, {}, "fast", a.repeats, tmp)
        out["e2e_fps_960_two_stage"] = round(1e3 / out["e2e_two_stage_n384_zoom256_ms"]["total"], 2)
        from xray6d.model.precision import native_bf16

        out["native_bf16"] = native_bf16()
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
