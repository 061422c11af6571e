"""Refining a pose by registering the instrument's mesh to the X-ray it was seen in (intensity-based 2D/3D
registration).

The network finds an instrument and its image-plane pose from a letterbox a few times smaller than the frame, but
its depth is a small change of scale there: for the 34 mm screw, 0.1d is 0.5 % of its distance from the source, a
fraction of an input pixel. In the source image the same 0.5 % is a pixel along the screw's length and its thread
pitch. So the pose is refined where that is visible: the mesh is projected under the candidate pose with the
DESIGN's X-ray model (exact path lengths, :func:`xray6d.calibration.raster.rasterise`), turned into an image, and the
six pose parameters are fitted to the frame's pixels around the object by robust least squares.

The image model, per pixel of the region (``I`` in [0, 1] as :func:`xray6d.model.data.read_image` gives it, attenuation
dark):

    m = B(x, y) - a * (-ln G_sigma * exp(-k L))        clipped below at 0 (a saturated detector)

``L`` (mm) is the path length through the mesh, ``k`` (1/mm) its attenuation, ``G_sigma`` the detector's blur, ``a``
the stored values per unit of attenuation and ``B`` a quadratic background (the table, soft tissue); in the last,
sharp stage ``B`` adds the frame inpainted under the object's shadow, held fixed, which carries anatomy that crosses
behind the object (a vertebra's edge) across it from its sides. ``a`` and the quadratic enter linearly and are
solved for at every evaluation; ``sigma`` is fitted with the pose, since the apparent width
of a dark object in a log image depends on it. ``k`` stays at a metal's 1/mm: ``a k`` is what the unsaturated
pixels fix, and fitting ``k`` apart from it let the fit trade it against blur and depth over clutter (on the
phantom frames, 0.97 mm median ADD-S with it free against 0.79 mm held). Nothing of the detector needs to be
known.

Two searches come before the least squares, along the directions it cannot find alone: the depth (a scale of the
projection, in 5 % steps from a fifth to 1.5 times the network's depth), and, for an object with a continuous
symmetry, its turn about the axis (every 30 deg), which the network cannot know and a screw's thread shows (the
thread advances a pitch per turn). The depth has two judges, the residual over the region and the share of the
pixels around a candidate's shadow that it leaves unexplained (:meth:`_Problem.shadow_score`); over clutter the
first errs near and the second far, so where they differ both go through the first stage and the fits are
compared on one held background (:func:`_judge`), where a fit whose shadow is faint beside its residual loses;
where no fit's shadow is an object that is there, the network's own depth goes through the first stage too.
A fit that turns the starting rotation by more than :data:`AGAIN_DEG` starts a second registration: its depth
search was made at a rotation that far off.

The time goes to drawing the mesh (the screw's 36k faces, ~10 ms a drawing): the Jacobians are forward differences,
a drawing per pose parameter. Cheaper ones did not pay: the mesh with its vertices merged to 1.5 px took ten
validation frames' median ADD-S from 0.17 to 1.3 mm (the thread is what shows the depth); the depth search sampled
in 2x2 blocks lost two of the phantom frames of ``tests/model/phantom_frames``; Broyden updates between drawn
Jacobians in the last stage saved 15 % and doubled a phantom fit's error (0.65 to 1.19 mm).

Units: poses ``T_src_from_obj`` (4, 4) mm, ``K`` (3, 3) pixels of the source image, meshes in mm in ``obj``.
"""

from __future__ import annotations

import weakref
from dataclasses import dataclass, replace

import cv2
import numpy as np
from scipy.optimize import least_squares

from xray6d.calibration.frames import transform_points
from xray6d.calibration.raster import rasterise
from xray6d.calibration.xray import pixel_rays, project
from xray6d.model.metrics import rotation_error_deg
from xray6d.calibration.rotations import rodrigues_to_matrix

#: Saturated pixels (the detector's floor) carry no shape inside them; they are fitted as "at most the floor".
FLOOR = 1.0 / 255
#: The coarse-to-fine schedule, a first and a last stage: per stage the extra blur (px) on image and model, which
#: widens the basin of the first; whether the blur is fitted too (its effect is in the last pixel of an edge,
#: which the extra blur hides); and the iterations allowed. The last stage's 40 let fits over clutter that start
#: 15-20 deg off finish (on the phantom test, 4 more frames within 0.1d than 15 gave; it stops sooner where it
#: converges).
STAGES = ((2.0, False, 12), (0.0, True, 40))
#: Least squares stops where a step changes the cost by less than FTOL of it or the parameters by less than XTOL
#: (relative): scipy's 1e-8 let fits spend their last iterations on gains of 1e-5 over tens of steps and moves
#: of hundredths of a pixel (10 of the validation set's fits: the same poses, 9 % sooner).
FTOL, XTOL = 1e-5, 1e-4
#: Bounds of the parameters (:class:`_Problem`): the pose is free, sigma within 1/4..4 x sigma0.
LOWER = np.array([-np.inf] * 6 + [-5 * np.log(4)])
UPPER = -LOWER
#: Finite-difference step of the Jacobian, parameter units (:class:`_Problem`).
STEP = 0.3
#: Acceptance: the object's shadow at least SIGNAL x the residual, and a turn under TRUST_DEG from the starting
#: pose (the network's rotation is good where its depth is not); the depth may move over the whole search.
SIGNAL = 10.0
TRUST_DEG = 30.0
#: A fit that turns the starting rotation by more than this, degrees, is registered once more from (:func:`register`).
AGAIN_DEG = 10.0
#: Turns about a continuous symmetry axis tried before the last stage, radians.
AXIS_TURNS = np.radians(np.arange(0, 360, 30))
#: The wide depth search first (log of the depth's ratio to the network's, 5 % steps from 1/5 to 1.5 times it)
#: under this much extra blur (px), then relative scale changes tried before the first stage.
DEPTH_SEARCH = np.linspace(-1.6, 0.4, 41)
WIDE_BLUR = 3.0
SCALE_SEARCH = np.exp(np.linspace(-0.06, 0.06, 5))
#: The last stage's background: the image inpainted under the shadow grown by HOLD_GROW_PX (and 2 px for the
#: blur's reach), with OpenCV's inpainting radius INPAINT_PX (:meth:`_Problem.hold_background`).
HOLD_GROW_PX = 3
INPAINT_PX = 5
#: The depth search's second judge (:meth:`_Problem.shadow_score`): pixels within SCORE_GROW_PX of where a
#: candidate's attenuation exceeds SHADOW_FRACTION of its peak. Depths closer than DEPTH_APART (log) count as one.
SCORE_GROW_PX = 6
SHADOW_FRACTION = 0.05
DEPTH_APART = 0.1


_MESHES: "weakref.WeakKeyDictionary" = weakref.WeakKeyDictionary()  # ObjectModel -> Mesh | None


@dataclass(frozen=True)
class Mesh:
    """A closed instrument mesh: ``vertices`` (V, 3) mm and ``faces`` (F, 3) in ``obj``, and the ``axis`` (3,) of
    its continuous symmetry or None."""

    vertices: np.ndarray
    faces: np.ndarray
    axis: np.ndarray | None = None

    @classmethod
    def of(cls, obj) -> "Mesh | None":
        """The mesh of a class (:class:`xray6d.calibration.instrument.ObjectModel`), made once per object; None
        without faces or when the mesh is not closed, since path lengths through an open surface mean nothing."""
        try:
            return _MESHES[obj]
        except (KeyError, TypeError):
            pass
        mesh = None
        if obj.faces is not None and len(obj.faces) and obj.points_mm is not None:
            import trimesh

            if trimesh.Trimesh(obj.points_mm, obj.faces, process=False).is_watertight:
                mesh = cls(np.asarray(obj.points_mm, np.float64), np.asarray(obj.faces, np.int64),
                           None if obj.symmetry_axis is None else np.asarray(obj.symmetry_axis, np.float64))
        try:
            _MESHES[obj] = mesh
        except TypeError:  # an object that cannot be weakly referenced is measured each time
            pass
        return mesh

    def record(self) -> dict:
        """As a checkpoint's ``objects[k]["mesh"]`` holds it: tensors, which a weights-only load reads. The axis is
        not written: the class's ``symmetry`` beside it is the one record of it."""
        import torch

        return {"vertices_mm": torch.as_tensor(self.vertices, dtype=torch.float32),
                "faces": torch.as_tensor(self.faces, dtype=torch.int32)}

    @classmethod
    def from_record(cls, rec: dict | None) -> "Mesh | None":
        """From a checkpoint's ``objects[k]["mesh"]`` (:meth:`record`), or None."""
        if not rec:
            return None
        axis = rec.get("axis")
        return cls(np.asarray(rec["vertices_mm"], np.float64).reshape(-1, 3),
                   np.asarray(rec["faces"], np.int64).reshape(-1, 3), None if axis is None else np.asarray(axis, float))


@dataclass(frozen=True)
class Registration:
    """What registering found: the refined ``T_src_from_obj`` (4, 4) and whether it is ``accepted`` (else the
    starting pose stands), the robust RMS residual of the fit before and after and the ``signal`` (the model's
    darkest shadow), all fractions of full scale; the fitted blur ``sigma`` (px), the change from the starting
    pose (``moved_deg``, ``moved_mm``) and the model evaluations it took."""

    T_src_from_obj: np.ndarray
    accepted: bool
    residual_before: float
    residual: float
    signal: float
    sigma_px: float
    moved_deg: float
    moved_mm: float
    evaluations: int


class _Problem:
    """The region of one frame, the pose parameterisation around a starting pose, and the image model.

    Parameters ``x`` (7,), scaled so that a unit moves the projection by about a pixel: the centre's image shift
    (du, dv) px, its depth as ``exp(ds / size_px)``, a rotation vector about the centre in ``src`` times the
    object's radius in px, then ``5 ln(sigma / sigma0)``.
    """

    def __init__(self, image: np.ndarray, K: np.ndarray, T0: np.ndarray, mesh: Mesh, k0: float, sigma0: float,
                 grow: float = 1.0):
        self.K = np.asarray(K, np.float64)
        self.T0 = np.asarray(T0, np.float64)
        self.mesh = mesh
        self.k0, self.sigma0 = k0, sigma0
        self.centre_obj = 0.5 * (mesh.vertices.min(0) + mesh.vertices.max(0))
        self.rebase(T0)
        V = transform_points(self.T0, mesh.vertices)
        p = project(self.K, None, V)
        lo, hi = p.min(0), p.max(0)
        self.size_px = float(np.linalg.norm(hi - lo))
        radius_mm = float(np.linalg.norm(mesh.vertices - self.centre_obj, axis=1).max())
        self.radius_px = max(radius_mm * self.K[0, 0] / self.z0, 1.0)
        h, w = image.shape
        # The region holds the object's projection, grown ``grow`` times about its centre (a depth search's
        # nearest candidate), with a margin for the blur and the pose's error.
        lo, hi = self.uv0 - grow * (self.uv0 - lo), self.uv0 + grow * (hi - self.uv0)
        pad = 0.25 * (hi - lo) + 12
        x0, y0 = np.maximum(np.floor(lo - pad), 0).astype(int)
        x1, y1 = np.minimum(np.ceil(hi + pad), [w - 1, h - 1]).astype(int)
        # Nothing to register where the pose puts the object behind the source or off the image.
        self.empty = bool(np.any(V[:, 2] <= 1) or x1 - x0 < 4 or y1 - y0 < 4)
        if self.empty:  # a pixel, so that the rest stays well formed; register() returns before using it
            x0, y0 = min(max(x0, 0), w - 1), min(max(y0, 0), h - 1)
            x1, y1 = x0, y0
        self.x0, self.y0 = int(x0), int(y0)
        self.shape = (int(y1 - y0 + 1), int(x1 - x0 + 1))
        self.image = np.ascontiguousarray(image[y0:y1 + 1, x0:x1 + 1], np.float64)
        self.K_roi = self.K.copy()
        self.K_roi[0, 2] -= x0
        self.K_roi[1, 2] -= y0
        hh, ww = self.shape
        yy, xx = np.mgrid[0:hh, 0:ww]
        xs, ys = (xx.ravel() - ww / 2) / ww, (yy.ravel() - hh / 2) / hh
        self.basis = np.stack([np.ones_like(xs), xs, ys, xs * xs, xs * ys, ys * ys], 1)
        self.free = self.image.ravel() > FLOOR
        self.image_free = self.image.ravel()[self.free]
        # The basis' part of the linear fit's normal equations, the same at every evaluation.
        self.basis_free = self.basis[self.free]
        self.gram = self.basis_free.T @ self.basis_free
        self.extra = 0.0
        self.data = self.image
        self.evaluations = 0
        self.fixed = np.zeros(2)
        self.background: np.ndarray | None = None  # (h*w,) held fixed under the model's shadow, or None
        self.set_target(self.image_free)
        self._last: tuple[np.ndarray, np.ndarray] | None = None  # (x, residual) of the last evaluation
        self._drawn: tuple[np.ndarray, np.ndarray] | None = None  # (pose, transmission (h, w)) last drawn

    def rebase(self, T: np.ndarray) -> None:
        """Parameters from now on relative to ``T`` (4, 4); the region stays."""
        self.T0 = np.asarray(T, np.float64)
        c = self.T0[:3, :3] @ self.centre_obj + self.T0[:3, 3]
        self.uv0, self.z0 = project(self.K, None, c)[0], c[2]

    def pose(self, x: np.ndarray) -> np.ndarray:
        du, dv, ds = x[:3]
        R = rodrigues_to_matrix(x[3:6] / self.radius_px) @ self.T0[:3, :3]
        z = self.z0 * np.exp(ds / self.size_px)
        c = z * pixel_rays(self.K, self.uv0 + np.array([du, dv]))[0]
        T = np.eye(4)
        T[:3, :3] = R
        T[:3, 3] = c - R @ self.centre_obj
        return T

    def set_stage(self, extra: float) -> None:
        """This stage's extra blur of image and model."""
        self.extra = extra
        self.data = cv2.GaussianBlur(self.image, (0, 0), extra) if extra > 0 else self.image

    def hold_background(self, poses: list[np.ndarray]) -> None:
        """From now on the background under the object is the image inpainted under the shadows of ``poses``
        (each (4, 4)), grown by :data:`HOLD_GROW_PX`, plus the quadratic: anatomy that crosses behind the object (a
        vertebra's edge, a process) is carried across it from its sides, where a quadratic over the whole region
        would leave it in the residual and pull the pose towards it. Two poses judged on the shadows of both see
        the same background, with neither's object in it."""
        self.background = None
        self.set_target(self.image_free)
        shadow = np.zeros(self.shape, np.uint8)
        for T in poses:
            shadow |= (self.path_lengths(T) > 0).astype(np.uint8)
        k = 2 * (HOLD_GROW_PX + 2) + 1  # and 2 px for the blur's reach
        shadow = cv2.dilate(shadow, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (k, k)))
        if shadow.mean() > 0.9:  # nothing left around the shadows to carry across them: the quadratic alone
            return
        # On a float image OpenCV's inpainting works in 8-bit units (measured: a [0, 1] ramp comes back 1.45 off
        # as it is, 0.011 scaled), so it is scaled there and back.
        filled = cv2.inpaint((255 * self.image).astype(np.float32), shadow, INPAINT_PX, cv2.INPAINT_TELEA)
        self.background = filled.astype(np.float64).ravel() / 255
        self.set_target(self.image_free - self.background[self.free])

    def set_target(self, target_free: np.ndarray) -> None:
        """What the linear fit explains, (n_free,): the free pixels less any held background."""
        self.target_free = target_free
        self.basis_target = self.basis_free.T @ target_free

    def path_lengths(self, T: np.ndarray) -> np.ndarray:
        """Path lengths (h, w) mm through the mesh at pose ``T`` (4, 4) over the region; 0 off the object."""
        V = self.mesh.vertices @ T[:3, :3].T + T[:3, 3]
        L = np.zeros(self.shape)
        if np.all(V[:, 2] > 1):
            tile = rasterise(V, self.mesh.faces, self.K_roi, (self.shape[1], self.shape[0]))
            if tile is not None:
                tile.paste_into(L)
        return L

    def attenuation(self, x: np.ndarray) -> np.ndarray:
        """-ln of the blurred transmission (h, w) under parameters ``x``."""
        T = self.pose(x)
        self.evaluations += 1
        # The Jacobian's blur column draws the pose of the evaluation before it: the transmission is kept.
        if self._drawn is None or not np.array_equal(self._drawn[0], T):
            self._drawn = (T, np.exp(-self.k0 * self.path_lengths(T)))
        sigma = self.sigma0 * np.exp(x[6] / 5)
        trans = cv2.GaussianBlur(self._drawn[1], (0, 0), sigma)
        return -np.log(np.maximum(trans, 1e-12))

    def model(self, x: np.ndarray) -> np.ndarray:
        """The image model (h*w,) with ``a`` and the background solved for, at this stage's extra blur."""
        return self.image_model(self.attenuation(x))

    def image_model(self, attenuation: np.ndarray) -> np.ndarray:
        """:meth:`model` from the attenuation (h, w) of a pose."""
        P = attenuation.ravel()
        # The linear fit needs unsaturated pixels, where m is not clipped; normal equations (7 unknowns) are 10x
        # faster than an SVD of the region and well conditioned with the basis centred and scaled. Only the
        # shadow's row and column change between evaluations.
        Pf = P[self.free]
        n = self.gram.shape[0] + 1
        G = np.empty((n, n))
        G[1:, 1:] = self.gram
        G[0, 0] = Pf @ Pf
        G[0, 1:] = G[1:, 0] = -(Pf @ self.basis_free)
        rhs = np.r_[-(Pf @ self.target_free), self.basis_target]
        coef = np.linalg.solve(G + 1e-9 * np.eye(n), rhs)
        self.contrast, self.peak = float(coef[0]), float(P.max())
        m = self.basis @ coef[1:] - coef[0] * P
        if self.background is not None:
            m = m + self.background
        m = np.maximum(m, 0.0).reshape(self.shape)
        if self.extra > 0:
            m = cv2.GaussianBlur(m, (0, 0), self.extra)
        return m.ravel()

    def shadow_score(self, attenuation: np.ndarray) -> float:
        """How much of the image around a shadow the shadow leaves unexplained, 0..1: the residual sum of squares
        of shadow and quadratic over that of the quadratic alone, on the free pixels within :data:`SCORE_GROW_PX`
        of the shadow (``attenuation`` (h, w) of a pose, blurred here by this stage's extra blur). Unlike the
        residual over the region it does not reward laying a large shadow over dark clutter; 1 for a shadow that
        would have to be brighter than its surround."""
        P = cv2.GaussianBlur(attenuation, (0, 0), self.extra) if self.extra > 0 else attenuation
        P = P.ravel()
        if P.max() <= 0:
            return 1.0
        k = 2 * SCORE_GROW_PX + 1
        near = cv2.dilate((P > SHADOW_FRACTION * P.max()).reshape(self.shape).astype(np.uint8),
                          cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (k, k))).ravel().astype(bool) & self.free
        if near.sum() < 2 * self.basis.shape[1]:
            return 1.0
        y, B = self.data.ravel()[near], self.basis[near]
        ss0 = np.sum((y - B @ np.linalg.lstsq(B, y, rcond=None)[0]) ** 2)
        M = np.concatenate([-P[near, None], B], 1)
        coef = np.linalg.lstsq(M, y, rcond=None)[0]
        ss1 = np.sum((y - M @ coef) ** 2)
        return float(ss1 / ss0) if coef[0] > 0 and ss0 > 0 else 1.0

    def judge(self, poses: list[np.ndarray], x: np.ndarray, f_scale: float) -> tuple[list[float], list[float]]:
        """Robust RMS residuals (:func:`_rms`) of ``poses`` (each (4, 4)) at parameters ``x`` (7,) relative to each,
        on one image model: the background held under all their shadows, so that none is judged over another's
        object; and each one's signal, its darkest shadow (:attr:`contrast` times :attr:`peak`), fractions of full
        scale. Leaves the problem based at the last pose."""
        self.hold_background(poses)
        residuals, signals = [], []
        for T in poses:
            self.rebase(T)
            residuals.append(_rms(self.residual(x), f_scale))
            signals.append(self.contrast * self.peak)
        return residuals, signals

    def residual(self, x: np.ndarray) -> np.ndarray:
        r = self.model(x) - self.data.ravel()
        self._last = (x.copy(), r)
        return r

    def full(self, v: np.ndarray) -> np.ndarray:
        """All 7 parameters from the fitted ones, the rest held at :attr:`fixed`."""
        return np.concatenate([v, self.fixed])

    def jacobian(self, x: np.ndarray, n: int = 7) -> np.ndarray:
        """(h*w, n): forward differences in the first ``n`` parameters, with a fixed step of :data:`STEP`
        parameter units (about a third of a pixel)."""
        last = self._last
        r0 = last[1] if last is not None and np.array_equal(last[0], x) else self.residual(x)
        J = np.empty((r0.size, n))
        for i in range(n):
            xi = x.copy()
            xi[i] += STEP
            J[:, i] = (self.model(xi) - self.data.ravel() - r0) / STEP
        return J


def _turn(axis: np.ndarray, angle: float, centre: np.ndarray) -> np.ndarray:
    """(4, 4) in ``obj``: a turn by ``angle`` radians about ``axis`` (3,) through ``centre`` (3,)."""
    M = np.eye(4)
    M[:3, :3] = rodrigues_to_matrix(np.asarray(axis, np.float64) / np.linalg.norm(axis) * angle)
    M[:3, 3] = centre - M[:3, :3] @ centre
    return M


def _rms(r: np.ndarray, f_scale: float) -> float:
    """The RMS of residuals under the soft-L1 loss (what least_squares minimises), in the residuals' units."""
    z = (r / f_scale) ** 2
    return float(f_scale * np.sqrt(np.mean(2 * (np.sqrt(1 + z) - 1))))


def _fit(prob: _Problem, x: np.ndarray, stage: int, f_scale: float) -> np.ndarray:
    """One stage of :data:`STAGES` from parameters ``x`` (7,): robust least squares, the blur fitted or held."""
    extra, free, nfev = STAGES[stage]
    prob.set_stage(extra)
    n = 7 if free else 6
    prob.fixed = x[n:].copy()
    fit = least_squares(lambda v: prob.residual(prob.full(v)), x[:n],
                        jac=lambda v: prob.jacobian(prob.full(v), len(v)), method="trf", loss="soft_l1",
                        f_scale=f_scale, max_nfev=nfev, bounds=(LOWER[:n], UPPER[:n]), ftol=FTOL, xtol=XTOL)
    return prob.full(fit.x)


def _coarse(prob: _Problem, f_scale: float) -> np.ndarray:
    """The relative scale search and the first, blurred stage from ``prob``'s starting pose: parameters (7,)."""
    prob.set_stage(STAGES[0][0])
    x = np.zeros(7)
    costs = []
    for s in SCALE_SEARCH:
        x[2] = np.log(s) * prob.size_px
        costs.append(_rms(prob.residual(x), f_scale))
    x[2] = np.log(SCALE_SEARCH[int(np.argmin(costs))]) * prob.size_px
    return _fit(prob, x, 0, f_scale)


def _judge(poses: list[np.ndarray], image: np.ndarray, K: np.ndarray, mesh: Mesh, k0: float, sigma0: float,
           f_scale: float) -> tuple[int, bool]:
    """Which of ``poses`` (each (4, 4)) explains the image best, on one image model: a region around the nearest,
    the background held under all their shadows, blur ``sigma0`` and the first stage's extra blur (the poses come
    from it). The lowest robust residual among the poses whose shadow is an object that is there (its signal at
    least :data:`SIGNAL` x the residual, as acceptance asks), and True; where none is, among all, and False."""
    prob = _Problem(image, K, min(poses, key=lambda T: T[2, 3]), mesh, k0, sigma0)
    prob.set_stage(STAGES[0][0])
    residuals, signals = prob.judge(poses, np.zeros(7), f_scale)
    # Over dark anatomy a near pose's large shadow, fitted pale, can explain more of the region than the object's
    # own small dark one (on the phantom, 17 of 18 frames lost from good starts were lost to it); acceptance would
    # reject it.
    there = [i for i, (r, s) in enumerate(zip(residuals, signals)) if s > SIGNAL * r]
    return min(there or range(len(poses)), key=residuals.__getitem__), bool(there)


def shadow_residual(image: np.ndarray, K: np.ndarray, T: np.ndarray, mesh: Mesh, k0: float = 1.0,
                    sigma0: float = 0.7, f_scale: float = 0.02) -> float:
    """How well ``mesh`` at pose ``T`` (4, 4) explains ``image`` (h, w) around its projection: the robust RMS
    residual (fraction of full scale) of the image model, its contrast and quadratic background solved for, the
    blur ``sigma0`` (px) held; inf where the pose puts the object behind the source or off the image. What
    registration minimises, without the fit: a judge among poses found otherwise (:mod:`xray6d.model.fiducials`)."""
    prob = _Problem(image, K, T, mesh, k0, sigma0)
    if prob.empty:
        return float("inf")
    prob.set_stage(0.0)
    return _rms(prob.residual(np.zeros(7)), f_scale)


def register(image: np.ndarray, K: np.ndarray, T0: np.ndarray, mesh: Mesh, k0: float = 1.0, sigma0: float = 0.7,
             f_scale: float = 0.02) -> Registration:
    """Refine ``T0`` (4, 4) by registering ``mesh`` to ``image`` (h, w) float32 with intrinsics ``K`` (3, 3).

    ``k0`` (1/mm) is the attenuation and ``sigma0`` (px) starts the blur; ``f_scale`` is the residual (fraction of full
    scale) beyond which a pixel counts less, as clutter behind the instrument does. Raises ValueError for an
    image that is not (h, w).

    Where the fit is accepted and has turned ``T0``'s rotation by more than :data:`AGAIN_DEG`, the registration
    runs once more from it; the second fit is kept where it is accepted against the first and stays within
    :data:`TRUST_DEG` of ``T0``. ``residual_before`` is then ``T0``'s as the first fit was judged against it.
    """
    if image.ndim != 2:
        raise ValueError(f"registration needs a grey X-ray (h, w); got shape {image.shape}")
    T0 = np.asarray(T0, np.float64)
    first = _register_once(image, K, T0, mesh, k0, sigma0, f_scale)
    if not (first.accepted and first.moved_deg > AGAIN_DEG):
        return first
    # The depth was searched at the starting rotation, and from that far off the network's depth is off too (PnP
    # on keypoints pulled together): the fit can turn the rotation right and leave the depth where that search
    # put it.
    again = _register_once(image, K, first.T_src_from_obj, mesh, k0, sigma0, f_scale)
    evaluations = first.evaluations + again.evaluations
    T = again.T_src_from_obj
    moved_deg = rotation_error_deg(T0[:3, :3], T[:3, :3], mesh.axis)
    if not again.accepted or moved_deg >= TRUST_DEG:
        return replace(first, evaluations=evaluations)
    return replace(again, residual_before=first.residual_before, moved_deg=moved_deg,
                   moved_mm=float(np.linalg.norm(T[:3, 3] - T0[:3, 3])), evaluations=evaluations)


def _register_once(image: np.ndarray, K: np.ndarray, T0: np.ndarray, mesh: Mesh, k0: float, sigma0: float,
                   f_scale: float) -> Registration:
    """One registration from ``T0``: the depth search, the first stage, the turn about the axis, the last stage and
    acceptance (:func:`register`)."""
    axis = mesh.axis
    # Depth first, over a wide range: it is the one direction the network leaves far off (PnP on keypoints pulled
    # together puts the screw up to 4x too far), and the least-squares basin along it is narrow (a long thin
    # object's ends must overlap). The coarse search looks at a region that holds the nearest candidate.
    wide = _Problem(image, K, T0, mesh, k0, sigma0, grow=float(np.exp(-DEPTH_SEARCH[0])))
    if wide.empty:
        return Registration(np.asarray(T0, np.float64), False, np.nan, np.nan, 0.0, sigma0, 0.0, 0.0, 0)
    wide.set_stage(WIDE_BLUR)
    x = np.zeros(7)
    costs, scores = [], []
    for ld in DEPTH_SEARCH:
        x[2] = ld * wide.size_px
        P = wide.attenuation(x)
        costs.append(_rms(wide.image_model(P) - wide.data.ravel(), f_scale))
        scores.append(wide.shadow_score(P))
    # Over air the two judges agree. Over clutter the region's residual favours a near candidate whose large
    # shadow explains dark anatomy, and the shadow's own score a far one that covers only the object's darkest
    # part: each is taken through the first stage, and the fits are judged on one image model.
    picks = [DEPTH_SEARCH[int(np.argmin(costs))]]
    other = DEPTH_SEARCH[int(np.argmin(scores))]
    if abs(other - picks[0]) > DEPTH_APART:
        picks.append(other)
    fits: list[tuple[_Problem, np.ndarray]] = []  # each (problem, its first-stage parameters); each counts its own

    def first_stage(ld: float) -> None:
        start = np.zeros(7)
        start[2] = ld * wide.size_px
        prob = _Problem(image, K, wide.pose(start), mesh, k0, sigma0)
        if not prob.empty:
            fits.append((prob, _coarse(prob, f_scale)))

    def judge() -> tuple[int, bool]:
        return _judge([p.pose(v) for p, v in fits], image, K, mesh, k0, sigma0, f_scale) if fits else (0, False)

    for ld in picks:
        first_stage(ld)
    (pick, there), judged = judge(), len(fits)
    if not there and all(abs(ld) > DEPTH_APART for ld in picks):
        # Where both judges are drawn to clutter (two near picks over a dark spine), the network's own depth,
        # which is off by tens of percent there and not by the search's factors, is taken through the first stage
        # too.
        first_stage(0.0)
        (pick, there), judged = judge(), judged + len(fits)
    if not fits:
        return Registration(np.asarray(T0, np.float64), False, np.nan, np.nan, 0.0, sigma0, 0.0, 0.0,
                            wide.evaluations)
    prob, x = fits[pick]
    # Near the object now: what lies behind it can be told from it (a spin about the axis leaves the outline, and
    # so this, alone).
    prob.set_stage(STAGES[-1][0])
    prob.rebase(prob.pose(x))
    x[:6] = 0
    prob.hold_background([prob.T0])
    if axis is not None:
        # The turn about a symmetry axis that the network cannot know shows only in detail the coarse stages
        # blur away (a screw's thread advances a pitch per turn): try a full turn before the last stage.
        base = prob.T0
        costs = []
        for a in AXIS_TURNS:
            prob.rebase(base @ _turn(axis, a, prob.centre_obj))
            costs.append(_rms(prob.residual(x), f_scale))
        prob.rebase(base @ _turn(axis, AXIS_TURNS[int(np.argmin(costs))], prob.centre_obj))
    x = _fit(prob, x, len(STAGES) - 1, f_scale)
    T = prob.pose(x)
    # The fit and the starting pose judged on one image model: the background held under both shadows, the
    # fitted blur. Held under the fit's alone, the start would be drawn over an object still in the background.
    (before, after), (_, signal) = prob.judge([T0, T], np.r_[np.zeros(6), x[6]], f_scale)
    moved_deg = rotation_error_deg(T0[:3, :3], T[:3, :3], axis)  # the spin about a symmetry axis is free
    # Kept only if it explains the pixels better, by an object that is there (its shadow well above the residual),
    # near where the network saw it: elsewhere the fit has followed clutter or noise.
    accepted = bool(after < before and signal > SIGNAL * after and moved_deg < TRUST_DEG)
    return Registration(T, accepted, before, after, signal, prob.sigma0 * np.exp(x[6] / 5), moved_deg,
                        float(np.linalg.norm(T[:3, 3] - T0[:3, 3])),
                        wide.evaluations + judged + sum(p.evaluations for p, _ in fits))
