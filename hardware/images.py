"""X-ray image delivery: a DICOM storage SCP (C-STORE), and a watched export folder for systems that only write files.

Both hand out images by SOP Instance UID, the identity the exposure command answers with, so an image is matched to
the exposure that caused it and not to whichever file came next. A duplicate C-STORE of an image already received or
handed out is counted and dropped; an image that never comes raises :class:`ImageNotReceived` after the timeout.
"""

from __future__ import annotations

import logging
import threading
import time
from pathlib import Path

import pydicom
from pydicom.dataset import Dataset
from pydicom.errors import InvalidDicomError
from pynetdicom import AE, ALL_TRANSFER_SYNTAXES, StoragePresentationContexts, evt

from xray6d.hardware.devices import XrayImages
from xray6d.hardware.errors import DeviceError, ImageNotReceived

log = logging.getLogger(__name__)


class Inbox:
    """Datasets by UID with a condition to wait on; remembers what was handed out, to drop late duplicates."""

    def __init__(self):
        self._cond = threading.Condition()
        self._waiting: dict[str, Dataset] = {}
        self._claimed: set[str] = set()
        self.received = 0
        self.duplicates = 0

    def put(self, uid: str, ds: Dataset) -> None:
        with self._cond:
            if uid in self._waiting or uid in self._claimed:
                self.duplicates += 1
                return
            self._waiting[uid] = ds
            self.received += 1
            self._cond.notify_all()

    def take(self, uid: str, timeout_s: float, where: str, poll=None, poll_s: float = 0.1) -> Dataset:
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while uid not in self._waiting:
                left = deadline - time.monotonic()
                if left <= 0:
                    raise ImageNotReceived(f"{where}: no image with SOP Instance UID {uid} within {timeout_s:g} s")
                if poll is not None:
                    self._cond.release()
                    try:
                        poll()
                    finally:
                        self._cond.acquire()
                    if uid in self._waiting:
                        break
                self._cond.wait(min(left, poll_s) if poll is not None else left)
            self._claimed.add(uid)
            return self._waiting.pop(uid)

    def unclaimed(self) -> list[str]:
        with self._cond:
            return list(self._waiting)


class StorageSCP(XrayImages):
    """A C-STORE receiver bound to ``host:port`` (port 0: a free one; see :attr:`address`).

    Accepts every storage SOP class in every transfer syntax pydicom knows, since real modalities may send
    compressed images; decoding is the reader's business.
    """

    def __init__(self, host: str = "127.0.0.1", port: int = 104, ae_title: str = "XRAY6D"):
        self.ae_title = ae_title
        self._inbox = Inbox()
        ae = AE(ae_title=ae_title)
        for cx in StoragePresentationContexts:
            ae.add_supported_context(cx.abstract_syntax, ALL_TRANSFER_SYNTAXES)
        ae.maximum_pdu_size = 0  # no limit: fewer, larger PDUs for 1.4 MB frames
        self._ae = ae
        try:
            self._server = ae.start_server((host, port), block=False,
                                           evt_handlers=[(evt.EVT_C_STORE, self._on_store)])
        except OSError as exc:
            raise DeviceError(f"storage SCP cannot listen on {host}:{port}: {exc.strerror}") from None
        self.address: tuple[str, int] = self._server.server_address[:2]

    def _on_store(self, event) -> int:
        try:
            ds = event.dataset
            ds.file_meta = event.file_meta
        except Exception as exc:  # noqa: BLE001 - a broken dataset is refused, not fatal to the server
            log.warning("C-STORE with an undecodable dataset refused: %s", exc)
            return 0xC210  # cannot understand
        self._inbox.put(str(ds.SOPInstanceUID), ds)
        return 0x0000

    @property
    def received(self) -> int:
        return self._inbox.received

    @property
    def duplicates(self) -> int:
        return self._inbox.duplicates

    def unclaimed(self) -> list[str]:
        """UIDs of images that arrived but were never asked for (e.g. exposures fired outside a run)."""
        return self._inbox.unclaimed()

    def wait_for(self, uid: str, timeout_s: float) -> Dataset:
        host, port = self.address
        return self._inbox.take(uid, timeout_s, f"storage SCP {self.ae_title}@{host}:{port}")

    def close(self) -> None:
        self._server.shutdown()
        self._ae.shutdown()


class ExportFolder(XrayImages):
    """Images that a modality writes into a folder (the fallback for systems without C-STORE).

    Polled, not watched by the OS, so that network shares work too. A file still being written does not parse and is
    tried again at the next poll; files are indexed by their SOP Instance UID.
    """

    def __init__(self, folder: str | Path, poll_s: float = 0.1, pattern: str = "*"):
        self.folder = Path(folder)
        if not self.folder.is_dir():
            raise DeviceError(f"{self.folder}: export folder does not exist")
        self.poll_s, self.pattern = poll_s, pattern
        self._inbox = Inbox()
        self._seen: dict[Path, tuple[int, float]] = {}
        self._lock = threading.Lock()

    def scan(self) -> None:
        with self._lock:
            for path in sorted(self.folder.glob(self.pattern)):
                if not path.is_file() or path.name.startswith("."):
                    continue
                st = path.stat()
                if self._seen.get(path) == (st.st_size, st.st_mtime):
                    continue
                try:
                    ds = pydicom.dcmread(path)
                    uid = str(ds.SOPInstanceUID)
                except (InvalidDicomError, AttributeError, EOFError, OSError, ValueError):
                    continue  # not (yet) a complete DICOM file: look again when it changes
                self._seen[path] = (st.st_size, st.st_mtime)
                self._inbox.put(uid, ds)

    def wait_for(self, uid: str, timeout_s: float) -> Dataset:
        return self._inbox.take(uid, timeout_s, f"export folder {self.folder}", poll=self.scan, poll_s=self.poll_s)
