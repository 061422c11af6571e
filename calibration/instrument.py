"""Instrument models (``fixtures/objects/*.yaml``): meshes with materials, keypoints, diameter and symmetry.

The ``obj`` frame has its origin at the centre of the instrument's 3D bounding box (over all parts); meshes that are
not centred are shifted on load and the shift is kept as ``T_obj_from_mesh``. All lengths are mm after loading,
whatever unit the mesh files were written in.

Keypoints (9, 3) follow DESIGN §8: the bounding-box centre, then the 8 corners in the order
(xmin,ymin,zmin), (xmin,ymin,zmax), (xmin,ymax,zmin), (xmin,ymax,zmax), (xmax,ymin,zmin), ... -- x is the slowest
index, z the fastest.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import numpy as np
import trimesh
from pydantic import Field, model_validator

from xray6d.config import Strict, load_model, resolve_relative
from xray6d.errors import ConfigError, MeshError

UNIT_TO_MM = {"mm": 1.0, "cm": 10.0, "m": 1000.0, "in": 25.4}
MESH_SUFFIXES = (".ply", ".stl", ".obj")


class PartSpec(Strict):
    name: str
    mesh: str
    material: str
    mu_per_mm: float = Field(ge=0, le=100, description="linear attenuation at the effective energy, 1/mm")
    displaces: str | None = Field(default=None, description="part whose material this one replaces (an inclusion)")


class SymmetrySpec(Strict):
    kind: Literal["none", "continuous", "discrete"] = "none"
    axis: tuple[float, float, float] | None = None
    transforms: list[list[list[float]]] = []

    @model_validator(mode="after")
    def _check(self) -> "SymmetrySpec":
        if self.kind == "continuous" and (self.axis is None or np.linalg.norm(self.axis) == 0):
            raise ValueError("a continuous symmetry needs a non-zero axis: [x, y, z] in the obj frame")
        if self.kind == "discrete" and not self.transforms:
            raise ValueError("a discrete symmetry needs transforms: a list of 4x4 matrices in mm")
        return self


class OpticalSpec(Strict):
    gray: int = Field(default=200, ge=0, le=255, description="brightness of the instrument in the optical camera")
    opacity: float = Field(default=0.9, ge=0, le=1)


class InstrumentSpec(Strict):
    name: str
    unit: Literal["mm", "cm", "m", "in"]
    size_mm: tuple[float, float, float] | None = Field(
        default=None, description="declared bounding-box extent; checks that the mesh unit is right")
    threshold_diameter_mm: float | None = Field(
        default=None, gt=0, description="the d of ADD thresholds, if it differs from the true diameter")
    symmetry: SymmetrySpec = SymmetrySpec()
    optical: OpticalSpec = OpticalSpec()
    parts: list[PartSpec] = Field(min_length=1)
    fiducials: str | None = Field(
        default=None, description="the part whose separate pieces (small dense balls) alone break a symmetry of "
        "the rest of the instrument; their centres are read in the X-ray to tell the symmetric poses apart")

    @model_validator(mode="after")
    def _displaces_known(self) -> "InstrumentSpec":
        names = [p.name for p in self.parts]
        if len(set(names)) != len(names):
            raise ValueError(f"part names must be unique, got {names}")
        if self.fiducials is not None and self.fiducials not in names:
            raise ValueError(f"fiducials names unknown part {self.fiducials!r}; parts: {names}")
        if self.fiducials is not None and len(names) < 2:
            raise ValueError("fiducials needs another part besides them: the body whose symmetry they break")
        for p in self.parts:
            if p.displaces is not None and p.displaces not in names:
                raise ValueError(f"part {p.name!r} displaces unknown part {p.displaces!r}; parts: {names}")
        return self


def box_keypoints(lo, hi) -> np.ndarray:
    """(9, 3): the centre of the box ``lo``..``hi`` (3,), then its 8 corners with x slowest and z fastest."""
    lo, hi = np.asarray(lo, dtype=np.float64), np.asarray(hi, dtype=np.float64)
    corners = np.array([[(lo, hi)[i][0], (lo, hi)[j][1], (lo, hi)[k][2]]
                        for i in (0, 1) for j in (0, 1) for k in (0, 1)])
    return np.vstack([(lo + hi) / 2, corners])


@dataclass(frozen=True)
class Part:
    """One material region: a closed, outward-oriented mesh in the ``obj`` frame (mm)."""

    name: str
    material: str
    mu_per_mm: float
    mesh: trimesh.Trimesh
    displaces: str | None = None
    #: attenuation added along a ray per mm inside this part: its own minus that of the material it replaces
    mu_effective_per_mm: float = 0.0

    def __reduce__(self):
        # A Trimesh pickles its caches with it (normals, adjacency: 6.4 MB for the screw, against 1.3 MB of
        # vertices and faces), and labeling sends the instrument to its workers with every chunk of frames.
        return (_part, (self.name, self.material, self.mu_per_mm, np.asarray(self.mesh.vertices),
                        np.asarray(self.mesh.faces), self.displaces, self.mu_effective_per_mm))


def _part(name: str, material: str, mu_per_mm: float, vertices: np.ndarray, faces: np.ndarray,
          displaces: str | None, mu_effective_per_mm: float) -> Part:
    """A :class:`Part` back from its pickle: the mesh as it was (``process=False`` keeps every vertex and face)."""
    return Part(name, material, mu_per_mm, trimesh.Trimesh(vertices, faces, process=False), displaces,
                mu_effective_per_mm)


@dataclass(frozen=True)
class InstrumentModel:
    name: str
    parts: tuple[Part, ...]
    symmetry: SymmetrySpec
    optical: OpticalSpec
    T_obj_from_mesh: np.ndarray
    threshold_diameter_mm: float
    source: Path | None = None
    fiducials: str | None = None
    _cache: dict = field(default_factory=dict, repr=False, compare=False)

    @property
    def bbox_mm(self) -> np.ndarray:
        """(2, 3): min and max corner of the bounding box in ``obj`` (symmetric about 0 by construction)."""
        lo = np.min([p.mesh.bounds[0] for p in self.parts], axis=0)
        hi = np.max([p.mesh.bounds[1] for p in self.parts], axis=0)
        return np.stack([lo, hi])

    @property
    def corners(self) -> np.ndarray:
        """(8, 3) bounding-box corners in DESIGN §8 order."""
        return self.keypoints[1:]

    @property
    def keypoints(self) -> np.ndarray:
        """(9, 3): bounding-box centre, then the 8 corners, in ``obj`` (mm)."""
        return box_keypoints(*self.bbox_mm)

    @property
    def vertices(self) -> np.ndarray:
        """All mesh vertices (N, 3) in ``obj`` (mm), the point set of ADD / ADD-S."""
        return np.vstack([p.mesh.vertices for p in self.parts])

    @property
    def diameter_mm(self) -> float:
        """Largest distance between two points of the model (BOP's definition), from its convex hull."""
        if "diameter" not in self._cache:
            from scipy.spatial.distance import pdist

            hull = trimesh.convex.convex_hull(self.vertices).vertices
            self._cache["diameter"] = float(pdist(hull).max())  # the screw's 1366 hull points: 4 ms, not 85
        return self._cache["diameter"]

    @property
    def is_symmetric(self) -> bool:
        return self.symmetry.kind != "none"

    @property
    def fiducials_mm(self) -> np.ndarray | None:
        """(M, 3) centres in ``obj`` (mm) of the separate pieces of the ``fiducials`` part, or None without one."""
        if self.fiducials is None:
            return None
        return np.array([p.bounds.mean(axis=0) for p in self._fiducial_pieces()], dtype=np.float64)

    @property
    def fiducial_diameter_mm(self) -> float | None:
        """Mean extent (mm) of the fiducial pieces: the size of the dark blobs to look for."""
        if self.fiducials is None:
            return None
        return float(np.mean([np.ptp(p.bounds, axis=0).mean() for p in self._fiducial_pieces()]))

    def _fiducial_pieces(self) -> list:
        if "pieces" not in self._cache:
            mesh = next(p.mesh for p in self.parts if p.name == self.fiducials)
            self._cache["pieces"] = mesh.split(only_watertight=False)
        return self._cache["pieces"]

    @property
    def body_symmetries(self) -> np.ndarray | None:
        """(S, 3, 3): the rotations in ``obj`` that map the instrument without its fiducials onto itself, the
        identity first; None without fiducials. Searched among the 24 rotations that permute the box's axes, the
        only ones a box-centred ``obj`` frame can have besides a continuous axis."""
        if self.fiducials is None:
            return None
        if "body_symmetries" not in self._cache:
            from scipy.spatial import cKDTree

            body = np.vstack([p.mesh.vertices for p in self.parts if p.name != self.fiducials])
            tree = cKDTree(body)
            tol = 1e-4 * self.diameter_mm
            found = [R for R in axis_rotations() if tree.query(body @ R.T)[0].max() <= tol]
            self._cache["body_symmetries"] = np.stack(found)
            # A point-symmetric body's depth mirror is a proper pose of it (model.geometry.view_poses).
            self._cache["body_point_symmetric"] = bool(tree.query(-body)[0].max() <= tol)
        return self._cache["body_symmetries"]

    @property
    def body_point_symmetric(self) -> bool | None:
        """Whether the instrument without its fiducials maps onto itself through the ``obj`` origin (x -> -x); None
        without fiducials."""
        if self.body_symmetries is None:
            return None
        return self._cache["body_point_symmetric"]


def axis_rotations() -> np.ndarray:
    """(24, 3, 3): the proper rotations that map each coordinate axis onto a coordinate axis (signed permutation
    matrices of determinant +1), the identity first."""
    from itertools import permutations, product

    out = []
    for perm in permutations(range(3)):
        for signs in product((1.0, -1.0), repeat=3):
            R = np.zeros((3, 3))
            R[np.arange(3), perm] = signs
            if np.linalg.det(R) > 0:
                out.append(R)
    return np.stack(out)


def load_mesh(path: Path, unit: str, where: str, spec_path: Path | None = None) -> trimesh.Trimesh:
    """Load a PLY, STL or OBJ mesh, scaled to mm; refuse anything that is not closed and outward-oriented."""
    if path.suffix.lower() not in MESH_SUFFIXES:
        raise MeshError(spec_path, where, f"{path.name}: unsupported mesh format; allowed: {', '.join(MESH_SUFFIXES)}")
    if not path.is_file():
        raise MeshError(spec_path, where, f"mesh file not found: {path}")
    try:
        mesh = trimesh.load(path, force="mesh", process=True)
    except Exception as exc:  # trimesh raises many unrelated types on corrupt files
        raise MeshError(spec_path, where, f"{path.name}: cannot be read as a mesh ({exc})") from None
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
        raise MeshError(spec_path, where, f"{path.name}: holds no triangles")
    if not mesh.is_watertight:
        raise MeshError(spec_path, where, f"{path.name}: mesh is not closed (watertight); X-ray path lengths "
                        "through an open mesh are undefined")
    if not mesh.is_winding_consistent:
        raise MeshError(spec_path, where, f"{path.name}: triangle winding is inconsistent")
    if mesh.volume < 0:
        raise MeshError(spec_path, where, f"{path.name}: normals point inwards (negative volume); flip the winding")
    mesh.apply_scale(UNIT_TO_MM[unit])
    return mesh


def _check_size(spec: InstrumentSpec, extent_mm: np.ndarray, path: Path | None) -> None:
    if spec.size_mm is not None:
        declared = np.asarray(spec.size_mm, dtype=np.float64)
        ratio = float(np.median(extent_mm / declared))
        if not np.allclose(extent_mm, declared, rtol=0.02, atol=0.05):
            # extent = numbers * f(declared unit) and numbers * f(true unit) = declared, so ratio = f_decl / f_true.
            hint = next((f"; the mesh looks like it is in {u}, so set unit: {u}" for u, f in UNIT_TO_MM.items()
                         if u != spec.unit and abs(np.log(ratio * f / UNIT_TO_MM[spec.unit])) < 0.05), "")
            raise MeshError(path, "size_mm", f"meshes measure {np.round(extent_mm, 4).tolist()} mm with unit: "
                            f"{spec.unit}, but size_mm is {declared.tolist()}{hint}")
    elif not (0.5 <= extent_mm.max() <= 2000):
        raise MeshError(path, "unit", f"meshes measure {np.round(extent_mm, 4).tolist()} mm with unit: {spec.unit}, "
                        "implausible for an instrument (0.5 mm to 2 m); check the unit or declare size_mm")


def load_instrument(path: str | Path) -> InstrumentModel:
    """Load an instrument YAML and its meshes; raises :class:`ConfigError` / :class:`MeshError` naming the field."""
    path = Path(path)
    spec = load_model(InstrumentSpec, path)
    meshes = [load_mesh(resolve_relative(path, p.mesh), spec.unit, f"parts.{i}.mesh", path)
              for i, p in enumerate(spec.parts)]
    lo = np.min([m.bounds[0] for m in meshes], axis=0)
    hi = np.max([m.bounds[1] for m in meshes], axis=0)
    _check_size(spec, hi - lo, path)
    centre = (lo + hi) / 2
    T_obj_from_mesh = np.eye(4)
    T_obj_from_mesh[:3, 3] = -centre
    mu = {p.name: p.mu_per_mm for p in spec.parts}
    parts = []
    for p, m in zip(spec.parts, meshes):
        m.apply_translation(-centre)
        mu_eff = p.mu_per_mm - (mu[p.displaces] if p.displaces else 0.0)
        parts.append(Part(p.name, p.material, p.mu_per_mm, m, p.displaces, mu_eff))
    model = InstrumentModel(spec.name, tuple(parts), spec.symmetry, spec.optical, T_obj_from_mesh,
                            threshold_diameter_mm=0.0, source=path, fiducials=spec.fiducials)
    d = spec.threshold_diameter_mm if spec.threshold_diameter_mm is not None else model.diameter_mm
    if d > model.diameter_mm * 1.0001:
        raise ConfigError(path, "threshold_diameter_mm", f"{d} exceeds the model's diameter {model.diameter_mm:.3f} mm")
    object.__setattr__(model, "threshold_diameter_mm", float(d))
    return model


@dataclass(frozen=True, eq=False)
class Symmetry:
    """The rotations in ``obj`` that map an object onto itself, as BOP's models_info lists them: the toolkit's one
    symmetry value, serialised once (:meth:`record`) in dataset.yaml, checkpoints and BOP's models_info.

    ``kind``: ``none``, ``continuous`` (about ``axis`` (3,) through the ``obj`` origin) or ``discrete``
    (``transforms`` (S, 4, 4) in mm, the identity among them or not). Any kind but ``none`` makes ADD-S the metric.
    """

    kind: str = "none"
    axis: tuple[float, float, float] | None = None
    transforms: np.ndarray | None = None

    KINDS = ("none", "continuous", "discrete")

    def __post_init__(self):
        if self.kind not in self.KINDS:
            raise ValueError(f"symmetry kind {self.kind!r}; allowed: {', '.join(self.KINDS)}")
        if self.kind == "continuous" and (self.axis is None or not np.linalg.norm(self.axis) > 0):
            raise ValueError("a continuous symmetry needs a non-zero axis [x, y, z] in obj")
        if self.axis is not None:
            object.__setattr__(self, "axis", tuple(float(v) for v in self.axis))
        if self.transforms is not None:
            object.__setattr__(self, "transforms", np.asarray(self.transforms, dtype=np.float64).reshape(-1, 4, 4))

    @property
    def symmetric(self) -> bool:
        """Whether ADD-S (nearest-point distance) applies instead of ADD."""
        return self.kind != "none"

    @property
    def continuous_axis(self) -> tuple[float, float, float] | None:
        """The axis of a continuous symmetry, None for any other kind."""
        return self.axis if self.kind == "continuous" else None

    def rotations(self, step_deg: float = 1.0) -> np.ndarray:
        """(S, 3, 3) rotations that map the object onto itself, the identity first: for a continuous symmetry its
        turns every ``step_deg``, for a discrete one its transforms' rotations."""
        eye = np.eye(3)[None]
        if self.kind == "continuous":
            from xray6d.calibration.rotations import axis_angle_to_matrix

            return np.stack([axis_angle_to_matrix(self.axis, t) for t in np.radians(np.arange(0.0, 360.0, step_deg))])
        if self.kind == "discrete" and self.transforms is not None:
            rest = [T[:3, :3] for T in self.transforms if not np.allclose(T[:3, :3], np.eye(3))]
            return np.concatenate([eye, np.asarray(rest).reshape(-1, 3, 3)])
        return eye

    def record(self) -> dict:
        """As dataset.yaml's ``symmetry`` entry and a checkpoint's ``objects[k]["symmetry"]`` hold it (lists)."""
        out: dict = {"kind": self.kind}
        if self.axis is not None:
            out["axis"] = [float(v) for v in self.axis]
        if self.transforms is not None:
            out["transforms"] = np.round(self.transforms, 9).tolist()
        return out

    @classmethod
    def from_record(cls, rec: dict | None, symmetric: bool | None = None, axis=None) -> "Symmetry":
        """From :meth:`record`; without one, from the older pair of fields (``symmetric``, ``symmetry_axis``) that
        datasets and checkpoints before the ``symmetry`` entry hold: an axis is continuous, a bare ``symmetric``
        a discrete symmetry whose transforms were not kept."""
        if rec:
            return cls(str(rec.get("kind", "none")), rec.get("axis"), rec.get("transforms"))
        if axis is not None:
            return cls("continuous", axis)
        return cls("discrete") if symmetric else cls()

    @classmethod
    def from_spec(cls, spec: "SymmetrySpec") -> "Symmetry":
        """From an instrument YAML's ``symmetry``."""
        return cls(spec.kind, spec.axis, spec.transforms if spec.kind == "discrete" else None)


@dataclass(frozen=True, eq=False)
class Fiducials:
    """One class's fiducials: ``centres_mm`` (M, 3) in ``obj``, ``diameter_mm`` of each piece, and the
    ``body_symmetries`` (S, 3, 3) that only they tell apart (identity first); ``point_symmetric``: whether the body
    alone also maps onto itself through the ``obj`` origin, which makes its depth mirror a pose an X-ray shows alike
    (:func:`xray6d.model.geometry.view_poses`)."""

    centres_mm: np.ndarray
    diameter_mm: float
    body_symmetries: np.ndarray
    point_symmetric: bool = False

    def record(self) -> dict:
        """As dataset.yaml's and a checkpoint's ``fiducials`` entry holds it (lists)."""
        return {"centres_mm": np.asarray(self.centres_mm).tolist(), "diameter_mm": float(self.diameter_mm),
                "body_symmetries": np.asarray(self.body_symmetries).tolist(),
                "point_symmetric": bool(self.point_symmetric)}

    @classmethod
    def from_record(cls, rec: dict | None) -> "Fiducials | None":
        """From :meth:`record` (``body_symmetries`` as (S, 3, 3) or rows of 9), or None."""
        if not rec:
            return None
        # Records from before the mirror was modelled lack point_symmetric: no mirror is assumed.
        return cls(np.asarray(rec["centres_mm"], dtype=np.float64).reshape(-1, 3), float(rec["diameter_mm"]),
                   np.asarray(rec["body_symmetries"], dtype=np.float64).reshape(-1, 3, 3),
                   bool(rec.get("point_symmetric", False)))


@dataclass(frozen=True, eq=False)
class ObjectModel:
    """What detection, evaluation, refinement and reports need of one class, from a dataset or a checkpoint.

    ``diameter_mm``: the d of ADD thresholds; ``points_mm`` (N, 3) the model points in ``obj`` (the mesh's
    vertices, over which ``faces`` (F, 3) are triangles; None in a checkpoint without a mesh); ``keypoints_mm``
    (9, 3) the box centre and corners; ``symmetry`` (:class:`Symmetry`); ``fiducials`` (:class:`Fiducials`) or None.
    """

    name: str
    diameter_mm: float
    points_mm: np.ndarray | None
    keypoints_mm: np.ndarray
    symmetry: Symmetry = field(default_factory=Symmetry)
    fiducials: Fiducials | None = None
    faces: np.ndarray | None = None

    @property
    def symmetric(self) -> bool:
        return self.symmetry.symmetric

    @property
    def symmetry_axis(self) -> tuple[float, float, float] | None:
        return self.symmetry.continuous_axis

    @property
    def fiducials_mm(self) -> np.ndarray | None:
        return None if self.fiducials is None else self.fiducials.centres_mm

    @property
    def fiducial_diameter_mm(self) -> float | None:
        return None if self.fiducials is None else self.fiducials.diameter_mm

    @property
    def body_symmetries(self) -> np.ndarray | None:
        return None if self.fiducials is None else self.fiducials.body_symmetries

    def record(self) -> dict:
        """As a checkpoint's ``objects[k]`` holds it, less the mesh (primitives)."""
        return {"name": self.name, "diameter_mm": float(self.diameter_mm),
                "keypoints_mm": np.asarray(self.keypoints_mm).tolist(), "symmetry": self.symmetry.record(),
                "fiducials": None if self.fiducials is None else self.fiducials.record()}

    @classmethod
    def from_record(cls, rec: dict, points_mm: np.ndarray | None = None, faces: np.ndarray | None = None
                    ) -> "ObjectModel":
        """From :meth:`record` (or an older checkpoint's ``symmetric`` and ``symmetry_axis``)."""
        sym = Symmetry.from_record(rec.get("symmetry"), rec.get("symmetric"), rec.get("symmetry_axis"))
        return cls(str(rec["name"]), float(rec["diameter_mm"]), points_mm,
                   np.asarray(rec["keypoints_mm"], dtype=np.float64).reshape(9, 3), sym,
                   Fiducials.from_record(rec.get("fiducials")), faces)


def object_model(instrument: InstrumentModel) -> ObjectModel:
    """The :class:`ObjectModel` of an instrument, as the dataset it is labeled into describes it."""
    fid = None
    if instrument.fiducials is not None:
        fid = Fiducials(instrument.fiducials_mm, instrument.fiducial_diameter_mm, instrument.body_symmetries,
                        bool(instrument.body_point_symmetric))
    return ObjectModel(instrument.name, instrument.threshold_diameter_mm, instrument.vertices, instrument.keypoints,
                       Symmetry.from_spec(instrument.symmetry), fid)
