"""Calibration targets (``fixtures/targets/*.yaml``): the circle plate for the camera and the dome for the
camera-to-detector link, with their geometry in their own frame (DESIGN §1, §5).

- **Circle plate** (``kind: circle_plate``): black circles printed on a white plate in OpenCV's asymmetric grid.
  Its frame (``obj`` when a plan places it) has the origin at the first circle's centre, x along a row, y across the
  rows, z into the plate, mm: circle ``(i, j)`` (row ``i``, column ``j``) sits at ``((2j + i % 2) * pitch, i * pitch,
  0)``, the order ``cv2.findCirclesGrid(..., CALIB_CB_ASYMMETRIC_GRID)`` returns with pattern size ``(cols, rows)``.
- **Dome** (``kind: dome``): a spherical cap of black foam on a flat base, with white plastic cylinders set radially
  into it, their outer ends flush with the sphere. Its frame has the origin at the centre of the base disc and z up
  through the apex, mm. The cylinders' layout gives every pair of outer ends a distinct distance, so the ends can be
  matched to views without being told which is which.

A plan places either by ``T_board_from_obj`` like an instrument.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from typing import Literal

import numpy as np
import trimesh
from pydantic import Field, model_validator

from xray6d.config import Strict, parse_model, read_yaml
from xray6d.errors import ConfigError
from xray6d.calibration.instrument import InstrumentModel, load_instrument

TARGET_KINDS = ("circle_plate", "dome")


class CirclePlateSpec(Strict):
    """An asymmetric circle grid; lengths in mm."""

    name: str
    kind: Literal["circle_plate"]
    rows: int = Field(ge=3, le=64, description="rows of circles (the pattern's height)")
    cols: int = Field(ge=2, le=64, description="circles per row")
    pitch_mm: float = Field(gt=0, le=200, description="OpenCV's square size: row spacing; circles of a row are 2x apart")
    diameter_mm: float = Field(gt=0)
    margin_mm: float = Field(default=15.0, ge=0, description="white border around the outermost circle edges")

    @model_validator(mode="after")
    def _separated(self) -> "CirclePlateSpec":
        nearest = self.pitch_mm * np.sqrt(2.0)
        if self.diameter_mm > 0.7 * nearest:
            raise ValueError(f"diameter_mm ({self.diameter_mm}) must be at most 0.7 x the nearest-neighbour distance "
                             f"({nearest:.2f} mm), or the blob detector merges circles")
        return self


class DomeSpec(Strict):
    """A foam dome with radial plastic cylinders. Lengths in mm, angles in degrees, attenuation in 1/mm."""

    name: str
    kind: Literal["dome"]
    sphere_radius_mm: float = Field(gt=0)
    height_mm: float = Field(gt=0, description="apex above the base plane")
    cylinder_diameter_mm: float = Field(gt=0)
    cylinder_length_mm: float = Field(gt=0)
    foam_hu: float = Field(default=-960, ge=-1000, le=3000, description="CT number of the foam")
    plastic_hu: float = Field(default=120, ge=-1000, le=3000, description="CT number of the cylinders (PMMA)")
    foam_mu_per_mm: float = Field(default=0.0008, ge=0, le=100)
    plastic_mu_per_mm: float = Field(default=0.024, ge=0, le=100)
    foam_gray: float = Field(default=18, ge=0, le=255, description="foam brightness in the optical camera")
    end_gray: float = Field(default=235, ge=0, le=255, description="brightness of the cylinder ends")
    cylinders: list[tuple[float, float]] = Field(min_length=4, description="[polar, azimuth] of each axis, deg")

    @model_validator(mode="after")
    def _geometry(self) -> "DomeSpec":
        R, h = self.sphere_radius_mm, self.height_mm
        if h > R:
            raise ValueError(f"height_mm ({h}) must not exceed sphere_radius_mm ({R}): a cap, not more than a sphere")
        if self.cylinder_length_mm >= R:
            raise ValueError("cylinder_length_mm must be shorter than the sphere radius")
        geo = DomeGeometry.from_spec(self)
        r = self.cylinder_diameter_mm / 2
        for i, (polar, _) in enumerate(self.cylinders):
            a = np.radians(polar)
            inner_z = geo.centre[2] + (R - self.cylinder_length_mm) * np.cos(a) - r * np.sin(a)
            if inner_z <= 0:
                raise ValueError(f"cylinders.{i}: polar {polar} deg puts the cylinder's inner end through the base")
        d = geo.pair_distances()
        if d.min() < 3 * self.cylinder_diameter_mm:
            raise ValueError(f"two cylinder ends are only {d.min():.2f} mm apart; keep them >= 3 diameters apart")
        gaps = np.diff(np.sort(d))
        if gaps.min() < 0.25:
            raise ValueError(f"two pairs of cylinder ends have distances within {gaps.min():.3f} mm of each other; "
                             "the layout must make every pairwise distance distinct (>= 0.25 mm apart)")
        return self


@dataclass(frozen=True)
class DomeGeometry:
    """The dome's cylinders in the dome frame: ``ends`` (N, 3) outer end centres on the sphere, ``axes`` (N, 3) unit
    outward directions, ``centre`` (3,) the sphere's centre (below the base plane)."""

    centre: np.ndarray
    axes: np.ndarray
    ends: np.ndarray
    radius_mm: float
    length_mm: float
    sphere_radius_mm: float

    @classmethod
    def from_spec(cls, spec: DomeSpec) -> "DomeGeometry":
        R = spec.sphere_radius_mm
        centre = np.array([0.0, 0.0, spec.height_mm - R])
        a = np.radians(np.asarray(spec.cylinders, dtype=np.float64))
        axes = np.stack([np.sin(a[:, 0]) * np.cos(a[:, 1]), np.sin(a[:, 0]) * np.sin(a[:, 1]), np.cos(a[:, 0])], 1)
        return cls(centre, axes, centre + R * axes, spec.cylinder_diameter_mm / 2, spec.cylinder_length_mm, R)

    def signed_distances(self, p: np.ndarray, cylinder: np.ndarray | None = None
                         ) -> tuple[np.ndarray, np.ndarray]:
        """Signed distances (mm, negative inside) at points ``p`` (..., 3) of the dome frame: of the foam cap (the
        sphere cut by the base plane) and of the plastic, the cylinders each cut by the sphere. ``cylinder``
        (...,) the index of the one cylinder each point is measured against; None: the nearest of them all (the
        union of the cylinders). The simulator's CBCT and :func:`xray6d.calibration.dome.fit_dome_ct` share this
        one geometry, so that the fit models the same solid the volume was drawn from."""
        q = p - self.centre
        rq = np.linalg.norm(q, axis=-1)
        outside = rq - self.sphere_radius_mm
        foam = np.maximum(outside, -p[..., 2])
        inner = self.sphere_radius_mm - self.length_mm

        def plastic_of(along: np.ndarray) -> np.ndarray:  # along: the points' distance along the axis
            rad = np.sqrt(np.maximum(rq ** 2 - along ** 2, 0.0))
            return np.maximum(np.maximum(rad - self.radius_mm, inner - along), outside)

        if cylinder is not None:
            return foam, plastic_of(np.einsum("...j,...j->...", q, self.axes[cylinder]))
        plastic = plastic_of(q @ self.axes[0])
        for axis in self.axes[1:]:
            plastic = np.minimum(plastic, plastic_of(q @ axis))
        return foam, plastic

    def pair_distances(self) -> np.ndarray:
        i, j = np.triu_indices(len(self.ends), 1)
        return np.linalg.norm(self.ends[i] - self.ends[j], axis=1)


@dataclass(frozen=True)
class CirclePlate:
    spec: CirclePlateSpec
    source: Path | None = None

    @property
    def name(self) -> str:
        return self.spec.name

    @property
    def pattern_size(self) -> tuple[int, int]:
        """(points per row, rows): the ``patternSize`` of ``cv2.findCirclesGrid``."""
        return self.spec.cols, self.spec.rows

    @cached_property
    def object_points(self) -> np.ndarray:
        """Circle centres (rows * cols, 3) in the plate frame (mm, z = 0), in findCirclesGrid's order."""
        s = self.spec.pitch_mm
        return np.array([[(2 * j + i % 2) * s, i * s, 0.0] for i in range(self.spec.rows)
                         for j in range(self.spec.cols)])

    @property
    def extent_mm(self) -> tuple[float, float, float, float]:
        """(x0, y0, x1, y1) of the printed plate in its frame, margins included."""
        p = self.object_points
        m = self.spec.margin_mm + self.spec.diameter_mm / 2
        return float(p[:, 0].min() - m), float(p[:, 1].min() - m), float(p[:, 0].max() + m), float(p[:, 1].max() + m)

    def texture(self, px_per_mm: float) -> np.ndarray:
        """Reflectance (H, W) float32 in [0, 1] (1 = white plate): texel ``(r, c)`` centred at plate mm
        ``(x0 + (c + 0.5) / px_per_mm, y0 + (r + 0.5) / px_per_mm)``. Circle edges are area-antialiased."""
        x0, y0, x1, y1 = self.extent_mm
        w, h = int(round((x1 - x0) * px_per_mm)), int(round((y1 - y0) * px_per_mm))
        xs = x0 + (np.arange(w) + 0.5) / px_per_mm
        ys = y0 + (np.arange(h) + 0.5) / px_per_mm
        ink = np.zeros((h, w), np.float32)
        r = self.spec.diameter_mm / 2
        reach = r + 2.0 / px_per_mm
        for cx, cy, _ in self.object_points:
            c0, c1 = np.searchsorted(xs, [cx - reach, cx + reach])
            r0, r1 = np.searchsorted(ys, [cy - reach, cy + reach])
            d = np.hypot(xs[None, c0:c1] - cx, ys[r0:r1, None] - cy)
            ink[r0:r1, c0:c1] = np.maximum(ink[r0:r1, c0:c1], np.clip(0.5 + (r - d) * px_per_mm, 0, 1))
        return 1.0 - ink


@dataclass(frozen=True)
class Dome:
    spec: DomeSpec
    source: Path | None = None
    _cache: dict = field(default_factory=dict, repr=False, compare=False)

    @property
    def name(self) -> str:
        return self.spec.name

    @cached_property
    def geometry(self) -> DomeGeometry:
        return DomeGeometry.from_spec(self.spec)

    def meshes(self) -> tuple[trimesh.Trimesh, list[trimesh.Trimesh]]:
        """(foam cap, cylinders): closed, outward-oriented meshes in the dome frame for the X-ray renderer. The
        cylinders' flat outer discs stand proud of the sphere by their sagitta (r^2 / 2R, ~0.03 mm): the X-ray does
        not see that; the CT and the optical renderer use the exact flush ends."""
        if "meshes" not in self._cache:
            g, s = self.geometry, self.spec
            cap = spherical_cap_mesh(s.sphere_radius_mm, s.height_mm)
            cyl = []
            for axis, end in zip(g.axes, g.ends):
                T = trimesh.geometry.align_vectors([0, 0, 1], axis)
                T[:3, 3] = end - axis * g.length_mm / 2
                cyl.append(trimesh.creation.cylinder(radius=g.radius_mm, height=g.length_mm, sections=48,
                                                     transform=T))
            self._cache["meshes"] = (cap, cyl)
        return self._cache["meshes"]


def spherical_cap_mesh(radius: float, height: float, rings: int = 24, sectors: int = 96) -> trimesh.Trimesh:
    """A closed cap of a sphere of ``radius`` cut by the plane z = 0, apex at z = ``height`` (mm)."""
    cz = height - radius
    polar_max = np.arccos(-cz / radius)
    verts = [[0.0, 0.0, height]]
    phis = np.linspace(0, 2 * np.pi, sectors, endpoint=False)
    for k in range(1, rings + 1):
        a = polar_max * k / rings
        verts.extend([radius * np.sin(a) * np.cos(p), radius * np.sin(a) * np.sin(p), cz + radius * np.cos(a)]
                     for p in phis)
    verts.append([0.0, 0.0, 0.0])
    verts = np.array(verts)
    verts[-1 - sectors:-1, 2] = 0.0  # the last ring lies exactly in the base plane
    faces = []
    ring = lambda k, j: 1 + (k - 1) * sectors + j % sectors  # noqa: E731
    for j in range(sectors):
        faces.append([0, ring(1, j), ring(1, j + 1)])
    for k in range(1, rings):
        for j in range(sectors):
            a, b, c, d = ring(k, j), ring(k, j + 1), ring(k + 1, j), ring(k + 1, j + 1)
            faces.extend([[a, c, d], [a, d, b]])
    base = len(verts) - 1
    for j in range(sectors):
        faces.append([base, ring(rings, j + 1), ring(rings, j)])
    mesh = trimesh.Trimesh(verts, np.array(faces), process=False)
    if mesh.volume < 0:
        mesh.invert()
    return mesh


Target = CirclePlate | Dome


def load_target(path: str | Path, data: dict | None = None) -> Target:
    """Load a calibration target YAML (``data``: its already-read contents); raises
    :class:`xray6d.errors.ConfigError` naming the field."""
    path = Path(path)
    data = read_yaml(path) if data is None else data
    kind = data.get("kind")
    if kind == "circle_plate":
        return CirclePlate(parse_model(CirclePlateSpec, data, path), path)
    if kind == "dome":
        return Dome(parse_model(DomeSpec, data, path), path)
    raise ConfigError(path, "kind", f"{kind!r} is not a calibration target; allowed: {', '.join(TARGET_KINDS)}")


def load_scene_object(path: str | Path) -> InstrumentModel | Target:
    """What a plan's ``object`` names: a calibration target (its YAML has ``kind: circle_plate`` or ``dome``) or
    an instrument."""
    data = read_yaml(path)
    if data.get("kind") in TARGET_KINDS:
        return load_target(path, data)
    return load_instrument(path)


def _ends(ang_deg: np.ndarray, radius: float) -> np.ndarray:
    a = np.radians(ang_deg)
    return radius * np.stack([np.sin(a[:, 0]) * np.cos(a[:, 1]), np.sin(a[:, 0]) * np.sin(a[:, 1]), np.cos(a[:, 0])], 1)


def _layout_score(ang_deg: np.ndarray, radius: float, min_sep: float) -> float:
    p = _ends(ang_deg, radius)
    d = np.array([np.linalg.norm(p[i] - p[j]) for i, j in itertools.combinations(range(len(p)), 2)])
    return float(min(np.diff(np.sort(d)).min(), (d.min() - min_sep) / 10))


def distinct_layout(n: int, polar_max_deg: float, radius: float, min_sep: float, min_gap: float,
                    seed: int = 0, steps: int = 20000) -> list[tuple[float, float]]:
    """A cylinder layout on the cap (one axis at the apex) whose pairwise end distances are at least ``min_sep`` mm
    and all distinct by ``min_gap`` mm, by hill climbing from a random start: how ``fixtures/targets/dome.yaml`` was
    made. Angles are rounded to 0.1 deg, as the YAML holds them."""
    rng = np.random.default_rng(seed)
    cos = rng.uniform(np.cos(np.radians(polar_max_deg)), 1.0, n - 1)
    ang = np.r_[[[0.0, 0.0]], np.c_[np.degrees(np.arccos(cos)), rng.uniform(0, 360, n - 1)]].round(1)
    score = _layout_score(ang, radius, min_sep)
    for _ in range(steps):
        if score >= min_gap:
            return [tuple(map(float, v)) for v in ang]
        trial = ang.copy()
        k = int(rng.integers(1, n))
        trial[k] = (trial[k] + rng.normal(0, [2.0, 6.0])).round(1)
        trial[k, 0] = np.clip(trial[k, 0], 3.0, polar_max_deg)
        new = _layout_score(trial, radius, min_sep)
        if new >= score:
            ang, score = trial, new
    raise ValueError(f"no layout found (best gap {score:.3f} mm); relax min_sep or min_gap")
