"""Images, labels and augmentation for training and evaluation (DESIGN §9, paper § Data Augmentation).

Every sample carries its intrinsics: the letterbox and every geometric augmentation are one affine map ``A`` applied
to the image, to the keypoints and to K (``K' = A K``, :mod:`xray6d.model.geometry`), so the keypoints of a transformed
image are exactly the projection of the rigid box under the transformed K.

Images are read as float32 in [0, 1]: 8-bit PNG / 255, 16-bit PNG / 65535, DICOM by its stored range
(:mod:`xray6d.calibration.dicomfile`: any transfer syntax, signed or unsigned, MONOCHROME1 inverted).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import torch

from xray6d.errors import ConfigError
from xray6d.dataset.labels import FrameLabel
from xray6d.model.axis import POINTS as AXIS_POINTS, axis_profile
from xray6d.model.config import DEFAULT_AUG  # the paper's ranges, with their meaning: model.config.Augment
from xray6d.model.geometry import apply_affine_2d, letterbox_matrix, rect_size, view_keypoints, warp, zoom_matrix


def read_image(path: str | Path, channels: int, frame: int = 0) -> np.ndarray:
    """(h, w) float32 for ``channels`` = 1, (h, w, 3) RGB float32 for 3; values in [0, 1]. ``frame`` (0-based)
    picks one frame of a multi-frame DICOM."""
    path = Path(path)
    if path.suffix.lower() == ".dcm":
        from xray6d.calibration.dicomfile import normalised_pixels, read_dicom

        frames = normalised_pixels(read_dicom(path), path)
        if not 0 <= frame < len(frames):
            raise ConfigError(path, "NumberOfFrames", f"is {len(frames)}; frame {frame + 1} asked for")
        arr = frames[frame]
    else:
        raw = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        if raw is None:
            raise ConfigError(path, "image", "cannot be read as an image (PNG, JPEG, TIFF or DICOM)")
        if raw.dtype == np.uint8:
            arr = raw.astype(np.float32) / 255.0
        elif raw.dtype == np.uint16:
            arr = raw.astype(np.float32) / 65535.0
        else:
            raise ConfigError(path, "image", f"pixel type {raw.dtype}; allowed: 8- or 16-bit")
        if arr.ndim == 3:
            arr = cv2.cvtColor(arr[..., :3], cv2.COLOR_BGR2RGB)
    if channels == 1 and arr.ndim == 3:
        arr = cv2.cvtColor(arr, cv2.COLOR_RGB2GRAY)
    elif channels == 3 and arr.ndim == 2:
        arr = np.repeat(arr[..., None], 3, axis=2)
    return np.ascontiguousarray(arr, dtype=np.float32)


def read_backgrounds(folder: str | Path, channels: int, limit: int = 500) -> list[np.ndarray]:
    """Background images for replacement, from a user folder (PNG, JPEG, DICOM)."""
    folder = Path(folder)
    files = sorted(p for p in folder.iterdir() if p.suffix.lower() in (".png", ".jpg", ".jpeg", ".dcm", ".tif"))
    if not files:
        raise ConfigError(folder, "backgrounds", "holds no PNG, JPEG, TIFF or DICOM images")
    return [read_image(p, channels) for p in files[:limit]]


@dataclass
class Sample:
    """One prepared image: ``image`` (C, H, W) float32, ``K`` (3, 3) of that image, ``targets`` (M, G, 9, 2) pixels
    (per object the keypoints of each pose the view cannot tell apart, :func:`xray6d.model.geometry.view_poses`,
    padded to G by repeating the first), ``classes`` (M,), the affine ``A`` (3, 3) from the source image to this
    one, and ``fiducials`` (M, E, 2) pixels: the true projections of each object's fiducials (NaN past a class's
    count; E = 0 unless asked for)."""

    image: np.ndarray
    K: np.ndarray
    targets: np.ndarray
    classes: np.ndarray
    A: np.ndarray
    frame: str
    fiducials: np.ndarray | None = None

    @property
    def keypoints(self) -> np.ndarray:
        """(M, 9, 2): the first target of each object (the labeled pose, or its canonical member)."""
        return self.targets[:, 0]


#: Which poses an X-ray shows alike, per stage (:func:`xray6d.model.geometry.view_poses`): the whole frame sees no
#: fiducial and no perspective, the native-resolution zoom-in both.
STAGES = {"whole": {"mirror": True, "fiducials": False}, "zoom": {"mirror": False, "fiducials": True}}


def stage_keypoints(K: np.ndarray, T_src_from_obj: np.ndarray, obj, stage: str) -> np.ndarray:
    """(G, 9, 2) px: the keypoint targets of one object at ``stage``. The whole frame's: its view poses
    (:data:`STAGES`). The zoom-in's: the pose its window determines first (the true pose where fiducials break the
    body's symmetry), then the whole frame's set, which :class:`xray6d.model.loss.PoseLoss` takes its minimum over
    beside it (``first_weight``) so that a network not yet reading the balls settles on one of them rather than on
    their average."""
    if stage == "zoom":
        return np.concatenate([view_keypoints(K, T_src_from_obj, obj, **STAGES["zoom"])[:1],
                               view_keypoints(K, T_src_from_obj, obj, **STAGES["whole"])])
    return view_keypoints(K, T_src_from_obj, obj, **STAGES[stage])


def target_count(objects, stage: str) -> int:
    """G: the most targets any class of ``objects`` has at ``stage`` (:func:`stage_keypoints`)."""
    from xray6d.model.geometry import view_poses

    T = np.eye(4)
    T[2, 3] = 1000.0
    whole = max(len(view_poses(T, o, **STAGES["whole"])) for o in objects)
    return whole + 1 if stage == "zoom" else max(len(view_poses(T, o, **STAGES[stage])) for o in objects)


def random_affine(size: tuple[int, int], aug: dict, rng: np.random.Generator) -> np.ndarray:
    """A (3, 3) pixel map: rotation, scale and shear about the image centre, then translation (paper's ranges)."""
    w, h = size
    C = np.array([[1, 0, -(w - 1) / 2], [0, 1, -(h - 1) / 2], [0, 0, 1.0]])
    a = np.deg2rad(rng.uniform(-aug["degrees"], aug["degrees"]))
    s = rng.uniform(1 - aug["scale"], 1 + aug["scale"])
    R = np.array([[s * np.cos(a), -s * np.sin(a), 0], [s * np.sin(a), s * np.cos(a), 0], [0, 0, 1]])
    sh = np.tan(np.deg2rad(rng.uniform(-aug["shear"], aug["shear"], 2)))
    S = np.array([[1, sh[0], 0], [sh[1], 1, 0], [0, 0, 1.0]])
    T = np.array([[1, 0, (w - 1) / 2 + rng.uniform(-aug["translate"], aug["translate"]) * w],
                  [0, 1, (h - 1) / 2 + rng.uniform(-aug["translate"], aug["translate"]) * h], [0, 0, 1.0]])
    return T @ S @ R @ C


def replace_background(img: np.ndarray, mask: np.ndarray, bg: np.ndarray, xray: bool) -> np.ndarray:
    """X-ray: the object's attenuation (air level minus image, inside the dilated mask) laid over the new
    background, as line integrals add; RGB: the masked pixels pasted on it."""
    h, w = img.shape[:2]
    bg = cv2.resize(bg, (w, h), interpolation=cv2.INTER_AREA)
    inside = mask > 0
    if not inside.any():
        return img
    if xray:
        # Detector blur spreads the object's edge beyond its silhouette: take a few pixels around it.
        near = cv2.dilate(inside.astype(np.uint8), np.ones((7, 7), np.uint8)) > 0
        air = float(np.median(img[~near])) if (~near).any() else float(img.max())
        att = np.where(near, air - img, 0.0)
        return np.clip(bg - att, 0, 1).astype(np.float32)
    return np.where(inside[..., None] if img.ndim == 3 else inside, img, bg).astype(np.float32)


def _profile(shape: tuple[int, int], centre, axes, angle: float, kind: str) -> np.ndarray:
    """Path length through one solid, normalised to 1 at its thickest, over a (h, w) grid: ``ellipsoid`` (a disc's
    sqrt(1 - r^2)), ``shell`` (a hollow one, thick at its rim, as cortical bone is) or ``rod`` (a cylinder seen from
    the side, ends cut square). ``axes`` (a, b) half-lengths in pixels, ``angle`` radians."""
    h, w = shape
    a, b = max(axes[0], 1.0), max(axes[1], 1.0)
    r = int(np.ceil(max(a, b))) + 1
    x0, x1 = max(int(centre[0]) - r, 0), min(int(centre[0]) + r + 1, w)
    y0, y1 = max(int(centre[1]) - r, 0), min(int(centre[1]) + r + 1, h)
    out = np.zeros(shape, np.float32)
    if x0 >= x1 or y0 >= y1:
        return out
    yy, xx = np.mgrid[y0:y1, x0:x1].astype(np.float32)
    dx, dy = xx - centre[0], yy - centre[1]
    c, s = np.cos(angle), np.sin(angle)
    u, v = (c * dx + s * dy) / a, (-s * dx + c * dy) / b
    if kind == "rod":
        p = np.sqrt(np.maximum(1 - v**2, 0)) * (np.abs(u) <= 1)
    else:
        p = np.sqrt(np.maximum(1 - u**2 - v**2, 0))
        if kind == "shell":
            p = p - 0.8 * np.sqrt(np.maximum(1 - (u / 0.85) ** 2 - (v / 0.85) ** 2, 0))
    out[y0:y1, x0:x1] = p
    return out


def clutter(img: np.ndarray, rng: np.random.Generator, near: np.ndarray | None = None) -> np.ndarray:
    """An X-ray (h, w) seen through synthetic anatomy: a slab of uneven thickness and a few discs, shells and rods
    of bone-like contrast, their attenuation subtracted from the stored values, as line integrals add in a log
    image. None of it is a model of the phantom a test may hold: the network learns that what lies behind an
    instrument is not the instrument, from clutter it can never have memorised.

    Amplitudes are fractions of the full scale: a 70 mm soft-tissue slab at 60 keV is about 0.25 of it. The slab
    reaches 0.45, so that an instrument's darkest pixels meet the detector's floor, as they do behind a patient.

    ``near`` (N, 2) px, the objects' keypoints: half the solids are centred among them, since an instrument in use
    lies in or against bone, its outline crossed by bone's edges. Scattered over the frame alone, few solids met
    the instrument, and a model trained so lost the screw in 3 of 10 phantom frames, where a spine crosses it
    (RESULTS)."""
    h, w = img.shape
    # Drawn at half resolution and scaled up: bone edges are soft in a real detector, and it is 4x cheaper.
    hh, hw = (h + 1) // 2, (w + 1) // 2
    grid = rng.normal(0, 1, (4, 5)).astype(np.float32)
    slab = np.full((hh, hw), rng.uniform(0, 0.45), np.float32)
    if rng.random() < 0.3:  # the body's outline crosses the field: air beyond a straight edge
        n = rng.normal(0, 1, 2)
        yy, xx = np.mgrid[0:hh, 0:hw]
        slab *= (n[0] * (xx - rng.uniform(0, hw)) + n[1] * (yy - rng.uniform(0, hh))) > 0
    att = slab + rng.uniform(0, 0.08) * cv2.resize(grid, (hw, hh), interpolation=cv2.INTER_CUBIC)
    side = min(hh, hw)
    near = None if near is None or len(near) == 0 else np.asarray(near, np.float64).reshape(-1, 2) / 2
    for _ in range(rng.integers(2, 13)):
        kind = ("ellipsoid", "shell", "rod")[rng.integers(3)]
        if kind == "rod":
            axes = (rng.uniform(0.1, 0.6) * side, rng.uniform(0.01, 0.08) * side)
        else:
            axes = tuple(rng.uniform(0.04, 0.3, 2) * side)
        if near is not None and rng.random() < 0.5:
            # About an object, within one half-axis: its edge or its body over the instrument.
            centre = near[rng.integers(len(near))] + rng.uniform(-1, 1, 2) * max(axes)
        else:
            centre = rng.uniform(0, 1, 2) * (hw, hh)
        att = att + rng.uniform(0.02, 0.3) * _profile((hh, hw), centre, axes, rng.uniform(0, np.pi), kind)
    att = cv2.resize(att.astype(np.float32), (w, h), interpolation=cv2.INTER_LINEAR)
    return np.clip(img - att, 0, 1).astype(np.float32)


def photometric(img: np.ndarray, aug: dict, rng: np.random.Generator) -> np.ndarray:
    g = rng.uniform(1 - aug["gain"], 1 + aug["gain"])
    b = rng.uniform(-aug["bias"], aug["bias"])
    gamma = np.exp(rng.uniform(-aug["gamma"], aug["gamma"]))
    out = np.clip(img, 0, 1) ** gamma * g + b
    if aug["noise"] > 0:
        out = out + rng.normal(0, rng.uniform(0, aug["noise"]), out.shape).astype(np.float32)
    return np.clip(out, 0, 1).astype(np.float32)


def occlude(img: np.ndarray, kp: np.ndarray, xray: bool, rng: np.random.Generator) -> np.ndarray:
    """An ellipse over or near the object (keypoints (M, 9, 2)): X-ray intensity reduction pulls the region towards
    the air level (less attenuation, as a thinner or displaced object would show), RGB fills it with a colour."""
    if len(kp) == 0:
        return img
    h, w = img.shape[:2]
    pts = kp[rng.integers(len(kp))]
    lo, hi = pts.min(0), pts.max(0)
    size = np.maximum(hi - lo, 4)
    centre = lo + rng.uniform(-0.25, 1.25, 2) * size
    axes = tuple(int(max(v, 2)) for v in rng.uniform(0.15, 0.5, 2) * size)
    m = np.zeros((h, w), np.uint8)
    cv2.ellipse(m, (int(centre[0]), int(centre[1])), axes, float(rng.uniform(0, 180)), 0, 360, 1, -1)
    m = m.astype(bool)
    out = img.copy()
    if xray:
        air = float(np.percentile(img, 95))
        f = rng.uniform(0.3, 0.8)
        out[m] = air - (air - img[m]) * f
    else:
        out[m] = rng.uniform(0, 1, 3 if img.ndim == 3 else 1).astype(np.float32)
    return out


def resample(img: np.ndarray, A: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """``img`` (h, w[, 3]) under the affine map ``A`` into ``size`` (w, h), padded with the air level for X-ray
    (a bright detector outside the object) and black for RGB. Training, evaluation and inference all use it."""
    fill = float(np.median(img[:8])) if img.ndim == 2 else (0.0, 0.0, 0.0)
    return warp(img, A, size, border=fill)


def relevel(window: np.ndarray) -> np.ndarray:
    """An X-ray window (h, w) with its median taken out: what a uniform attenuator behind the instrument adds to
    every pixel of a log image, the point stage no longer sees. Trained on windows as they come, its screw read a
    median of 0.6 % farther behind a flat 70 mm soft-tissue slab (0.26 of full scale) than over air, and 0.1d is
    0.45 % of the distance: the levels its clutter had shown it in training did not make it blind to the level
    (RESULTS, the point stage re-levelled).

    The median is that of every other pixel in each direction, the upper of the two middle values: 0.03 ms a
    256 px window, where ``np.median`` of all its pixels took 1.4 ms (a screw frame reads 15 windows)."""
    sample = window[::2, ::2].ravel()
    k = sample.size // 2
    return (window - np.partition(sample, k)[k]).astype(np.float32, copy=False)


def to_chw(img: np.ndarray) -> np.ndarray:
    """(h, w) or (h, w, 3) to a contiguous (C, h, w) float32 array."""
    return np.ascontiguousarray(img[None] if img.ndim == 2 else img.transpose(2, 0, 1), np.float32)


def zoom_window(image: np.ndarray, kp_src: np.ndarray, img: int, context: float) -> tuple[np.ndarray, np.ndarray]:
    """((C, img, img) float32, A (3, 3)): a second stage's window around the keypoints ``kp_src`` (9, 2) of the
    source ``image`` (:func:`xray6d.model.geometry.zoom_matrix`), and its map from the source image."""
    A = zoom_matrix(kp_src, img, context)
    return to_chw(resample(image, A, (img, img))), A


#: Fraction of training crops placed anywhere in the frame rather than around an object: the network must also see
#: what a whole frame holds besides the object (empty detector, table, letterbox padding) to reject it there.
CROP_ANYWHERE = 0.3


def crop_matrix(kp: np.ndarray, crop: int, rng: np.random.Generator,
                frame_size: tuple[int, int] | None = None) -> np.ndarray:
    """A translation (3, 3) that puts a ``crop`` x ``crop`` window around one of the objects (keypoints (M, 9, 2) in
    the scaled frame), anywhere that keeps the object's box inside, or with probability :data:`CROP_ANYWHERE`
    anywhere over the frame of ``frame_size`` (w, h); whole pixels, so nothing is resampled by it."""
    if frame_size is not None and (len(kp) == 0 or rng.random() < CROP_ANYWHERE):
        x0 = np.round(rng.uniform(0, np.maximum(np.array(frame_size, float) - crop, 0)))
        return np.array([[1, 0, -x0[0]], [0, 1, -x0[1]], [0, 0, 1.0]])
    if len(kp) == 0:
        return np.eye(3)
    pts = kp[rng.integers(len(kp))]
    centre = pts[0]
    half = (pts.max(0) - pts.min(0)) / 2
    jitter = np.maximum(crop / 2 - half - 8, 0)
    x0 = np.round(centre - crop / 2 + rng.uniform(-jitter, jitter))
    return np.array([[1, 0, -x0[0]], [0, 1, -x0[1]], [0, 0, 1.0]])


def prepare(frame: FrameLabel, channels: int, size: tuple[int, int], aug: dict | None = None,
            rng: np.random.Generator | None = None, backgrounds: list[np.ndarray] | None = None,
            image: np.ndarray | None = None, crop_from: int | None = None,
            objects: tuple | None = None, stage: str = "whole", groups: int = 1,
            zoom: tuple[int, float] | None = None, hyp: dict | None = None, fiducials: int = 0,
            axis: bool = False, relevel_window: bool = False) -> Sample:
    """Read, augment (when ``aug`` is given) and letterbox one frame into ``size`` (w, h).

    ``objects``: the dataset's classes (:class:`xray6d.calibration.instrument.ObjectModel`) for targets over the
    poses the view of ``stage`` cannot tell apart (:data:`STAGES`), padded to ``groups``; None: the labeled pose.

    ``zoom`` (size, context): instead of the frame, the zoom-in stage's window around one of its objects
    (:func:`xray6d.model.geometry.zoom_matrix`), jittered in training by ``hyp``'s ``zoom_shift`` and
    ``zoom_scale`` and turned by the augmentation's ``degrees``; ``size`` is then that square.

    ``fiducials`` E: also the true projections of each object's fiducials (``objects`` needed), E a row; with
    ``axis``, for a class with a symmetry axis and no fiducials, the six points of its view that the point stage
    finds instead (:meth:`xray6d.model.axis.AxisProfile.view_points`).

    ``relevel_window``: an X-ray's window returned with its median taken out (:func:`relevel`), after every
    augmentation, as the point stage sees it at inference.

    ``crop_from``: instead of the whole frame, a ``size`` window around an object of the frame letterboxed to
    ``crop_from`` (its long side): the pixel scale inference uses at input size ``crop_from``, on a fraction of the
    pixels. The window is a translation, so K stays exact (``K' = A K``) and the fully convolutional network sees
    at inference, on the whole frame, objects at the scale it learnt.
    """
    img = read_image(frame.image_path, channels) if image is None else image
    h0, w0 = img.shape[:2]
    if (w0, h0) != tuple(frame.image_size):
        raise ConfigError(frame.image_path, "image", f"is {w0}x{h0} but its label says {frame.image_size}")
    kp = np.stack([o.keypoints_px for o in frame.objects]) if frame.objects else np.zeros((0, 9, 2))
    cls = np.array([o.class_id for o in frame.objects], dtype=np.int64)
    xray = channels == 1
    A = np.eye(3)
    if aug is not None:
        rng = rng or np.random.default_rng()
        if backgrounds and frame.mask_path is not None and rng.random() < aug["background"]:
            mask = cv2.imread(str(frame.mask_path), cv2.IMREAD_UNCHANGED)
            if mask is not None and mask.shape[:2] == img.shape[:2]:
                img = replace_background(img, mask, backgrounds[rng.integers(len(backgrounds))], xray)
        if xray and aug["clutter"] > 0 and rng.random() < aug["clutter"]:
            img = clutter(img, rng, kp.reshape(-1, 2))
        img = photometric(img, aug, rng)
        if zoom is None:
            A = random_affine((w0, h0), aug, rng)
    if zoom is not None:
        rng = rng or np.random.default_rng()
        pick = kp[rng.integers(len(kp))] if len(kp) else np.array([[w0 / 2, h0 / 2], [0, 0], [w0, h0]])
        h = hyp or {}
        A = zoom_matrix(pick, zoom[0], zoom[1], rng if aug is not None else None, h.get("zoom_shift", 0.0),
                        h.get("zoom_scale", 0.0), aug["degrees"] if aug else 0.0, aug["shear"] if aug else 0.0)
        size = (zoom[0], zoom[0])
    else:
        L, _ = letterbox_matrix((w0, h0), size if crop_from is None else (crop_from, crop_from))
        A = L @ A
    if crop_from is not None and zoom is None:
        # The frame as inference feeds it: the long side at crop_from, padded to multiples of 32.
        A = crop_matrix(apply_affine_2d(A, kp.reshape(-1, 2)).reshape(-1, 9, 2), size[0],
                        rng or np.random.default_rng(), rect_size((w0, h0), crop_from) if aug is not None else None
                        ) @ A
    out = resample(img, A, size)
    tg = np.repeat(kp[:, None], groups, axis=1)
    if objects is not None:
        for j, o in enumerate(frame.objects):
            v = stage_keypoints(frame.K, o.T_src_from_obj, objects[o.class_id], stage)
            if len(v) > groups:
                raise ValueError(f"class {objects[o.class_id].name} has {len(v)} view poses, {groups} allowed")
            tg[j] = np.concatenate([v, np.repeat(v[:1], groups - len(v), axis=0)])
    tg = apply_affine_2d(A, tg.reshape(-1, 2)).reshape(-1, groups, 9, 2)
    fid = np.full((len(tg), fiducials, 2), np.nan)
    if fiducials and objects is not None:
        from xray6d.calibration.xray import project

        for j, o in enumerate(frame.objects):
            f = objects[o.class_id].fiducials
            prof = axis_profile(objects[o.class_id]) if axis and f is None else None
            if f is not None:
                n = min(len(f.centres_mm), fiducials)
                fid[j, :n] = apply_affine_2d(A, project(frame.K, o.T_src_from_obj, f.centres_mm[:n]))
            elif prof is not None and fiducials >= AXIS_POINTS:
                fid[j, :AXIS_POINTS] = apply_affine_2d(A, prof.view_points(frame.K, o.T_src_from_obj))
    if aug is not None and rng.random() < aug["occlusion"]:
        out = occlude(out, tg[:, 0], xray, rng)
    if relevel_window and xray:
        out = relevel(out)
    # A target whose centroid left the image cannot be assigned to a cell; drop it.
    inside = np.all((tg[:, 0, 0] >= 0) & (tg[:, 0, 0] <= np.array(size) - 1), axis=1) if len(tg) else []
    tg, cls, fid = tg[inside], cls[inside], fid[inside]
    return Sample(to_chw(out), A @ frame.K, tg, cls, A, frame.frame, fid)


class PoseDataset(torch.utils.data.Dataset):
    """Frames of one split as tensors; ``augment`` turns on the paper's pipeline (``aug`` overrides its ranges).

    Inputs are ``img`` x ``img`` (training), or ``size`` (w, h) for the rectangular inputs of evaluation; with
    ``crop`` > 0, ``crop`` x ``crop`` windows around the objects at the scale of input size ``img``
    (:func:`prepare`); with ``zoom`` (size, context), the zoom-in stage's windows. ``objects``: targets over the
    poses the view of ``stage`` cannot tell apart (:func:`prepare`); each row of targets then holds G of them, and
    with ``fiducials`` E the projections of E fiducials after them (:class:`xray6d.model.loss.PoseLoss`); ``axis``:
    those of the point stage's six points for a class of revolution (:func:`prepare`); ``relevel``: X-ray inputs
    with their median taken out (:func:`relevel`), as a re-levelling point stage sees them.
    """

    def __init__(self, frames: list[FrameLabel], channels: int, img: int, augment: bool = False,
                 aug: dict | None = None, backgrounds: list[np.ndarray] | None = None, seed: int = 0,
                 cache: bool = False, size: tuple[int, int] | None = None, crop: int = 0,
                 objects: tuple | None = None, stage: str = "whole", zoom: tuple[int, float] | None = None,
                 hyp: dict | None = None, fiducials: int = 0, axis: bool = False, relevel: bool = False):
        self.frames = frames
        self.relevel = bool(relevel)
        self.fiducials, self.axis = int(fiducials), bool(axis)
        self.objects, self.stage, self.zoom, self.hyp = objects, stage, zoom, hyp
        self.groups = 1 if objects is None else target_count(objects, stage)
        self.channels = channels
        self.crop_from = img if crop else None
        self.size = (crop, crop) if crop else (size or (img, img))
        self.aug = {**DEFAULT_AUG, **(aug or {})} if augment else None
        self.backgrounds = backgrounds
        self.seed = seed
        self.epoch = 0
        self._cache: dict[int, np.ndarray] | None = {} if cache else None

    def __len__(self) -> int:
        return len(self.frames)

    def __getitem__(self, i: int):
        # One generator per (seed, epoch, index): the same draws whatever the worker count or order.
        rng = np.random.default_rng((self.seed, self.epoch, i))
        image = None
        if self._cache is not None:
            if i not in self._cache:
                self._cache[i] = read_image(self.frames[i].image_path, self.channels)
            image = self._cache[i]
        s = prepare(self.frames[i], self.channels, self.size, self.aug, rng, self.backgrounds, image,
                    self.crop_from, self.objects, self.stage, self.groups, self.zoom, self.hyp, self.fiducials,
                    self.axis, self.relevel)
        n, g = len(s.classes), 18 * self.groups
        t = np.zeros((n, 2 + g + 2 * self.fiducials), np.float32)
        t[:, 1] = s.classes
        t[:, 2:2 + g] = s.targets.reshape(n, g)
        t[:, 2 + g:] = s.fiducials.reshape(n, 2 * self.fiducials)
        return torch.from_numpy(s.image), torch.from_numpy(t), torch.from_numpy(s.K), i


def collate(batch):
    """Stack images and K; concatenate targets (T, 2 + 18 G + 2 E) with their image index in column 0."""
    imgs, targets, Ks, idx = zip(*batch)
    for j, t in enumerate(targets):
        t[:, 0] = j
    return torch.stack(imgs), torch.cat(targets), torch.stack(Ks), torch.tensor(idx)
