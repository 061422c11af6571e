"""Optical frames from the detector camera: the printed ChArUco board on the table, instruments and calibration
targets (circle plate, dome) on it.

Each output pixel is traced back through the camera's exact distortion model (the cached ray map of
:class:`xray6d.calibration.camera.CameraModel`) onto the board plane and samples the printed board there, so the board
appears exactly where the geometry says. Instruments are rasterised in the undistorted pinhole view and resampled
through the same ray map. Then exposure, vignetting, ambient light, lens blur and sensor noise (``OpticalKnobs``).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from xray6d.calibration.camera import CameraModel
from xray6d.calibration.charuco import BoardSpec
from xray6d.calibration.frames import Pose
from xray6d.calibration.targets import CirclePlate, Dome, Target
from xray6d.hardware.sim.board import BoardSurface
from xray6d.hardware.sim.knobs import OpticalKnobs
from xray6d.hardware.sim.noise import gaussian
from xray6d.calibration.raster import rasterise
from xray6d.hardware.sim.xray import Body

#: Board texture resolution; the texture is low-passed to about the camera's sampling so that bilinear lookups
#: do not alias the marker edges.
BOARD_PX_PER_MM = 8.0


@dataclass
class OpticalRenderer:
    camera: CameraModel
    board: BoardSpec
    knobs: OpticalKnobs
    surface: BoardSurface | None = None  # print scale and bulge of the physical board; None: flat and to scale
    _texture: np.ndarray = field(init=False, repr=False)
    _pinhole_map: np.ndarray = field(init=False, repr=False)
    _vignette: np.ndarray = field(init=False, repr=False)
    _targets: dict = field(init=False, repr=False, default_factory=dict)

    def __post_init__(self):
        k = self.knobs
        printed = self.board.render(BOARD_PX_PER_MM).astype(np.float32) / 255.0
        tex = k.ink_black + (k.paper_white - k.ink_black) * printed
        self._texture = cv2.GaussianBlur(tex, (0, 0), 1.2).astype(np.float32)
        rays = self.camera.ray_map()
        K = self.camera.K
        self._pinhole_map = np.stack([rays[..., 0] * K[0, 0] + K[0, 2], rays[..., 1] * K[1, 1] + K[1, 2]],
                                     axis=-1).astype(np.float32)
        w, h = self.camera.image_size
        yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
        r2 = ((xx - (w - 1) / 2) ** 2 + (yy - (h - 1) / 2) ** 2) / (((w - 1) / 2) ** 2 + ((h - 1) / 2) ** 2)
        self._vignette = (k.exposure * (1.0 - k.vignetting * r2)).astype(np.float32)

    def _plane_lookup(self, T_cam_from_plane: Pose, A: np.ndarray, rays: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Texture coordinates (h, w, 2) where each ray meets the plane z = 0 of ``T_cam_from_plane``, and whether
        it meets it in front of the camera (h, w) bool. ``A`` maps plane mm (x, y, 1) to texture pixels."""
        R, t = T_cam_from_plane.R, T_cam_from_plane.t
        M = np.column_stack([R[:, 0], R[:, 1], t])  # plane (X, Y, 1) -> homogeneous normalised camera coords
        H = A @ np.linalg.inv(M)
        h, w = rays.shape[:2]
        tex_xy = cv2.perspectiveTransform(rays.reshape(-1, 1, 2), H).reshape(h, w, 2)
        # Rays that never reach the plane map to spurious texture points. The homogeneous w is linear in the ray,
        # so its minimum over the image lies on the image border: check there before paying for a full mask.
        Hi = np.linalg.inv(M)[2]
        border = np.concatenate([rays[0], rays[-1], rays[:, 0], rays[:, -1]])
        if (border @ Hi[:2] + Hi[2]).min() <= 0:
            front = rays[..., 0] * Hi[0] + rays[..., 1] * Hi[1] + Hi[2] > 0
        else:
            front = np.ones((h, w), bool)
        return tex_xy, front

    def _surface_lookup(self, T_cam_from_board: Pose, surf: BoardSurface) -> tuple[np.ndarray, np.ndarray]:
        """Texture coordinates (h, w, 2) where each ray meets the physical board (printed at ``surf.print_scale_xy``,
        bulging by ``surf.height``), and whether it meets it in front of the camera. The ray is intersected with the
        plane z = -h at the height found at the previous hit; three rounds converge to ~1e-4 mm for a bulge of
        0.5 mm over the default 400 mm wavelength. float32 throughout: 1e-5 mm at the board's size."""
        R, t = T_cam_from_board.R, T_cam_from_board.t
        rays = self.camera.ray_map()
        u, v = rays[..., 0], rays[..., 1]
        # R^T (u, v, 1) per pixel: the ray direction in the board frame; the camera centre is at -o there
        ax, ay, az = (np.float32(R[0, k]) * u + np.float32(R[1, k]) * v + np.float32(R[2, k]) for k in range(3))
        ox, oy, oz = (np.float32(c) for c in R.T @ t)
        with np.errstate(divide="ignore"):
            inv_az = np.float32(1.0) / az
        z = np.float32(0.0)
        for _ in range(1 if surf.flat else 3):
            lam = (z + oz) * inv_az
            x, y = lam * ax - ox, lam * ay - oy
            if not surf.flat:
                z = -surf.height_lookup(x, y)
        # physical mm -> nominal mm of the print (per axis) -> texel
        sx, sy = (np.float32(BOARD_PX_PER_MM / s) for s in surf.print_scale_xy)
        front = np.isfinite(lam) & (lam > 0)
        tex_xy = np.stack([x * sx - np.float32(0.5), y * sy - np.float32(0.5)], -1)
        tex_xy[~front] = -1e6
        return tex_xy, front

    def _board_view(self, T_cam_from_board: Pose) -> np.ndarray:
        """Scene brightness (h, w) float32: the board where rays meet it, the table elsewhere."""
        s = BOARD_PX_PER_MM
        A = np.array([[s, 0, -0.5], [0, s, -0.5], [0, 0, 1.0]])  # board mm -> texture pixel (centres at integers)
        surf = self.surface
        if surf is None or (surf.flat and surf.print_scale_xy == (1.0, 1.0)):
            tex_xy, front = self._plane_lookup(T_cam_from_board, A, self.camera.ray_map())
        else:
            tex_xy, front = self._surface_lookup(T_cam_from_board, surf)
        view = cv2.remap(self._texture, tex_xy[..., 0], tex_xy[..., 1], cv2.INTER_LINEAR,
                         borderMode=cv2.BORDER_CONSTANT, borderValue=float(self.knobs.table_gray))
        view[~front] = self.knobs.table_gray
        return view

    def _plate_texture(self, plate: CirclePlate) -> tuple[np.ndarray, np.ndarray]:
        """(brightness texture, A: plate mm -> texel) of a circle plate, printed like the board; cached."""
        key = ("plate", plate.spec)
        if key not in self._targets:
            k, s = self.knobs, BOARD_PX_PER_MM
            tex = k.ink_black + (k.paper_white - k.ink_black) * plate.texture(s)
            x0, y0, _, _ = plate.extent_mm
            A = np.array([[s, 0, -0.5 - x0 * s], [0, s, -0.5 - y0 * s], [0, 0, 1.0]])
            self._targets[key] = (cv2.GaussianBlur(tex, (0, 0), 1.2).astype(np.float32), A)
        return self._targets[key]

    def _paint_plate(self, view: np.ndarray, T_cam_from_plate: Pose, plate: CirclePlate) -> None:
        """Composite a circle plate over ``view`` in place; its edges are antialiased through a coverage map."""
        tex, A = self._plate_texture(plate)
        tex_xy, front = self._plane_lookup(T_cam_from_plate, A, self.camera.ray_map())
        ones = np.ones_like(tex)
        cover = cv2.remap(ones, tex_xy[..., 0], tex_xy[..., 1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
                          borderValue=0.0) * front
        plate_view = cv2.remap(tex, tex_xy[..., 0], tex_xy[..., 1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        view += cover * (plate_view - view)

    def _paint_dome(self, view: np.ndarray, T_cam_from_dome: Pose, dome: Dome) -> None:
        """Ray-cast the dome analytically: black foam where a pixel's ray meets the cap, the white cylinder end
        where the hit lies within a cylinder's radius of its axis. Edges get area coverage from the pixel's
        footprint, so the ends' image centroids are unbiased."""
        g, spec = dome.geometry, dome.spec
        Rs = spec.sphere_radius_mm
        T = T_cam_from_dome.matrix
        # Pixel box of the dome: project a hull of sample points on its surface (with distortion).
        phi = np.linspace(0, 2 * np.pi, 48, endpoint=False)
        pol = np.linspace(0, np.arccos((Rs - spec.height_mm) / Rs), 8)
        pts = g.centre + Rs * np.stack([np.outer(np.sin(pol), np.cos(phi)), np.outer(np.sin(pol), np.sin(phi)),
                                        np.outer(np.cos(pol), np.ones_like(phi))], -1).reshape(-1, 3)
        pc = pts @ T[:3, :3].T + T[:3, 3]
        if np.any(pc[:, 2] <= 1.0):
            return
        uv = self.camera.project(pc)
        w, h = self.camera.image_size
        x0, y0 = np.clip(np.floor(uv.min(0)).astype(int) - 3, 0, [w - 1, h - 1])
        x1, y1 = np.clip(np.ceil(uv.max(0)).astype(int) + 3, 0, [w - 1, h - 1])
        if x1 <= x0 or y1 <= y0:
            return
        rays = self.camera.ray_map()[y0:y1 + 1, x0:x1 + 1].astype(np.float64)
        d_cam = np.concatenate([rays, np.ones(rays.shape[:2] + (1,))], -1)
        d_cam /= np.linalg.norm(d_cam, axis=-1, keepdims=True)
        R_dc = T[:3, :3].T  # dome from cam
        o = -R_dc @ T[:3, 3]
        d = d_cam @ R_dc.T
        oc = o - g.centre
        b = d @ oc
        c = oc @ oc - Rs ** 2
        perp2 = np.maximum(oc @ oc - b ** 2, 0.0)  # squared distance of each ray from the sphere's centre
        tt = -b - np.sqrt(np.maximum(b ** 2 - c, 0.0))
        p = o + tt[..., None] * d
        f = 0.5 * (self.camera.K[0, 0] + self.camera.K[1, 1])
        footprint = np.maximum(tt, 1.0) / f  # mm per pixel at the hit
        inside_z = p[..., 2] >= 0.0
        cover = np.clip((Rs - np.sqrt(perp2)) / footprint + 0.5, 0, 1) * inside_z
        if not cover.any():
            return
        q = p - g.centre
        cos_inc = np.abs(np.einsum("...i,...i->...", d, q)) / Rs
        fp_surf = footprint / np.maximum(cos_inc, 0.2)
        end = np.zeros_like(cover)
        for axis in g.axes:
            along = q @ axis
            rad = np.sqrt(np.maximum((q * q).sum(-1) - along ** 2, 0.0))
            end = np.maximum(end, np.clip((g.radius_mm - rad) / fp_surf + 0.5, 0, 1) * (along > 0))
        bright = spec.foam_gray + (spec.end_gray - spec.foam_gray) * end
        region = view[y0:y1 + 1, x0:x1 + 1]
        region += (cover * (bright - region)).astype(np.float32)

    def _paint_body(self, view: np.ndarray, T_cam_from_body: Pose, body: Body, gray: float, opacity: float) -> None:
        """Composite one closed mesh over ``view`` in place (pinhole rasterisation, resampled through distortion)."""
        pts = T_cam_from_body @ body.vertices
        if np.any(pts[:, 2] <= 1.0):
            return  # touching or behind the lens: not in a camera's view
        w, h = self.camera.image_size
        # Rasterise on a pinhole canvas around the body's own projection (it may lie outside the frame's pinhole
        # rectangle: barrel distortion lets the frame see beyond it).
        uv = pts @ self.camera.K.T
        uv = uv[:, :2] / uv[:, 2:3]
        lo = np.floor(uv.min(axis=0)).astype(int) - 2
        hi = np.ceil(uv.max(axis=0)).astype(int) + 2
        shift = np.array([[1, 0, -lo[0]], [0, 1, -lo[1]], [0, 0, 1.0]])
        size = (int(hi[0] - lo[0] + 1), int(hi[1] - lo[1] + 1))
        tile = rasterise(pts, body.faces, shift @ self.camera.K, size)
        if tile is None:
            return
        thickness = np.zeros((size[1], size[0]), dtype=np.float32)
        tile.paste_into(thickness)
        # Distorted pixels whose rays can hit the tile: bbox of its outline projected with distortion.
        corners = np.array([[0, 0], [size[0] - 1, 0], [0, size[1] - 1], [size[0] - 1, size[1] - 1]], float) + lo
        Kinv = np.linalg.inv(self.camera.K)
        edge = np.concatenate([np.linspace(corners[a], corners[b], 16) for a, b in ((0, 1), (1, 3), (3, 2), (2, 0))])
        xy = np.c_[edge, np.ones(len(edge))] @ Kinv.T
        uvd = self.camera.project(xy)
        x0, y0 = np.clip(np.floor(uvd.min(axis=0)).astype(int) - 2, 0, [w - 1, h - 1])
        x1, y1 = np.clip(np.ceil(uvd.max(axis=0)).astype(int) + 2, 0, [w - 1, h - 1])
        if x1 <= x0 or y1 <= y0:
            return
        m = self._pinhole_map[y0:y1 + 1, x0:x1 + 1]
        L = cv2.remap(thickness, m[..., 0] - np.float32(lo[0]), m[..., 1] - np.float32(lo[1]), cv2.INTER_LINEAR,
                      borderMode=cv2.BORDER_CONSTANT, borderValue=0.0)
        # Thin edges let the board show through; a few mm of material reaches the stated opacity.
        alpha = opacity * (1.0 - np.exp(-L / 1.5))
        region = view[y0:y1 + 1, x0:x1 + 1]
        region += alpha * (gray - region)

    def render(self, T_cam_from_board: Pose, bodies: list[tuple[Pose, Body, float, float]],
               rng: np.random.Generator, targets: list[tuple[Pose, Target]] = ()) -> np.ndarray:
        """One grayscale frame (height, width) uint8.

        ``bodies``: (``T_cam_from_body``, body, gray level 0..255, opacity 0..1) for each instrument part;
        ``targets``: (``T_cam_from_target``, target) for each calibration target.
        """
        k = self.knobs
        view = self._board_view(T_cam_from_board)
        for T_cam_from_target, target in targets:
            if isinstance(target, CirclePlate):
                self._paint_plate(view, T_cam_from_target, target)
            else:
                self._paint_dome(view, T_cam_from_target, target)
        for T_cam_from_body, body, gray, opacity in bodies:
            self._paint_body(view, T_cam_from_body, body, gray, opacity)
        img = view * self._vignette + 255.0 * k.ambient
        if k.blur_sigma_px > 0:
            img = cv2.GaussianBlur(img, (0, 0), k.blur_sigma_px)
        if k.noise_sigma > 0:
            img += gaussian(rng, img.shape, k.noise_sigma)  # the frame's own generator (hardware/sim/noise.py)
        img += 0.5
        np.clip(img, 0, 255, out=img)
        return img.astype(np.uint8)
