"""Acquisition plans (``fixtures/plans/*.yaml``): what to image, at which rig states, in which order (DESIGN §7).

A plan names a lab fixture (the rig: C-arm model, camera, board), an instrument and its placements on the board, and
a grid. Each grid axis is either stepped (``{start, stop, step}``, stop included, or ``{values: [...]}``) or drawn
uniformly (``{uniform: [lo, hi]}``) once per state; the stepped axes span a product grid, visited ``samples`` times.
Every draw comes from the plan's seed in the order of the frame ids, so a frame's state depends on nothing but the
plan — the traversal order and interrupted runs do not change it.

Frame ids are ``p<placement>-<index>`` with the index in the grid's lexicographic enumeration (``p0-00042``).
"""

from __future__ import annotations

import hashlib
import itertools
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np
from pydantic import Field, model_validator

from xray6d.calibration.carm import CarmModel
from xray6d.config import Strict, parse_model, read_yaml, resolve_relative
from xray6d.errors import ConfigError
from xray6d.calibration.frames import Pose, transform_points
from xray6d.calibration.instrument import InstrumentModel
from xray6d.calibration.lab import PoseSpec, load_lab
from xray6d.calibration.placement import SIDES, resting_on_board
from xray6d.calibration.targets import CirclePlate, Dome, Target, load_scene_object
from xray6d.calibration.xray import project
from xray6d.hardware.errors import OutOfRange
from xray6d.hardware.state import AXES, RigState, axis_ranges, check_axes

ORDERS = ("nearest", "serpentine", "lexicographic")


class AxisSpec(Strict):
    """One grid axis: stepped (start/stop/step or values) or uniform (per state). Degrees or mm."""

    start: float | None = None
    stop: float | None = None
    step: float | None = Field(default=None, gt=0)
    values: list[float] | None = None
    uniform: tuple[float, float] | None = None

    @model_validator(mode="after")
    def _one_kind(self) -> "AxisSpec":
        kinds = [self.values is not None, self.uniform is not None,
                 any(v is not None for v in (self.start, self.stop, self.step))]
        if sum(kinds) != 1:
            raise ValueError("give exactly one of {start, stop, step}, values, or uniform: [lo, hi]")
        if kinds[2] and None in (self.start, self.stop, self.step):
            raise ValueError("a stepped axis needs start, stop and step")
        if kinds[2] and self.stop < self.start:
            raise ValueError(f"stop ({self.stop}) is below start ({self.start})")
        if self.uniform is not None and self.uniform[1] < self.uniform[0]:
            raise ValueError(f"uniform: [lo, hi] needs lo <= hi, got {list(self.uniform)}")
        if self.values is not None and not self.values:
            raise ValueError("values must not be empty")
        return self

    @property
    def stepped(self) -> bool:
        return self.uniform is None

    def count(self) -> int:
        """Grid points of a stepped axis (1 for a uniform one), computed without building the grid."""
        if self.values is not None:
            return len(self.values)
        if self.uniform is not None:
            return 1
        return int(np.floor((self.stop - self.start) / self.step + 1e-9)) + 1

    def grid(self) -> np.ndarray:
        if self.values is not None:
            return np.array(self.values, float)
        return self.start + self.step * np.arange(self.count())

    def bounds(self) -> tuple[float, float]:
        if self.uniform is not None:
            return self.uniform
        if self.values is not None:
            return float(min(self.values)), float(max(self.values))
        return float(self.start), float(self.start + self.step * (self.count() - 1))


class GridSpec(Strict):
    """Every axis once: as an :class:`AxisSpec`, or in ``points``, a list of states that name the same axes each
    (``{tx: -120, ty: 40}``): the stepped axes' product is crossed with the points, points innermost. Points are
    for what a product cannot say, such as table positions that put a target at each corner of a camera's image,
    which an oblique view maps to no rectangle of the table."""

    rx: AxisSpec | None = None
    ry: AxisSpec | None = None
    rz: AxisSpec | None = None
    sid: AxisSpec | None = None
    fov: AxisSpec | None = None
    tx: AxisSpec | None = None
    ty: AxisSpec | None = None
    tz: AxisSpec | None = None
    points: list[dict[str, float]] | None = None
    samples: int = Field(default=1, ge=1, description="visits of every grid point, each with fresh uniform draws")

    @model_validator(mode="after")
    def _every_axis_once(self) -> "GridSpec":
        named = list(self.points[0]) if self.points else []
        if self.points is not None:
            if not self.points:
                raise ValueError("points must not be empty")
            for i, pt in enumerate(self.points):
                unknown = [a for a in pt if a not in AXES]
                if unknown:
                    raise ValueError(f"points.{i} names the axis {unknown[0]!r}; allowed: {', '.join(AXES)}")
                if set(pt) != set(named):
                    raise ValueError(f"points.{i} names {sorted(pt)}; every point must name the axes of the "
                                     f"first, {sorted(named)}")
                bad = [k for k, v in pt.items() if not np.isfinite(v)]
                if bad:
                    raise ValueError(f"points.{i}.{bad[0]} must be finite")
        both = [a for a in named if getattr(self, a) is not None]
        if both:
            raise ValueError(f"{both[0]} is given as an axis and in points; give it once")
        missing = [a for a in AXES if a not in named and getattr(self, a) is None]
        if missing:
            raise ValueError(f"no {', '.join(missing)}: give every axis, as {{values: [...]}}, {{start, stop, step}}, "
                             "{uniform: [lo, hi]} or in points")
        return self

    def axis(self, name: str) -> "AxisSpec | None":
        """The axis spec of ``name``, or None where the points give it."""
        return getattr(self, name)

    @property
    def point_axes(self) -> list[str]:
        return list(self.points[0]) if self.points else []

    def point_count(self) -> int:
        return len(self.points) if self.points else 1


class PlacementSpec(Strict):
    """How the instrument lies on the board: resting on a side, or an explicit ``T_board_from_obj``."""

    side_up: str | None = None
    spin_deg: float = 0.0
    offset_mm: tuple[float, float] = (0.0, 0.0)
    T_board_from_obj: PoseSpec | None = None
    #: this placement's own ``grid.points`` (the same axes): where the table takes this placement only
    points: list[dict[str, float]] | None = None

    @model_validator(mode="after")
    def _one(self) -> "PlacementSpec":
        if (self.side_up is None) == (self.T_board_from_obj is None):
            raise ValueError("give side_up (one of " + ", ".join(SIDES) + ") or T_board_from_obj, not both")
        if self.side_up is not None and self.side_up not in SIDES:
            raise ValueError(f"side_up {self.side_up!r} unknown; allowed: {', '.join(SIDES)}")
        return self


class CbctSpec(Strict):
    """A cone-beam CT sweep of a calibration dome before the frames: the C-arm at rest angles (0, 0, 0) and this SID,
    the table here (mm). The table should stay put afterwards; ``calibrate dome`` accounts for the read-back
    difference if it moves."""

    sid: float
    tx: float = 0.0
    ty: float = 0.0
    tz: float


class OutputSpec(Strict):
    png_compression: int = Field(default=1, ge=0, le=9, description="zlib level of the optical PNGs (Up filter, run-length matches: xray6d.png)")


class PlanSpec(Strict):
    name: str
    lab: str
    object: str
    placements: list[PlacementSpec] = Field(min_length=1)
    grid: GridSpec
    seed: int = 0
    phantom: bool = False
    order: Literal["nearest", "serpentine", "lexicographic"] = "nearest"
    cbct: CbctSpec | None = None
    output: OutputSpec = OutputSpec()

    @model_validator(mode="after")
    def _placement_points(self) -> "PlanSpec":
        axes = set(self.grid.point_axes)
        for i, pl in enumerate(self.placements):
            if pl.points is None:
                continue
            if not axes:
                raise ValueError(f"placements.{i}.points: the grid has no points; a placement's points replace the "
                                 "grid's, so give grid.points (naming the same axes) too")
            if not pl.points:
                raise ValueError(f"placements.{i}.points must not be empty")
            for j, pt in enumerate(pl.points):
                if set(pt) != axes or not all(np.isfinite(v) for v in pt.values()):
                    raise ValueError(f"placements.{i}.points.{j} names {sorted(pt)}; every point must give finite "
                                     f"values of the grid's point axes, {sorted(axes)}")
        return self

    def points_of(self, placement: int) -> list[dict[str, float]] | None:
        """The points a placement's frames run over: its own, else the grid's (None: the grid has none)."""
        return self.placements[placement].points or self.grid.points


@dataclass(frozen=True)
class PlannedFrame:
    """One planned exposure: its stable id, which placement, the commanded state."""

    id: str
    placement: int
    index: int
    state: RigState


@dataclass(frozen=True)
class Plan:
    """A validated plan with its files loaded and its frames in traversal order."""

    path: Path
    spec: PlanSpec
    lab_path: Path
    object_path: Path
    carm: CarmModel
    instrument: InstrumentModel | Target  # what lies on the board: an instrument, or a calibration target
    board_poses: tuple[Pose, ...]  # T_board_from_obj per placement
    frames: tuple[PlannedFrame, ...]  # in traversal order
    frames_in_view: int = 0  # frames whose object centre projects inside the X-ray image (:func:`in_view`)

    @property
    def digest(self) -> str:
        """SHA-256 of the resolved plan: what a resumed run must match."""
        return hashlib.sha256(json.dumps(self.resolved(), sort_keys=True).encode()).hexdigest()

    def resolved(self) -> dict:
        """The plan with defaults filled in and file references made absolute (``plan.yaml`` of a session)."""
        d = self.spec.model_dump(mode="json")
        # An axis the points give, and points where there are none, are left out: a plan written before points
        # existed keeps its digest, so its sessions still resume.
        d["grid"] = {k: v for k, v in d["grid"].items() if v is not None}
        d["placements"] = [{k: v for k, v in p.items() if not (k == "points" and v is None)} for p in d["placements"]]
        d["lab"], d["object"] = str(self.lab_path), str(self.object_path)
        return d

    @property
    def cbct_state(self) -> RigState | None:
        """The state the CBCT sweep starts from, or None when the plan has no CBCT."""
        c = self.spec.cbct
        if c is None:
            return None
        return RigState(rx=0.0, ry=0.0, rz=0.0, sid=c.sid, fov=self.carm.fov_diagonal_mm.max, tx=c.tx, ty=c.ty,
                        tz=c.tz)

    def lexicographic(self) -> tuple[PlannedFrame, ...]:
        return tuple(sorted(self.frames, key=lambda f: (f.placement, f.index)))


def _check_ranges(path: Path, spec: PlanSpec, carm: CarmModel) -> None:
    ranges = axis_ranges(carm)
    lists = [("grid.points", spec.grid.points or [])]
    lists += [(f"placements.{k}.points", pl.points) for k, pl in enumerate(spec.placements) if pl.points]
    for where, pts in lists:
        for i, pt in enumerate(pts):
            for axis, v in pt.items():
                r = ranges[axis]
                if not r.min <= v <= r.max:
                    raise ConfigError(path, f"{where}.{i}.{axis}", f"{v:g} is outside the {carm.name} range "
                                      f"[{r.min:g}, {r.max:g}]")
    for axis in AXES:
        a = spec.grid.axis(axis)
        if a is None:
            continue
        lo, hi = a.bounds()
        r = ranges[axis]
        for kind, v in (("lowest", lo), ("highest", hi)):
            if not r.min <= v <= r.max:
                where = "uniform" if a.uniform is not None else ("values" if a.values is not None else
                                                                 ("start" if kind == "lowest" else "stop"))
                raise ConfigError(path, f"grid.{axis}.{where}",
                                  f"{kind} value {v:g} is outside the {carm.name} range [{r.min:g}, {r.max:g}]")


#: More frames than a lab acquires in a month at one a second; a plan above it is a typo (a step of 1e-9).
MAX_FRAMES = 1_000_000


def _check_size(path: Path, spec: PlanSpec) -> None:
    counts = {a: spec.grid.axis(a).count() for a in AXES if spec.grid.axis(a) is not None}
    points = sum(len(spec.points_of(k) or [None]) for k in range(len(spec.placements)))
    total = float(np.prod([float(c) for c in counts.values()])) * spec.grid.samples * points
    if total > MAX_FRAMES:
        big = max(counts, key=counts.get)
        raise ConfigError(path, "grid", f"{total:.3g} frames ({counts[big]:.3g} points on {big}, samples "
                          f"{spec.grid.samples}, {len(spec.placements)} placements); at most {MAX_FRAMES:,}: use a "
                          "coarser step, fewer values or fewer samples")


def _check_placement(path: Path, i: int, T_board_from_obj: np.ndarray, board, instrument) -> None:
    """The instrument must lie over the board (its centre within the board's outline, grown by the instrument's
    size) and near its surface: a placement metres away passes every schema and then images nothing."""
    c = T_board_from_obj[:3, 3]
    w, h = board.size_mm
    size = float(getattr(instrument, "diameter_mm", 0.0) or 100.0)
    if not (-size <= c[0] <= w + size and -size <= c[1] <= h + size):
        raise ConfigError(path, f"placements.{i}", f"puts the object centre at x {c[0]:.0f}, y {c[1]:.0f} mm, "
                          f"off the board (0..{w:.0f} x 0..{h:.0f} mm, {size:.0f} mm margin)")
    if abs(c[2]) > 2 * size + 50.0:
        raise ConfigError(path, f"placements.{i}", f"puts the object centre {c[2]:.0f} mm from the board plane; "
                          f"allowed within {2 * size + 50:.0f} mm (it rests on the board)")


def in_view(frames, poses, lab) -> np.ndarray:
    """(N,) bool: does the instrument's centre project inside the X-ray image at each planned state (through the
    C-arm model and the lab fixture, as the sessions are labeled)."""
    carm = lab.carm
    T_table_from_board = lab.T_table_from_board.matrix
    centres = [(T_table_from_board @ p.matrix)[:3, 3] for p in poses]  # in ``table``
    views: dict[tuple, np.ndarray] = {}  # stepped plans revisit few angle triples
    out = np.zeros(len(frames), bool)
    for k, f in enumerate(frames):
        st = f.state
        key = (st.rx, st.ry, st.rz)
        if key not in views:
            views[key] = carm.T_src_from_iso(st).matrix
        p_iso = centres[f.placement] + np.array([st.tx, st.ty, st.tz - carm.table.iso_height_mm])
        p_src = transform_points(views[key], p_iso)
        if p_src[2] <= 0:
            continue
        xray = carm.xray_projection(st.sid, st.fov)
        u, v = project(xray.K, None, p_src)[0]
        out[k] = 0 <= u < xray.image_size[0] and 0 <= v < xray.image_size[1]
    return out


def _check_in_view(path: Path, frames, poses, lab, instrument) -> int:
    """Refuse a placement that no frame sees; returns how many frames see their object. The circle plate is for the
    optical camera only (``calibrate camera`` reads no X-ray), so it may lie outside the X-ray's view."""
    seen = in_view(frames, poses, lab)
    if isinstance(instrument, CirclePlate):
        return int(seen.sum())
    for i in range(len(poses)):
        mine = [k for k, f in enumerate(frames) if f.placement == i]
        if mine and not seen[mine].any():
            raise ConfigError(path, f"placements.{i}", f"{instrument.name} is outside the X-ray field of view in "
                              f"all {len(mine)} of its frames: move the placement or the table (grid.tx/ty/tz)")
    return int(seen.sum())


def _frames(spec: PlanSpec) -> list[PlannedFrame]:
    g = spec.grid
    specs = {a: g.axis(a) for a in AXES if g.axis(a) is not None}
    stepped = [a for a in specs if specs[a].stepped]
    uniform = [a for a in specs if not specs[a].stepped]
    rng = np.random.default_rng(spec.seed)
    frames = []
    for p in range(len(spec.placements)):
        own = spec.points_of(p)
        # The points are the innermost "axis" of the product: a frame's index runs over them fastest.
        points = [(*q, k) for q in itertools.product(*(specs[a].grid() for a in stepped))
                  for k in range(len(own) if own else 1)]
        n = len(points) * g.samples
        lo = np.array([specs[a].uniform[0] for a in uniform])
        hi = np.array([specs[a].uniform[1] for a in uniform])
        draws = rng.uniform(lo, hi, size=(n, len(uniform))) if uniform else np.zeros((n, 0))
        for i in range(n):
            point = points[i // g.samples]
            values = dict(zip(stepped, map(float, point[:-1]), strict=True))
            values.update({a: float(v) for a, v in (own[point[-1]] if own else {}).items()})
            values.update(zip(uniform, map(float, draws[i]), strict=True))
            frames.append(PlannedFrame(f"p{p}-{i:05d}", p, i, RigState(**values)))
    return frames


def load_plan(path: str | Path) -> Plan:
    """Read and validate a plan; every problem raises one :class:`ConfigError` naming file, field and value."""
    from xray6d.acquire.order import order_frames  # the order needs the C-arm model; import here to keep modules small

    path = Path(path)
    spec = parse_model(PlanSpec, read_yaml(path), path)
    lab_path = resolve_relative(path, spec.lab)
    object_path = resolve_relative(path, spec.object)
    for field, p in (("lab", lab_path), ("object", object_path)):
        if not p.is_file():
            raise ConfigError(path, field, f"file not found: {p}")
    lab = load_lab(lab_path)
    carm = lab.carm
    _check_size(path, spec)
    _check_ranges(path, spec, carm)
    instrument = load_scene_object(object_path)
    if spec.cbct is not None:
        c = spec.cbct
        try:
            check_axes(carm, {"sid": c.sid, "tx": c.tx, "ty": c.ty, "tz": c.tz})
        except OutOfRange as exc:
            raise ConfigError(path, f"cbct.{exc.axis}", f"{exc.value:g} is outside the {carm.name} range "
                              f"[{exc.lo:g}, {exc.hi:g}]") from None
        if not isinstance(instrument, Dome):
            raise ConfigError(path, "cbct", f"a CBCT sweep is for a calibration dome; the object is {instrument.name}")
    poses = []
    for i, pl in enumerate(spec.placements):
        if pl.T_board_from_obj is None and not isinstance(instrument, InstrumentModel):
            raise ConfigError(path, f"placements.{i}.side_up", f"{instrument.name} is a calibration target; place it "
                              "with T_board_from_obj")
        if pl.T_board_from_obj is not None:
            poses.append(pl.T_board_from_obj.to_pose("board", "obj"))
        else:
            poses.append(resting_on_board(instrument, lab.board, pl.side_up, pl.spin_deg, pl.offset_mm))
        _check_placement(path, i, poses[-1].matrix, lab.board, instrument)
    frames = _frames(spec)
    seen = _check_in_view(path, frames, poses, lab, instrument)
    shape = tuple(len(spec.grid.axis(a).grid()) for a in AXES
                  if spec.grid.axis(a) is not None and spec.grid.axis(a).stepped)
    shapes = {k: shape + ((len(spec.points_of(k)),) if spec.points_of(k) else ())
              for k in range(len(spec.placements))}
    ordered = order_frames(frames, carm, spec.order, shapes, spec.grid.samples)
    return Plan(path, spec, lab_path, object_path, carm, instrument, tuple(poses), tuple(ordered), seen)
