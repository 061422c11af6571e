"""From a checkpoint and an image with its K to poses: preprocess, forward, filter, PnP (DESIGN §9).

The checkpoint format is :mod:`xray6d.model.checkpoint`.
"""

from __future__ import annotations

import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from xray6d.errors import ConfigError
from xray6d.calibration.instrument import ObjectModel
from xray6d.calibration.xray import project
from xray6d.model.data import resample, to_chw
from xray6d.model.fiducials import Reading, resolve
from xray6d.model.geometry import apply_affine_2d, fiducial_pose, letterbox_matrix, rect_size, solve_pnp
from xray6d.model.checkpoint import build_model
from xray6d.model.config import CONF_THRES, ENGINES, FIDUCIAL_MODES, REGISTER_MODES  # noqa: F401 - re-exported
from xray6d.model.config import VIEWS, check_views
from xray6d.model.network import decode_all, fast_inference, fuse_conv_bn
from xray6d.model.register import Mesh, Registration, register

#: Registration starts from a screw's mirrored depth root too where the points fit it within this factor of the
#: chosen root's residual: there the points leave the mirror nearly open.
ROOT_MARGIN = 2.0


@dataclass(frozen=True)
class Detection:
    """One object found in one image: ``keypoints_px`` (9, 2) in the source image, ``T_src_from_obj`` (4, 4) mm or
    None when PnP failed."""

    class_id: int
    name: str
    confidence: float
    keypoints_px: np.ndarray
    T_src_from_obj: np.ndarray | None
    #: for a class with fiducials: what reading them in the source image found (:class:`xray6d.model.fiducials.Reading`)
    fiducials: Reading | None = None
    #: for a class registered to the source image: what the fit found (:class:`xray6d.model.register.Registration`)
    registration: Registration | None = None
    #: the network's own pose (both stages, before any refinement): what ``--refine`` is measured against
    T_network: np.ndarray | None = None
    #: the zoom-in stage's confidence in its window, None where it did not run
    zoom_confidence: float | None = None
    #: where the point stage ran, the pose solved on its points (:class:`xray6d.model.fiducials.Reading`; ``matched``
    #: of them explained; for a class of revolution, :func:`xray6d.model.axis.solve_axis`'s fit, ``member`` its depth
    #: root), None where it did not run
    points: Reading | None = None


@dataclass
class Timing:
    """Milliseconds per stage of the last call (the paper's inference table)."""

    preprocess: float = 0.0
    forward: float = 0.0
    filter: float = 0.0
    pnp: float = 0.0  # with the zoom-in stage, and the refinements where they are on
    extra: dict = field(default_factory=dict)


def parse_device(device: str) -> torch.device:
    """``cpu``, ``cuda`` or ``cuda:N`` as a torch device; anything else, or CUDA that is not there, is an error."""
    import re

    if device == "cpu":
        return torch.device("cpu")
    if not re.fullmatch(r"cuda(:\d{1,2})?", device or ""):
        raise ConfigError(None, "--device", f"is {device[:40]!r}; allowed: cpu, cuda, cuda:N")
    if not torch.cuda.is_available():
        raise ConfigError(None, "--device", f"{device} was asked for but torch sees no CUDA device; use --device cpu")
    n = int(device.split(":")[1]) if ":" in device else 0
    if n >= torch.cuda.device_count():
        raise ConfigError(None, "--device", f"{device}: this machine has {torch.cuda.device_count()} CUDA device(s)")
    return torch.device(device)


def preprocess(image: np.ndarray, img: int) -> tuple[np.ndarray, np.ndarray]:
    """Letterbox a (h, w[, 3]) float32 image to :func:`rect_size`; returns ((C, H, W) float32, the affine A (3, 3))."""
    h, w = image.shape[:2]
    target = rect_size((w, h), img)
    A, _ = letterbox_matrix((w, h), target)
    return to_chw(resample(image, A, target)), A


def select(kp: np.ndarray, conf: np.ndarray, cls: np.ndarray, conf_thres: float = 0.0) -> list[tuple[int, float, int]]:
    """The highest-scoring prediction per class for one image: (class, score, index) with score above
    ``conf_thres``; score = confidence x class probability when there are several classes."""
    nc = cls.shape[-1]
    out = []
    for c in range(nc):
        score = conf * cls[:, c] if nc > 1 else conf
        j = int(np.argmax(score))
        if score[j] > conf_thres:
            out.append((c, float(score[j]), j))
    return out





def detections(kp: np.ndarray, conf: np.ndarray, cls: np.ndarray, K_input: np.ndarray, A: np.ndarray,
               objects: list[ObjectModel], conf_thres: float = 0.0, image: np.ndarray | None = None,
               mode: str = "off", registration: str = "off", zoom=None, points=None) -> list[Detection]:
    """The one post-processing path from decoded network outputs to poses, for ``predict-pose`` and ``eval-pose``
    alike: the best prediction per class above ``conf_thres`` (:func:`select`), PnP of its keypoints with the input's
    K (``K_input`` = A K), and the keypoints mapped back to the source image through ``A`` (3, 3).

    ``zoom`` (:class:`xray6d.model.zoom.ZoomStage`), with the source ``image``: the second pass on a window around
    each detection; its keypoints and their PnP under the window's K replace the first stage's where it finds a
    pose whose confidence stands for a smaller error in source pixels (:meth:`ZoomStage.replaces`); where the stage
    also predicts a class's fiducials, they choose the pose among those its body allows, whichever stage's box
    keypoints were kept (:func:`xray6d.model.geometry.fiducial_pose`). The result is the network's pose
    (``T_network``), which the refinements below start from.

    ``points`` (:class:`xray6d.model.points.PointStage`), with the source X-ray ``image``: for a class with
    fiducials, the point network's fiducial centres in a window around the kept keypoints, and the pose they give
    (:func:`xray6d.model.fiducials.resolve` given the points, with their precision, instead of the image's blobs:
    P3P on them first, else the pose among those the body allows whose fiducials they explain, re-solved on them).
    It replaces the pose where it explains 3 or more of them. For a class of revolution (a screw) its ends and
    widths, and the axis they give, solved in the stage's views and brought to one
    (:meth:`xray6d.model.points.PointStage.axis`), which replaces the pose where the head's width and an end were
    found. Either is still the network's pose.

    ``kp`` (N, 9, 2), ``conf`` (N,), ``cls`` (N, nc): one image's decoded predictions in input pixels.
    ``objects``: the classes (:class:`xray6d.calibration.instrument.ObjectModel`), by class index. A class's
    ``fiducials``, with the source ``image`` (h, w), are read there (:func:`xray6d.model.fiducials.resolve`):
    ``mode`` ``choose`` picks the pose among those the body cannot tell apart, ``refine`` also re-solves it on the
    fiducials' centres, ``off`` keeps the network's pose. With ``registration`` ``on`` the pose of a class with a
    closed mesh and no fiducials is refined by registering it to the source image
    (:func:`xray6d.model.register.register`), and kept where the fit is accepted; where a screw's points fit the
    X-ray's other depth root within :data:`ROOT_MARGIN` of the chosen one's residual, that root is registered too,
    and of the two ends (each fit, or its start where refused) the one its registration left the lower residual
    is kept. A class with fiducials uses its mesh,
    whatever ``registration`` says, where too few of them are in view to fit (``refine``): the body's shadow
    then chooses among the poses three of them allow.
    """
    if mode not in FIDUCIAL_MODES:
        raise ValueError(f"fiducials mode {mode!r}; allowed: {', '.join(FIDUCIAL_MODES)}")
    if registration not in REGISTER_MODES:
        raise ValueError(f"registration {registration!r}; allowed: {', '.join(REGISTER_MODES)}")
    A_inv = np.linalg.inv(A)
    K_src = A_inv @ K_input
    out = []
    for c, score, j in select(kp, conf, cls, conf_thres):
        obj = objects[c]
        pts = kp[j].astype(np.float64)
        T = solve_pnp(obj.keypoints_mm, pts, K_input)
        pts_src = apply_affine_2d(A_inv, pts)
        zconf = None
        if zoom is not None and image is not None:
            z = zoom(image, pts_src, c)
            if z is not None:
                zconf = z.confidence
                # Both confidences estimate the keypoints' error as a share of their input's diagonal: the one
                # with the smaller error in source pixels wins. An untrained zoom-in leaves the first stage's pose.
                K_win = z.A @ K_src
                T2 = solve_pnp(obj.keypoints_mm, z.keypoints_px, K_win) if zoom.replaces(score, image.shape, z) \
                    else None
                if T2 is not None:
                    T, pts_src = T2, apply_affine_2d(np.linalg.inv(z.A), z.keypoints_px)
                if T is not None and z.fiducials_px is not None and obj.fiducials is not None:
                    # The box keypoints (the zoom-in's where kept, else the first stage's in the window) leave the
                    # body's symmetric poses open; the zoom-in's own fiducial points choose among them.
                    T, _ = fiducial_pose(T, K_win, obj, apply_affine_2d(z.A, pts_src), z.fiducials_px)
        fid = obj.fiducials
        from_points = mirror = None
        if points is not None and image is not None and image.ndim == 2 and T is not None:
            if fid is not None:
                found = points(image, pts_src, c)
                if found is not None and len(found.points_px):
                    from_points = resolve(image, K_src, T, fid, refine=True, blobs=found.points_px,
                                          precision_px=found.precision_px)
                    if from_points.matched >= 3:
                        # The box keypoints reported are the pose's: the first stages' are pixels off.
                        T = from_points.T_src_from_obj
                        pts_src = project(K_src, T, obj.keypoints_mm)
            else:
                fit = points.axis(image, pts_src, c, K_src, obj.keypoints_mm, T)
                if fit is not None:
                    from_points = Reading(fit.T_src_from_obj, fit.root, fit.residual_px, fit.matched, True)
                    T = fit.T_src_from_obj
                    pts_src = project(K_src, T, obj.keypoints_mm)
                    if fit.T_other is not None and fit.other_px < ROOT_MARGIN * fit.residual_px:
                        mirror = fit.T_other
        T_net = None if T is None else T.copy()
        reading = None
        if fid is not None and image is not None and mode != "off" and T is not None and image.ndim == 2:
            reading = resolve(image, K_src, T, fid, refine=mode == "refine", body=Mesh.of(obj))
            T = reading.T_src_from_obj
        reg = None
        if registration == "on" and fid is None and image is not None and image.ndim == 2 and T is not None:
            mesh = Mesh.of(obj)
            if mesh is not None:
                reg = register(image, K_src, T, mesh)
                if mirror is not None:
                    # The points leave the X-ray's depth mirror nearly open (its fit as good; the root was wrong
                    # in 12 of the 180 validation frames of the 60-minute run), and registration trusts the start's
                    # rotation to 30 deg, too little to turn from one root to the other: both are registered, and
                    # the image decides between where each ended (its fit, or its start where refused), by the
                    # residual its registration left. (A judge with the blur and background held,
                    # shadow_residual, preferred the wrong root's fit, and even it to the truth, on 8 of those
                    # frames.)
                    other = register(image, K_src, mirror, mesh)
                    ends = [(reg, reg.T_src_from_obj if reg.accepted else T),
                            (other, other.T_src_from_obj if other.accepted else mirror)]
                    reg, T = min(ends, key=lambda e: e[0].residual if e[0].accepted else e[0].residual_before)
                elif reg.accepted:
                    T = reg.T_src_from_obj
        out.append(Detection(c, obj.name, score, pts_src, T, reading, reg, T_net, zconf, from_points))
    return out


def object_from_checkpoint(rec: dict) -> ObjectModel:
    """A checkpoint's ``objects[k]`` as the class's :class:`ObjectModel`, its points and faces from the mesh it
    carries (``mesh``, absent before registration)."""
    mesh = Mesh.from_record(rec.get("mesh"))
    return ObjectModel.from_record(rec, None if mesh is None else mesh.vertices, None if mesh is None else mesh.faces)


def object_records(objects) -> list[dict]:
    """The ``objects`` entry of a checkpoint: :meth:`ObjectModel.record` of each class with its closed mesh
    (:class:`xray6d.model.register.Mesh`, tensors) where it has one."""
    return [o.record() | {"mesh": m.record() if (m := Mesh.of(o)) is not None else None} for o in objects]




class PoseEstimator:
    """A trained model ready to predict. ``engine``: ``torch`` (eager fp32), ``fast`` (Conv+BN fused, channels-last,
    fp32), ``bf16`` (``fast`` under bf16 autocast: for CPUs with AMX or AVX512-BF16), ``onnxruntime`` (``onnx`` =
    path of an exported model), or ``auto``: ``bf16`` where the CPU multiplies bf16 natively, else ``fast``.
    :attr:`engine` says which one runs the whole-frame stage; the zoom-in stage of a checkpoint that has one
    (:mod:`xray6d.model.zoom`; ``zoom`` False skips it) runs eager for ``torch``, fused otherwise, and so does its
    point stage (:mod:`xray6d.model.points`; ``points`` False skips it; a screw's pose is solved in ``views``
    windows of it, :meth:`xray6d.model.points.PointStage.axis`). Decoding,
    selection and PnP are fp32 whatever the engine. ``fiducials`` and ``registration``: the optional refinements
    (:func:`detections`), off by default: the network's pose is what comes out."""

    def __init__(self, ckpt: dict, engine: str = "torch", device: str = "cpu", onnx: str | Path | None = None,
                 threads: int | None = None, fiducials: str = "off", registration: str = "off",
                 zoom: bool = True, points: bool = True, views: int = VIEWS):
        self.ckpt = ckpt
        self.img = int(ckpt["img"])
        #: the classes (:class:`xray6d.calibration.instrument.ObjectModel`); checkpoints from before registration
        #: carry no mesh, and their classes keep the network's pose
        self.objects = [object_from_checkpoint(o) for o in ckpt["objects"]]
        if fiducials not in FIDUCIAL_MODES:
            raise ConfigError(None, "--fiducials", f"is {fiducials[:40]!r}; allowed: {', '.join(FIDUCIAL_MODES)}")
        self.fiducial_mode = fiducials
        if registration not in REGISTER_MODES:
            raise ConfigError(None, "--register", f"is {registration[:40]!r}; allowed: {', '.join(REGISTER_MODES)}")
        self.registration = registration
        self.channels = int(ckpt["net"]["channels"])
        self.device = parse_device(str(device))
        if engine == "auto":
            from xray6d.model.precision import native_bf16

            engine = "bf16" if self.device.type == "cpu" and native_bf16() else "fast"
        self.engine = engine
        self.model = build_model(ckpt).to(self.device)
        self.anchors = self.model.detect.anchors.detach().cpu()
        from xray6d.model.zoom import ZoomStage

        #: the zoom-in stage where the checkpoint has one (and ``zoom``); it runs eager or fused as ``engine``
        self.zoom = ZoomStage.from_checkpoint(ckpt, self.device, fast=engine in ("fast", "bf16", "onnxruntime")) \
            if zoom else None
        from xray6d.model.points import PointStage

        #: the point stage where the checkpoint has one (and ``points``), eager or fused as ``engine``
        check_views(views)
        self.points = PointStage.from_checkpoint(ckpt, self.device, fast=engine in ("fast", "bf16", "onnxruntime"),
                                                 views=views) if points else None
        self.timing = Timing()
        if engine in ("fast", "bf16"):
            self.model = fast_inference(self.model)
        elif engine == "onnxruntime":
            import onnxruntime as ort

            if onnx is None:
                raise ValueError("engine onnxruntime needs the path of an exported model (predict-pose --export)")
            so = ort.SessionOptions()
            so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
            if threads:
                so.intra_op_num_threads = threads
            if not Path(onnx).is_file():
                raise ConfigError(onnx, "--onnx", "file not found")
            try:
                self.session = ort.InferenceSession(str(onnx), so, providers=["CPUExecutionProvider"])
            except Exception as exc:  # noqa: BLE001 - onnxruntime raises its own exception types
                raise ConfigError(onnx, "--onnx", f"not a loadable ONNX model ({type(exc).__name__})") from None
            self.onnx = Path(onnx)
            # An int8 export is calibrated at one input size and takes only that one (model/quantize.py).
            hw = self.session.get_inputs()[0].shape[2:]
            self.fixed_hw = tuple(hw) if all(isinstance(v, int) for v in hw) else None
        elif engine != "torch":
            raise ValueError(f"unknown engine {engine!r}; allowed: {', '.join(ENGINES)}")

    def raw(self, x: np.ndarray) -> list[torch.Tensor]:
        """Raw per-scale outputs for a (B, C, H, W) float32 batch."""
        if self.engine == "onnxruntime":
            if self.fixed_hw is not None and tuple(x.shape[2:]) != self.fixed_hw:
                h, w = self.fixed_hw
                raise ConfigError(self.onnx, "--onnx", f"takes {w}x{h} inputs only (a fixed-size export, as int8 "
                                                       f"is); this frame letterboxes to {x.shape[3]}x{x.shape[2]}")
            # An export takes one image (export_onnx): a batch runs image by image.
            outs = [self.session.run(None, {"images": x[i:i + 1]}) for i in range(len(x))]
            return [torch.from_numpy(np.concatenate(scale)) for scale in zip(*outs)]
        t = torch.from_numpy(x).to(self.device)
        if self.engine in ("fast", "bf16"):
            t = t.contiguous(memory_format=torch.channels_last)
        with torch.inference_mode(), torch.autocast("cpu", dtype=torch.bfloat16, enabled=self.engine == "bf16"):
            return [r.float().cpu() for r in self.model(t)]

    def decode(self, raw: list[torch.Tensor]):
        kp, conf, cls = decode_all(raw, self.anchors)
        return kp.numpy(), conf.numpy(), cls.numpy()

    def predict(self, image: np.ndarray, K: np.ndarray, conf_thres: float = CONF_THRES) -> list[Detection]:
        """Poses in one image: ``image`` (h, w) or (h, w, 3) float32 in [0, 1]; ``K`` (3, 3) of that image; the
        objects whose score is above ``conf_thres`` (:data:`CONF_THRES`, as both commands default to)."""
        t0 = time.perf_counter()
        x, A = preprocess(image, self.img)
        t1 = time.perf_counter()
        raw = self.raw(x[None])
        t2 = time.perf_counter()
        kp, conf, cls = self.decode(raw)
        t3 = time.perf_counter()
        dets = detections(kp[0], conf[0], cls[0], A @ np.asarray(K, dtype=np.float64), A, self.objects, conf_thres,
                          image, self.fiducial_mode, self.registration, self.zoom, self.points)
        t4 = time.perf_counter()
        self.timing = Timing((t1 - t0) * 1e3, (t2 - t1) * 1e3, (t3 - t2) * 1e3, (t4 - t3) * 1e3)
        return dets


def export_onnx(ckpt: dict, out: str | Path, size: tuple[int, int] | None = None, dynamic: bool = True) -> Path:
    """Write the network (Conv+BN fused) as ONNX with input ``images`` (1, C, H, W) and the raw per-scale outputs
    ``p3``, ``p4``, ``p5``; height and width are dynamic unless ``dynamic`` is False (then ``size`` (w, h), as
    quantisation wants). Decoding stays in Python (:func:`decode_all`)."""
    out = Path(out)
    model = fuse_conv_bn(build_model(ckpt))
    w, h = size or (int(ckpt["img"]), int(ckpt["img"]))
    x = torch.zeros(1, int(ckpt["net"]["channels"]), h, w)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(f".{out.name}.tmp")
    # The TorchScript exporter: the torch.export-based one needs onnxscript, and this graph (convolutions, pools,
    # views) is what the older path handles best. Its deprecation warning is expected.
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        torch.onnx.export(model, (x,), str(tmp), input_names=["images"], output_names=["p3", "p4", "p5"],
                          dynamic_axes={"images": {2: "height", 3: "width"}} if dynamic else None,
                          opset_version=17, dynamo=False)
    tmp.replace(out)
    return out
