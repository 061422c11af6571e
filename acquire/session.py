"""The session folder on disk (DESIGN §7): writer for ``acquire run``, reader for labeling.

    SESSION/
      plan.yaml        the resolved plan (defaults filled in, file references absolute)
      session.json     plan digest, frame count, one entry per run (backend, device identities, start, end)
      frames.jsonl     the journal: one JSON object per line, appended after the frame's files are durable
      xray/<id>.dcm    optical/<id>.png    truth/<id>.json, truth/rig.json (simulated runs only)
      ct/NNNN.dcm, ct/cbct.json   a CBCT series (dome calibration plans), truth/cbct.json

Every file is written to a temporary name, fsynced and renamed, and the journal line is appended (and fsynced) only
after that, so a frame that has a line has complete files; a run killed at any point leaves at worst files without a
line (redone on resume, overwriting them atomically), stray temporaries (removed on resume) and a torn last line
(cut off on resume). A lock file keeps two runs from writing one session.
"""

from __future__ import annotations

import datetime as _dt
import fcntl
import json
import os
import shutil
from dataclasses import dataclass
from pathlib import Path

import yaml
from pydicom.dataset import Dataset

from xray6d.atomic import atomic_open, write_bytes_atomic
from xray6d.config import yaml_load
from xray6d.errors import ConfigError, Xray6dError

JOURNAL = "frames.jsonl"
CT_FOLDER = "ct"  # the CBCT series of a dome session, with CT_RECORD
CT_RECORD = "cbct.json"
SUBFOLDERS = ("xray", "optical", "truth")


class SessionError(Xray6dError):
    """The session folder cannot be created, resumed or read as asked."""


def _now() -> str:
    return _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds")


def _json(obj) -> bytes:
    return (json.dumps(obj, indent=1) + "\n").encode()


def read_journal(path: Path, repair: bool = False) -> list[dict]:
    """The journal's records in order. A torn last line (a run killed mid-append) is dropped, and with ``repair``
    cut from the file; a malformed line anywhere else is an error naming the line."""
    if not path.exists():
        return []
    data = path.read_bytes()
    lines = data.split(b"\n")
    records = []
    for i, line in enumerate(lines):
        if not line:
            continue
        last = i == len(lines) - 1  # no newline after it: the append did not finish
        try:
            rec = json.loads(line)
            if not isinstance(rec, dict) or "frame" not in rec or "status" not in rec:
                raise ValueError("not a frame record")
        except ValueError as exc:
            if last:
                break
            raise SessionError(f"{path}: line {i + 1} is not a frame record ({exc})") from None
        if last:
            break  # complete JSON but no terminator: treat as torn too, the frame is redone
        records.append(rec)
    if repair:
        good = b"".join(ln + b"\n" for ln in lines[:len(lines) - 1] if ln)
        if good != data:
            with open(path, "r+b") as fh:
                fh.truncate(len(good))
                fh.flush()
                os.fsync(fh.fileno())
    return records


def _fsync_dir(folder: Path) -> None:
    fd = os.open(folder, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _read_meta(path: Path) -> dict:
    try:
        meta = json.loads(path.read_bytes())
    except (ValueError, UnicodeDecodeError):
        raise SessionError(f"{path}: not the JSON session record acquire run writes; the session cannot be "
                           "resumed (its frames and journal are untouched)") from None
    if not isinstance(meta, dict) or not isinstance(meta.get("runs", []), list):
        raise SessionError(f"{path}: not a session record (expected plan_digest, frames_planned and runs)")
    meta.setdefault("runs", [])
    return meta


def _damage(folder: Path, record: dict) -> str | None:
    """Why a frame journaled ok cannot count as done (a file missing, truncated, or another image), or None."""
    files = record.get("files")
    if not isinstance(files, dict) or "xray" not in files:
        return "no files recorded"
    sizes = record.get("sizes") or {}
    for kind, rel in files.items():
        p = folder / str(rel)
        if not p.is_file():
            return f"{rel} missing"
        size = p.stat().st_size
        if (kind in sizes and size != sizes[kind]) or size == 0:
            return f"{rel} is {size} bytes, journaled {sizes.get(kind, 'non-empty')}"
    uid = record.get("sop_instance_uid")
    if uid is not None:
        import pydicom

        try:
            got = pydicom.dcmread(folder / files["xray"], stop_before_pixels=True,
                                  specific_tags=["SOPInstanceUID"]).get("SOPInstanceUID")
        except Exception:  # noqa: BLE001 - any unreadable header is damage
            return f"{files['xray']} unreadable"
        if str(got) != uid:
            return f"{files['xray']} holds another image (SOP Instance UID {got})"
    return None


class SessionWriter:
    """Write one session folder; create it with :meth:`create` or continue it with :meth:`resume`."""

    def __init__(self, folder: Path, meta: dict, records: list[dict]):
        self.folder = folder
        self.meta = meta
        self.done: dict[str, dict] = {r["frame"]: r for r in records}
        self.redo: dict[str, str] = {}  # frames a resume found damaged (or failed, with retry), and why
        self._lock = open(folder / "session.lock", "a+b")  # noqa: SIM115 - held for the writer's lifetime
        try:
            fcntl.flock(self._lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            self._lock.close()
            raise SessionError(f"{folder}: another run is writing this session") from None
        # close() removes the lock file; a run that opened it just before may hold a lock on the removed file,
        # so the lock counts only where the name is still the file locked.
        try:
            same = os.stat(folder / "session.lock").st_ino == os.fstat(self._lock.fileno()).st_ino
        except FileNotFoundError:
            same = False
        if not same:
            self._lock.close()
            raise SessionError(f"{folder}: another run was writing this session just now; try again") from None
        self._journal = open(folder / JOURNAL, "ab")  # noqa: SIM115

    @classmethod
    def create(cls, folder: str | Path, resolved_plan: dict, digest: str, n_frames: int) -> "SessionWriter":
        """A new session folder, built as a hidden sibling and renamed into place: a run killed while creating it
        leaves no half-made session (only a ``.NAME.*.creating`` folder, removed by the next create)."""
        folder = Path(folder)
        if folder.exists() and (not folder.is_dir() or any(folder.iterdir())):
            raise SessionError(f"{folder}: output folder exists and is not empty; choose a new folder, or "
                               f"continue it with --resume {folder}")
        above = folder.parent
        while not above.exists() and above != above.parent:
            above = above.parent
        if not above.is_dir():
            raise SessionError(f"{above}: is a file, not a folder; choose another --out")
        folder.parent.mkdir(parents=True, exist_ok=True)
        for stale in folder.parent.glob(f".{folder.name}.*.creating"):
            shutil.rmtree(stale, ignore_errors=True)
        tmp = folder.parent / f".{folder.name}.{os.getpid()}.creating"
        try:
            tmp.mkdir()
            for sub in SUBFOLDERS:
                (tmp / sub).mkdir()
            write_bytes_atomic(tmp / "plan.yaml", yaml.safe_dump(resolved_plan, sort_keys=False).encode())
            meta = {"plan_name": resolved_plan.get("name"), "plan_digest": digest, "frames_planned": n_frames,
                    "created": _now(), "runs": []}
            write_bytes_atomic(tmp / "session.json", _json(meta))
            os.replace(tmp, folder)  # replaces an empty folder of that name, atomically
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise
        _fsync_dir(folder.parent)
        return cls(folder, meta, [])

    @classmethod
    def resume(cls, folder: str | Path, digest: str | None = None, frame_ids=None,
               retry_failed: bool = False) -> "SessionWriter":
        """Continue a session; ``digest``: the plan's, which must be the one the session was started with.

        The journal is verified, not trusted: a line naming a frame the plan does not have (``frame_ids``) or a
        status other than ok/failed is an error; a frame journaled ok whose files are missing, of another size than
        recorded, or whose DICOM carries another SOP Instance UID is redone (:attr:`redo` says which), and so are
        frames journaled failed when ``retry_failed``. Temporaries of killed writes are removed.
        """
        folder = Path(folder)
        meta_path = folder / "session.json"
        if not meta_path.is_file():
            raise SessionError(f"{folder}: not a session folder (no session.json)")
        meta = _read_meta(meta_path)
        if digest is not None and meta.get("plan_digest") != digest:
            raise SessionError(f"{folder}: --plan differs from the plan this session was started with "
                               f"({folder / 'plan.yaml'}); resume without --plan, or start a new session")
        records = read_journal(folder / JOURNAL, repair=True)
        known = None if frame_ids is None else set(frame_ids)
        for n, r in enumerate(records, 1):
            if known is not None and r["frame"] not in known:
                raise SessionError(f"{folder / JOURNAL}: record {n} names frame {str(r['frame'])[:40]!r}, which "
                                   "the plan does not have; this journal is not this plan's")
            if r["status"] not in ("ok", "failed"):
                raise SessionError(f"{folder / JOURNAL}: record {n} has status {str(r['status'])[:20]!r}; allowed: "
                                   "ok, failed")
        for tmp in folder.glob(".*.tmp"):
            tmp.unlink()  # session.json or plan.yaml temporaries of a killed write
        writer = cls(folder, meta, [])
        done = {r["frame"]: r for r in records}
        writer.redo = {}
        for fid, r in list(done.items()):
            why = _damage(folder, r) if r["status"] == "ok" else ("failed" if retry_failed else None)
            if why is not None:
                writer.redo[fid] = why
                del done[fid]
        writer.done = done
        if (folder / (CT_FOLDER + ".partial")).exists():
            shutil.rmtree(folder / (CT_FOLDER + ".partial"))  # a CBCT write that was killed: scanned again
        for sub in SUBFOLDERS:
            (folder / sub).mkdir(exist_ok=True)
            for tmp in (folder / sub).glob(".*.tmp"):
                tmp.unlink()  # a temporary left by a killed write; its frame has no journal line
        return writer

    def begin_run(self, info: dict) -> None:
        self.meta["runs"].append({"started": _now(), **info})
        write_bytes_atomic(self.folder / "session.json", _json(self.meta))

    def end_run(self, summary: dict) -> None:
        self.meta["runs"][-1].update({"ended": _now(), **summary})
        write_bytes_atomic(self.folder / "session.json", _json(self.meta))

    def write_frame(self, frame_id: str, optical_png: bytes, dataset: Dataset, truth: dict | None
                    ) -> tuple[dict, dict]:
        """Write the frame's files durably; returns their names relative to the session folder and their sizes in
        bytes (journaled, so that a resume can tell a complete file from a damaged one)."""
        files = {"xray": f"xray/{frame_id}.dcm", "optical": f"optical/{frame_id}.png"}
        with atomic_open(self.folder / files["xray"]) as fh:
            dataset.save_as(fh, enforce_file_format=True)
        write_bytes_atomic(self.folder / files["optical"], optical_png)
        if truth is not None:
            files["truth"] = f"truth/{frame_id}.json"
            write_bytes_atomic(self.folder / files["truth"], _json(truth))
        return files, {k: (self.folder / v).stat().st_size for k, v in files.items()}

    @property
    def has_ct(self) -> bool:
        return (self.folder / CT_FOLDER / CT_RECORD).is_file()

    def write_ct(self, datasets: list[Dataset], record: dict, truth: dict | None) -> None:
        """Write a CBCT series as ``ct/0001.dcm`` ... with ``ct/cbct.json`` (state, series UID, files): built in
        ``ct.partial/`` and renamed, so ``ct/`` is complete or absent."""
        partial = self.folder / (CT_FOLDER + ".partial")
        if partial.exists():
            shutil.rmtree(partial)
        partial.mkdir()
        files = []
        for k, ds in enumerate(datasets):
            name = f"{k + 1:04d}.dcm"
            with atomic_open(partial / name) as fh:
                ds.save_as(fh, enforce_file_format=True)
            files.append(name)
        write_bytes_atomic(partial / CT_RECORD, _json(record | {"files": files}))
        if truth is not None:
            write_bytes_atomic(self.folder / "truth" / "cbct.json", _json(truth))
        os.replace(partial, self.folder / CT_FOLDER)
        _fsync_dir(self.folder)

    def write_rig_truth(self, truth: dict) -> None:
        write_bytes_atomic(self.folder / "truth" / "rig.json", _json(truth))

    def append(self, record: dict) -> None:
        """Append one journal line and make it durable; the frame counts as done from here on."""
        line = (json.dumps(record, separators=(",", ":")) + "\n").encode()
        self._journal.write(line)
        self._journal.flush()
        os.fsync(self._journal.fileno())
        self.done[record["frame"]] = record

    def close(self) -> None:
        """Close the journal and give up the session: its lock file goes (removed while still held, so that
        no other run sees a stale one)."""
        self._journal.close()
        (self.folder / "session.lock").unlink(missing_ok=True)
        self._lock.close()


@dataclass(frozen=True)
class SessionReader:
    """A session as labeling reads it: the resolved plan, the run metadata, and the journal."""

    folder: Path
    plan: dict
    meta: dict
    frames: tuple[dict, ...]

    @classmethod
    def open(cls, folder: str | Path) -> "SessionReader":
        folder = Path(folder)
        for name in ("plan.yaml", "session.json"):
            if not (folder / name).is_file():
                raise SessionError(f"{folder}: not a session folder (no {name})")
        try:
            plan = yaml_load((folder / "plan.yaml").read_text())
        except yaml.YAMLError as exc:
            raise ConfigError(folder / "plan.yaml", "<yaml>", f"not valid YAML: {exc}") from None
        meta = _read_meta(folder / "session.json")
        # A frame redone on resume has a later line; the last one is the frame.
        last = {r["frame"]: r for r in read_journal(folder / JOURNAL)}
        return cls(folder, plan, meta, tuple(last.values()))

    @property
    def ct_folder(self) -> Path | None:
        """The CBCT series folder, or None when the session has none."""
        f = self.folder / CT_FOLDER
        return f if (f / CT_RECORD).is_file() else None

    def ct_record(self) -> dict:
        f = self.ct_folder
        if f is None:
            raise SessionError(f"{self.folder}: no CBCT series ({CT_FOLDER}/{CT_RECORD}); run a plan with a cbct: "
                               "section, e.g. fixtures/plans/calib_dome.yaml")
        return json.loads((f / CT_RECORD).read_text())

    def path(self, record: dict, kind: str) -> Path:
        return self.folder / record["files"][kind]

    def resolved_plan(self):
        """The session's ``plan.yaml`` validated into a :class:`xray6d.acquire.plan.Plan` (raises its errors)."""
        from xray6d.acquire.plan import load_plan

        return load_plan(self.folder / "plan.yaml")
