"""What ``predict-pose`` does, as library functions: find the inputs, read each frame with its K, predict, and write
``<frame>.json`` and ``<frame>.png`` (DESIGN §9, §10). The command only parses options and reports.

Inputs: DICOM files (K from the header, every frame of a multi-frame file; :mod:`xray6d.calibration.dicomfile`,
the reader labeling uses too) or images with K from ``--k`` or a ``<image>.json`` beside each.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Iterator

import numpy as np

from xray6d.atomic import write_bytes_atomic
from xray6d.config import yaml_load
from xray6d.errors import ConfigError, Xray6dError
from xray6d.calibration.xray import project
from xray6d.dataset.images import draw_box

#: what ``predict-pose SOURCE`` takes in a folder
SOURCE_SUFFIXES = (".dcm", ".png", ".jpg", ".jpeg", ".tif", ".tiff")


def sources(source: Path) -> list[Path]:
    """The files to predict on: ``source`` itself, or every DICOM and image file under the folder (sorted)."""
    if source.is_dir():
        files = sorted(p for p in source.rglob("*")
                       if p.suffix.lower() in SOURCE_SUFFIXES and not p.name.startswith("."))
        if not files:
            raise ConfigError(source, "SOURCE", "holds no DICOM (.dcm) or image files")
        return files
    if not source.is_file():
        raise ConfigError(source, "SOURCE", "not found")
    return [source]


def k_for_image(path: Path, k_file: Path | None) -> np.ndarray:
    """K (3, 3) px of an image that is not DICOM: from ``k_file`` or ``<image>.json`` (``{"K": [[...], ...]}``)."""
    src = k_file or path.with_suffix(".json")
    if not src.is_file():
        raise ConfigError(path, "K", f"an image needs its intrinsics: pass --k FILE or put {src.name} beside it "
                          "holding {\"K\": [[fx, 0, u0], [0, fy, v0], [0, 0, 1]]}")
    try:
        K = np.array(yaml_load(src.read_text())["K"], dtype=np.float64)
    except Exception as exc:  # YAML/JSON syntax, missing key, ragged lists
        raise ConfigError(src, "K", f"cannot be read as a 3x3 matrix: {exc}") from None
    if K.shape != (3, 3) or not np.isfinite(K).all() or K[0, 0] <= 0 or K[1, 1] <= 0:
        raise ConfigError(src, "K", "must be a finite 3x3 matrix with positive fx, fy"
                          + (f"; got {K.tolist()}" if K.size <= 9 else f"; got shape {K.shape}"))
    return K


@dataclass(frozen=True)
class InputFrame:
    """One frame to predict on: ``name`` (the output's stem), ``frame`` of ``frames`` in its file (0-based),
    ``image`` (h, w) or (h, w, 3) float32 in [0, 1] and its ``K`` (3, 3) px."""

    source: Path
    name: str
    frame: int
    frames: int
    image: np.ndarray
    K: np.ndarray


def frames_of(path: Path, channels: int, *, sid_mm: float | None = None,
              pixel_spacing_mm: tuple[float, float] | None = None, k_file: Path | None = None) -> Iterator[InputFrame]:
    """The frames of one input file with their K, as the network of ``channels`` channels takes them.
    ``sid_mm`` and ``pixel_spacing_mm`` stand in where a DICOM header lacks them."""
    from xray6d.calibration.dicomfile import xray_frames
    from xray6d.model.data import read_image

    if path.suffix.lower() == ".dcm":
        for fr in xray_frames(path, sid_mm=sid_mm, pixel_spacing_mm=pixel_spacing_mm):
            image = fr.pixels if channels == 1 else np.repeat(fr.pixels[..., None], 3, axis=2)
            yield InputFrame(path, fr.name, fr.frame, fr.frames, image, fr.xray.K)
    else:
        yield InputFrame(path, path.stem, 0, 1, read_image(path, channels), k_for_image(path, k_file))


def calibration_images(files: list[Path], read: Callable[[Path], Iterator[InputFrame]], limit: int) -> list:
    """Up to ``limit`` images spread evenly over ``files`` (int8 calibration); unreadable files are passed over
    here, as the prediction loop lists them."""
    step = max(len(files) // limit, 1)
    out: list[np.ndarray] = []
    for f in files[::step]:
        try:
            out += [fr.image for fr in read(f)]
        except Xray6dError:
            continue
        if len(out) >= limit:
            break
    return out[:limit]


def _fiducial_record(reading) -> dict:
    if reading is None:
        return {}
    return {"fiducials": {"member": reading.member, "matched": reading.matched, "refined": reading.refined,
                          "outline": reading.outline,
                          "residual_px": reading.residual_px if np.isfinite(reading.residual_px) else None}}


def _points_record(reading) -> dict:
    if reading is None:
        return {}
    return {"points": {"matched": reading.matched, "solved": reading.refined,
                       "residual_px": reading.residual_px if np.isfinite(reading.residual_px) else None}}


def _registration_record(reg) -> dict:
    if reg is None:
        return {}
    return {"registration": {"accepted": reg.accepted, "residual_before": reg.residual_before,
                             "residual": reg.residual, "moved_deg": reg.moved_deg, "moved_mm": reg.moved_mm}}


def frame_record(fr: InputFrame, dets: list, engine: str, timing: dict) -> dict:
    """``<frame>.json`` (docs/formats.md, "predict-pose"): the frame, its K, the engine and per detection the
    class, confidence, keypoints (9, 2 px), ``T_src_from_obj`` (4, 4 mm, null when PnP failed), the zoom-in
    stage's confidence where it ran, what the point stage's points gave (``points``: how many fiducials they
    explained, their residual, whether the pose was solved on them), and what the refinements found."""
    return {"source": str(fr.source), "frame": fr.frame + 1, "frames": fr.frames,
            "image_size": [fr.image.shape[1], fr.image.shape[0]], "K": fr.K.tolist(), "engine": engine,
            "timing_ms": timing,
            "detections": [{"class": d.class_id, "name": d.name, "confidence": d.confidence,
                            "keypoints_px": d.keypoints_px.tolist(),
                            "T_src_from_obj": None if d.T_src_from_obj is None or
                            not np.isfinite(d.T_src_from_obj).all() else d.T_src_from_obj.tolist(),
                            **({"zoom_confidence": d.zoom_confidence} if d.zoom_confidence is not None else {}),
                            **_points_record(d.points), **_fiducial_record(d.fiducials),
                            **_registration_record(d.registration)}
                           for d in dets if np.isfinite(d.keypoints_px).all()]}


def overlay(image: np.ndarray, dets: list, K: np.ndarray, objects, conf: float | None = None) -> np.ndarray:
    """The frame (BGR uint8) with each detection's box: projected from its pose where PnP gave one, else its
    keypoints as the network put them. A frame without a detection says so on the image (with the threshold
    ``conf`` where given), so that a bare X-ray is never read as an unrendered one."""
    import cv2

    vis = np.clip(image * 255, 0, 255).astype(np.uint8)
    vis = cv2.cvtColor(vis, cv2.COLOR_GRAY2BGR) if vis.ndim == 2 else cv2.cvtColor(vis, cv2.COLOR_RGB2BGR)
    for d in dets:
        pts = d.keypoints_px
        if d.T_src_from_obj is not None:
            pts = project(K, d.T_src_from_obj, objects[d.class_id].keypoints_mm)
        if np.isfinite(pts).all():
            draw_box(vis, pts, (255, 128, 0), f"{d.name} {d.confidence:.2f}")
    if not dets:
        text = "no detection" + ("" if conf is None else f" above conf {conf:.2f}")
        scale = max(vis.shape[1] / 640, 0.3)
        org = (4, 4 + int(18 * scale))
        cv2.putText(vis, text, org, cv2.FONT_HERSHEY_SIMPLEX, scale, (0, 0, 0), max(int(3 * scale), 2), cv2.LINE_AA)
        cv2.putText(vis, text, org, cv2.FONT_HERSHEY_SIMPLEX, scale, (0, 64, 255), max(int(scale), 1), cv2.LINE_AA)
    return vis


@dataclass
class PredictResult:
    """What :func:`predict_files` did: frames written, those with a detection, files read and the files it skipped
    (one message each)."""

    written: int = 0
    detected: int = 0
    files: int = 0
    skipped: list[str] = field(default_factory=list)


def predict_files(est, files: list[Path], root: Path, out: Path, read: Callable[[Path], Iterator[InputFrame]],
                  conf: float, *, skip_unreadable: bool, on_skip: Callable[[str], None] | None = None,
                  progress: Callable[[int, int], None] | None = None) -> PredictResult:
    """Predict every frame of ``files`` with ``est`` (:class:`xray6d.model.infer.PoseEstimator`) above ``conf`` and
    write ``out/<subfolder of root>/<frame>.json`` and ``.png``, each atomically; a file's frames are all read and
    checked before anything of it is written. With ``skip_unreadable`` a file that cannot be read is listed
    (``on_skip``) and passed over, else its error is raised."""
    import cv2

    res = PredictResult()
    # No folder is made up front: the atomic writes make what they need, so a run that fails writes no empty one.
    for n, f in enumerate(files, 1):
        try:
            items = list(read(f))
        except Xray6dError as exc:
            if not skip_unreadable:
                raise
            res.skipped.append(str(exc))
            if on_skip:
                on_skip(str(exc))
            continue
        res.files += 1
        dest = out / f.parent.relative_to(root)
        for fr in items:
            dets = est.predict(fr.image, fr.K, conf)
            rec = frame_record(fr, dets, est.engine, vars(est.timing))
            write_bytes_atomic(dest / f"{fr.name}.json", (json.dumps(rec, indent=1, allow_nan=False) + "\n").encode())
            ok, png = cv2.imencode(".png", overlay(fr.image, dets, fr.K, est.objects, conf))
            write_bytes_atomic(dest / f"{fr.name}.png", png.tobytes())
            res.written += 1
            res.detected += bool(dets)
        if progress:
            progress(n, len(files))
    return res
