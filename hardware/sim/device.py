"""The simulated C-arm, table, camera and modality as one stateful device with motion in (scaled) time.

Both the in-process backend (``hardware.sim.backend``) and the protocol server (``hardware.sim.server``) drive this
class, so the two paths share one behaviour: axes travel at the C-arm model's speeds (times ``time_scale``; 0 makes
motion instant), each move lands off the commanded position by the positioning-error knobs, read-backs carry
encoder noise, and an exposure renders the X-ray at the true state and builds its DICOM dataset.

Thread-safe: the server calls it from one thread per connection.
"""

from __future__ import annotations

import datetime as _dt
import threading
import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Callable

import numpy as np
from pydicom.dataset import Dataset
from pydicom.uid import generate_uid

from xray6d.calibration.frames import Pose, make_transform
from xray6d.calibration.instrument import InstrumentModel
from xray6d.calibration.ct import T_ISO_FROM_PATIENT
from xray6d.calibration.targets import Dome, Target, load_scene_object
from xray6d.hardware.sim.cbct import build_ct_series, cbct_volume
from xray6d.hardware.sim.dicom import UID_PREFIX, build_xa_dataset
from xray6d.hardware.sim.lab import Placement, SimulatedLab, truth_record
from xray6d.hardware.sim.kinematics import clip_to_limits, encoder_noise, positioning_error
from xray6d.hardware.state import CARM_AXES, TABLE_AXES, RigState, check_axes, travel_time_s


class SimRefused(Exception):
    """The simulated device refuses a command; ``code`` is the SCPI error code it answers with."""

    def __init__(self, code: int, message: str):
        self.code = code
        super().__init__(message)


@dataclass
class _Motion:
    """Linear travel of a group of axes from ``start`` to ``end`` (true positions) over ``[t0, t0 + duration]``."""

    start: np.ndarray
    end: np.ndarray
    t0: float
    duration: float

    def at(self, t: float) -> np.ndarray:
        if self.duration <= 0 or t >= self.t0 + self.duration:
            return self.end.copy()
        return self.start + (self.end - self.start) * max(0.0, (t - self.t0) / self.duration)

    def moving(self, t: float) -> bool:
        return t < self.t0 + self.duration


@dataclass(frozen=True)
class Exposure:
    """One X-ray exposure: its SOP Instance UID, the DICOM dataset the modality sends, and the ground truth.

    :attr:`SimRig.exposures` keeps every exposure's truth but not its dataset (``None`` there): an overnight run of
    thousands of 1.4 MB frames must not pile up in the simulator's memory.
    """

    uid: str
    number: int
    dataset: Dataset | None
    truth: dict


class SimRig:
    """The whole simulated rig of one :class:`SimulatedLab`.

    Args:
        lab: the lab fixture with its knobs.
        seed: seeds positioning errors, encoder noise and image noise.
        time_scale: wall seconds per model second of motion and settling (0: instant).
        clock: monotonic clock in seconds (injectable for tests).
    """

    def __init__(self, lab: SimulatedLab, seed: int = 0, time_scale: float = 1.0,
                 clock: Callable[[], float] = time.monotonic, start: RigState | None = None):
        if time_scale < 0:
            raise ValueError("time_scale must be >= 0")
        self.lab = lab
        self.time_scale = float(time_scale)
        self._clock = clock
        self._rng = np.random.default_rng(seed)
        self._lock = threading.RLock()
        self._expose_lock = threading.Lock()  # one exposure at a time, numbered in order, whoever asks
        s = start or RigState(sid=lab.carm.sid_mm.min, fov=lab.carm.fov_diagonal_mm.max,
                              tz=lab.carm.table.iso_height_mm)
        check_axes(lab.carm, s.to_dict())
        now = clock()
        self._carm = _Motion(np.array(s.carm()), np.array(s.carm()), now, 0.0)
        self._table = _Motion(np.array(s.table()), np.array(s.table()), now, 0.0)
        self._carm_target = np.array(s.carm())
        self._table_target = np.array(s.table())
        self._placements: list[Placement] = []
        self._instruments: dict[str, InstrumentModel | Target] = {}
        self.phantom: Pose | None = None
        self.exposures: list[Exposure] = []
        self.last_cbct_truth: dict | None = None
        self.cbct_sweeps: list[dict] = []  # series and slice UIDs of every sweep, for the wire's XRAY:CBCT:LAST?
        self.study_uid = generate_uid(prefix=UID_PREFIX)
        self.series_uid = generate_uid(prefix=UID_PREFIX)
        self.identity = f"XRAY6D,CARM-SIM,{lab.name},1"

    def reseed(self, seed) -> None:
        """Restart the noise generator from ``seed`` (anything ``numpy.random.default_rng`` takes)."""
        with self._lock:
            self._rng = np.random.default_rng(seed)

    # -- motion ----

    def _start(self, group: str, target: tuple[float, ...]) -> None:
        axes = CARM_AXES if group == "carm" else TABLE_AXES
        values = dict(zip(axes, map(float, target)))
        try:
            check_axes(self.lab.carm, values)
        except ValueError as exc:
            raise SimRefused(-222, str(exc).replace("; nothing was sent", "")) from None
        with self._lock:
            now = self._clock()
            motion = self._carm if group == "carm" else self._table
            if motion.moving(now):
                raise SimRefused(-221, f"{group} axes are moving; wait for them to stop or send STOP")
            here = motion.at(now)
            end = clip_to_limits(self.lab.carm, axes,
                                 np.array(target, float) + positioning_error(self.lab.knobs, axes, self._rng))
            duration = travel_time_s(self.lab.carm, dict(zip(axes, here)), dict(zip(axes, end)))
            if duration > 0 or not np.array_equal(here, end):
                duration += self.lab.carm.settle_s
            new = _Motion(here, end, now, duration * self.time_scale)
            if group == "carm":
                self._carm, self._carm_target = new, np.array(target, float)
            else:
                self._table, self._table_target = new, np.array(target, float)

    def move_carm(self, rx: float, ry: float, rz: float, sid: float, fov: float) -> None:
        """Start moving the C-arm to absolute angles (deg), SID and FOV diagonal (mm)."""
        self._start("carm", (rx, ry, rz, sid, fov))

    def move_table(self, tx: float, ty: float, tz: float) -> None:
        """Start moving the table to an absolute position (mm)."""
        self._start("table", (tx, ty, tz))

    def stop(self, group: str | None = None) -> None:
        """Stop the C-arm, the table, or both (None) where they are now."""
        with self._lock:
            now = self._clock()
            for g in (("carm", "table") if group is None else (group,)):
                m = self._carm if g == "carm" else self._table
                here = m.at(now)
                if g == "carm":
                    self._carm, self._carm_target = _Motion(here, here, now, 0.0), here.copy()
                else:
                    self._table, self._table_target = _Motion(here, here, now, 0.0), here.copy()

    def moving(self, group: str) -> bool:
        with self._lock:
            return (self._carm if group == "carm" else self._table).moving(self._clock())

    def target(self, group: str) -> tuple[float, ...]:
        with self._lock:
            return tuple(float(v) for v in (self._carm_target if group == "carm" else self._table_target))

    def true_state(self) -> RigState:
        with self._lock:
            now = self._clock()
            c, t = self._carm.at(now), self._table.at(now)
        return RigState(*map(float, c), *map(float, t))

    def reported(self, group: str) -> tuple[float, ...]:
        """What the encoders read now: the true position plus encoder noise (SID and FOV exact)."""
        true = self.true_state()
        axes = CARM_AXES if group == "carm" else TABLE_AXES
        with self._lock:
            noise = encoder_noise(self.lab.knobs, axes, self._rng)
        return tuple(float(v) for v in np.array(true.carm() if group == "carm" else true.table()) + noise)

    # -- scene ----

    def place(self, instrument: str | Path | InstrumentModel | Target, T_board_from_obj: Pose) -> None:
        """Put an instrument or a calibration target on the board (the operator's job in a real lab); several may
        lie there at once. A path is loaded as :func:`xray6d.calibration.targets.load_scene_object` does."""
        if isinstance(instrument, (str, Path)):
            key = str(Path(instrument).resolve())
            if key not in self._instruments:
                self._instruments[key] = load_scene_object(instrument)
            instrument = self._instruments[key]
        with self._lock:
            self._placements.append(Placement(instrument, T_board_from_obj))

    def clear(self) -> None:
        with self._lock:
            self._placements.clear()

    def set_phantom(self, on: bool) -> None:
        """Lay the spine phantom under the board's centre (X-ray only) or take it away."""
        if on:
            w, h = self.lab.board.size_mm
            self.phantom = Pose(make_transform(np.diag([1.0, -1.0, -1.0]), [w / 2, h / 2, 1.0]), "board", "phantom")
        else:
            self.phantom = None

    # -- imaging ----

    def grab(self) -> np.ndarray:
        """The detector camera's current frame, (h, w) uint8."""
        true, xray = self.lab.representable_state(self.true_state())
        with self._lock:
            placements = list(self._placements)
        return self.lab.optical_at(true, xray, placements, self._rng)

    def expose(self) -> Exposure:
        """Fire one exposure at the current state; refused while any axis moves (a blurred, unlabeled frame)."""
        with self._expose_lock:
            return self._expose()

    def last_exposure(self) -> tuple[int, str]:
        """(exposures fired so far, the last one's SOP Instance UID or ""), counted once an exposure under way has
        fired. A C-arm takes its exposure commands one at a time, so a driver that gave up waiting on one and asks
        from a new connection learns whether it fired, rather than a count from before it (and fires twice)."""
        with self._expose_lock:
            exps = self.exposures
            return len(exps), exps[-1].uid if exps else ""

    def cbct(self) -> list[Dataset]:
        """A cone-beam CT of the calibration domes on the table at the current state: the slices' datasets; its truth
        (``truth/cbct.json``) is kept in :attr:`last_cbct_truth`. Refused while any axis moves."""
        with self._expose_lock, self._lock:
            now = self._clock()
            if self._carm.moving(now) or self._table.moving(now):
                raise SimRefused(-221, "CBCT refused while axes are moving")
            placements = list(self._placements)
        true = self.true_state()
        reported = RigState(*self.reported("carm"), *self.reported("table"))
        T_iso_from_board = self.lab.carm.T_iso_from_table(true.tx, true.ty, true.tz) @ self.lab.T_table_from_board
        domes = [(T_iso_from_board @ self.lab.physical(pl), pl.instrument) for pl in placements
                 if isinstance(pl.instrument, Dome)]
        if not domes:
            raise SimRefused(-230, "no calibration dome on the table; the simulated CBCT images domes only")
        hu, M = cbct_volume(domes, self.lab.knobs.cbct, self._rng)
        series = build_ct_series(hu, M, reported.table(), study_uid=self.study_uid, when=_dt.datetime.now())
        truth = {"series_uid": str(series[0].SeriesInstanceUID), "T_iso_from_patient": T_ISO_FROM_PATIENT.tolist(),
                 "T_iso_from_obj": [T.matrix.tolist() for T, _ in domes], "state_true": true.to_dict(),
                 "state_reported": reported.to_dict(), "voxel_mm": self.lab.knobs.cbct.voxel_mm}
        self.last_cbct_truth = truth
        self.cbct_sweeps.append({"series_uid": truth["series_uid"],
                                 "sop_uids": [str(ds.SOPInstanceUID) for ds in series]})
        return series

    def _expose(self) -> Exposure:
        with self._lock:
            now = self._clock()
            if self._carm.moving(now) or self._table.moving(now):
                raise SimRefused(-221, "exposure refused while axes are moving")
            placements = list(self._placements)
            number = len(self.exposures) + 1
        true, xray = self.lab.representable_state(self.true_state())
        rep = self.reported("carm") + self.reported("table")
        reported = replace(RigState(*rep), sid=true.sid, fov=true.fov)
        pixels, T_src_from_obj = self.lab.xray_at(true, xray, placements, self._rng, self.phantom)
        ds = build_xa_dataset(pixels, xray, reported.to_dict(), source_isocenter_mm=self.lab.carm.source_isocenter_mm,
                              study_uid=self.study_uid, series_uid=self.series_uid, instance_number=number,
                              when=_dt.datetime.now())
        T_src_from_board, T_cam_from_board = self.lab.poses(true, xray)
        commanded = RigState(*self.target("carm"), *self.target("table"))
        truth = truth_record(self.lab.true_projection(true, xray), commanded, true, reported, T_src_from_board,
                             T_cam_from_board, T_src_from_obj,
                             sop_instance_uid=str(ds.SOPInstanceUID),
                             objects=[pl.instrument.name for pl in placements],
                             T_board_from_obj=[self.lab.physical(pl).matrix.tolist() for pl in placements],
                             phantom=self.phantom is not None)
        exp = Exposure(str(ds.SOPInstanceUID), number, ds, truth)
        with self._lock:
            self.exposures.append(replace(exp, dataset=None))
        return exp
