"""The simulated modality's sending side: DICOM C-STORE of each exposure (XA) and CBCT slice (CT) to the configured
storage SCP.

Images go out from a background thread, in order, over one association that is kept open between exposures (as a
modality does during a run) and re-opened after a failure. An image that cannot be sent after the retries is dropped
and logged: on the receiving side this is a lost image, which the acquisition must handle anyway.
"""

from __future__ import annotations

import logging
import queue
import threading
import time

from pydicom.dataset import Dataset
from pydicom.uid import CTImageStorage, ExplicitVRLittleEndian
from pynetdicom import AE

from xray6d.hardware.sim.dicom import XA_SOP_CLASS

log = logging.getLogger(__name__)


class CStoreSender:
    """Send datasets by C-STORE to ``host:port`` (AE title ``called_ae``) from a background thread."""

    def __init__(self, host: str, port: int, called_ae: str = "XRAY6D", calling_ae: str = "CARMSIM",
                 retries: int = 3, backoff_s: float = 0.1):
        self.host, self.port, self.called_ae = host, int(port), called_ae
        self.retries, self.backoff_s = retries, backoff_s
        self._ae = AE(ae_title=calling_ae)
        self._ae.add_requested_context(XA_SOP_CLASS, ExplicitVRLittleEndian)
        self._ae.add_requested_context(CTImageStorage, ExplicitVRLittleEndian)  # the CBCT's slices
        self._ae.acse_timeout = self._ae.dimse_timeout = self._ae.network_timeout = 10
        self._assoc = None
        self._queue: queue.Queue[Dataset | None] = queue.Queue()
        self.sent = 0
        self.dropped = 0
        self._thread = threading.Thread(target=self._run, name="cstore-sender", daemon=True)
        self._thread.start()

    def send(self, ds: Dataset) -> None:
        self._queue.put(ds)

    def _associate(self):
        if self._assoc is None or not self._assoc.is_established:
            assoc = self._ae.associate(self.host, self.port, ae_title=self.called_ae)
            if not assoc.is_established:
                raise ConnectionError(f"no association with {self.called_ae}@{self.host}:{self.port}")
            self._assoc = assoc
        return self._assoc

    def _send_one(self, ds: Dataset) -> None:
        for attempt in range(self.retries + 1):
            try:
                status = self._associate().send_c_store(ds)
                if status and status.Status == 0x0000:
                    self.sent += 1
                    return
                code = getattr(status, "Status", None)
                raise ConnectionError(f"C-STORE status {code if code is None else hex(code)}")
            except Exception as exc:  # noqa: BLE001 - any failure: drop the association, retry
                log.warning("C-STORE of %s failed (attempt %d): %s", ds.SOPInstanceUID, attempt + 1, exc)
                if self._assoc is not None:
                    self._assoc.abort()
                    self._assoc = None
                time.sleep(self.backoff_s * 2 ** attempt)
        self.dropped += 1
        log.error("dropped image %s after %d attempts", ds.SOPInstanceUID, self.retries + 1)

    def _run(self) -> None:
        while True:
            ds = self._queue.get()
            try:
                if ds is None:
                    return
                self._send_one(ds)
            finally:
                self._queue.task_done()

    def close(self, timeout_s: float = 10.0) -> None:
        """Send what is queued (up to ``timeout_s``), then release the association."""
        self._queue.put(None)
        self._thread.join(timeout_s)
        if self._assoc is not None and self._assoc.is_established:
            self._assoc.release()
        self._assoc = None
