"""Drivers for the SCPI line protocol (docs/protocol.md) over ``serial.serial_for_url``.

One :class:`ScpiLink` serves a serial port (``/dev/ttyUSB0``) or a TCP socket (``socket://127.0.0.1:5025``). Every
read has a timeout. What is safe to repeat is repeated, with bounded exponential backoff, after a timeout, a garbled
reply, a disconnect or a transient device error (-240), and the link reconnects and drains the device's error queue
first:

- queries without side effects, and absolute moves (sending the same target twice is harmless, but the driver
  first asks the device for its target ``TARG?``, since the move may already have been accepted and be under way);
- an exposure is never repeated blindly: after a failed ``XRAY:EXP?`` the driver reads the exposure counter, and only
  if no exposure happened does it fire again; if it cannot tell, it raises :class:`ExposureUncertain`.

Device refusals that retrying cannot fix (out of range, settings conflict, unknown command) raise
:class:`DeviceRefused` with the SCPI code and message.
"""

from __future__ import annotations

import contextlib

import json
import logging
import threading
import time
from typing import Callable

import cv2
import numpy as np
import serial

from xray6d.calibration.carm import CarmModel
from xray6d.hardware.devices import Camera, Carm, Table
from xray6d.hardware.errors import CameraError, DeviceRefused, ExposureUncertain, LinkError
from xray6d.hardware.protocol import (MAX_LINE, TRANSIENT_CODES, ProtocolError, Reply, encode_command,
                                     parse_error_entry, parse_reply)

log = logging.getLogger(__name__)

#: Longest binary block accepted (a 16-bit 2k x 2k frame as PNG fits easily).
MAX_BLOCK = 64 * 1024 * 1024


class _Retryable(Exception):
    """One exchange failed in a way that leaves the link state unknown (timeout, garbage, disconnect)."""


class ScpiLink:
    """A line-protocol connection with timeouts, reconnects and bounded retries.

    Args:
        url: anything ``serial.serial_for_url`` opens: a device path or ``socket://host:port``.
        timeout_s: longest wait for any one reply.
        retries: further attempts after the first for what is safe to retry.
        backoff_s, backoff_max_s: first and largest pause before a retry (doubling in between).
        baudrate: for serial ports; ignored by sockets.
    """

    def __init__(self, url: str, *, timeout_s: float = 1.0, retries: int = 4, backoff_s: float = 0.02,
                 backoff_max_s: float = 1.0, baudrate: int = 115200,
                 opener: Callable[..., serial.SerialBase] = serial.serial_for_url):
        self.url = url
        self.timeout_s, self.retries = timeout_s, retries
        self.backoff_s, self.backoff_max_s = backoff_s, backoff_max_s
        self.baudrate = baudrate
        self._opener = opener
        self._port: serial.SerialBase | None = None
        self.errors_seen: list[tuple[int, str]] = []  # drained from the device's error queue, oldest first
        self.reconnects = 0
        self._dirty = False  # a failed exchange may have left a late reply in flight: reconnect before the next
        # Drivers that share one port (a C-arm and a table on one UART) take turns: one command and its reply,
        # with its retries and error drain, at a time.
        self._mutex = threading.RLock()
        self.open()

    # -- transport ----

    def open(self) -> None:
        try:
            self._port = self._opener(self.url, baudrate=self.baudrate, timeout=self.timeout_s,
                                      write_timeout=self.timeout_s)
        except (serial.SerialException, OSError, ValueError) as exc:
            self._port = None
            raise LinkError(f"{self.url}: cannot open: {exc}") from None

    def close(self) -> None:
        port, self._port = self._port, None
        if port is None:
            return
        sock = getattr(port, "_socket", None)
        if sock is not None:
            # pyserial's socket:// close sleeps 0.3 s "for quick reconnects"; a driver reconnecting after a fault
            # would lose that every time, so the socket is closed here and the port marked closed.
            try:
                sock.close()
            finally:
                port._socket = None
                port.is_open = False
        else:
            port.close()

    def reconnect(self) -> None:
        """Close and reopen; then throw away anything already buffered (a late reply to a timed-out command)."""
        self.close()
        self.reconnects += 1
        self.open()
        self._port.reset_input_buffer()

    def _readline(self) -> bytes:
        port = self._port
        line = port.read_until(b"\n", MAX_LINE + 1)
        if not line.endswith(b"\n"):
            raise _Retryable(f"no complete reply within {self.timeout_s:g} s (got {line[:40]!r})")
        return line

    def _read_exact(self, n: int) -> bytes:
        data = self._port.read(n)
        if len(data) != n:
            raise _Retryable(f"reply cut short: {len(data)} of {n} bytes within {self.timeout_s:g} s")
        return data

    def _exchange(self, line: bytes, block: bool = False) -> Reply | bytes:
        """Send one command and read its one reply; a block reply comes back as bytes."""
        if self._dirty or self._port is None:
            try:
                self.reconnect()
            except LinkError as exc:
                raise _Retryable(str(exc)) from None
            self._dirty = False
        try:
            return self._exchange_clean(line, block)
        except _Retryable:
            self._dirty = True
            raise

    def _exchange_clean(self, line: bytes, block: bool) -> Reply | bytes:
        try:
            self._port.write(line)
            if not block:
                return parse_reply(self._readline())
            first = self._read_exact(1)
            if first != b"#":
                return parse_reply(first + self._readline())
            ndig = self._read_exact(1)
            if not ndig.isdigit() or ndig == b"0":
                raise _Retryable(f"garbled block header {first + ndig!r}")
            digits = self._read_exact(int(ndig))
            if not digits.isdigit() or int(digits) > MAX_BLOCK:
                raise _Retryable(f"garbled block length {digits!r}")
            payload = self._read_exact(int(digits) + 1)
            if payload[-1:] != b"\n":
                raise _Retryable("block not followed by its line terminator")
            return payload[:-1]
        except ProtocolError as exc:
            raise _Retryable(str(exc)) from None
        except (serial.SerialException, OSError) as exc:  # a disconnect, a write timeout
            raise _Retryable(f"link failed: {exc}") from None

    def _pause(self, attempt: int) -> None:
        time.sleep(min(self.backoff_max_s, self.backoff_s * 2 ** attempt))

    def recover(self, attempt: int) -> None:
        """Back off, reconnect and drain the error queue; failures here are left to the next attempt."""
        self._pause(attempt)
        try:
            self.reconnect()
        except LinkError as exc:
            log.warning("%s", exc)
            self._dirty = True
            return
        self._dirty = False
        self.drain_errors()

    def drain_errors(self, limit: int = 32) -> list[tuple[int, str]]:
        """Read ``SYST:ERR?`` until the queue is empty (best effort, one try per entry); returns what was read."""
        with self._mutex:
            return self._drain_errors(limit)

    def _drain_errors(self, limit: int) -> list[tuple[int, str]]:
        got = []
        for _ in range(limit):
            try:
                r = self._exchange(b"SYST:ERR?\n")
                code, msg = parse_error_entry(r.values)
            except (_Retryable, ProtocolError):
                break
            if code == 0:
                break
            got.append((code, msg))
        self.errors_seen.extend(got)
        return got

    # -- calls ----

    def _refusal(self, r: Reply, line: bytes) -> DeviceRefused:
        code, msg = r.error
        return DeviceRefused(code, msg, line.decode().strip())

    @contextlib.contextmanager
    def _reply_timeout(self, timeout_s: float | None):
        """Hold the link, and let replies take ``timeout_s`` instead of the link's timeout (None: unchanged)."""
        with self._mutex:
            if timeout_s is None:
                yield
                return
            old = self.timeout_s
            self.timeout_s = timeout_s
            if self._port is not None:
                self._port.timeout = timeout_s
            try:
                yield
            finally:
                self.timeout_s = old
                if self._port is not None:
                    self._port.timeout = old

    def call(self, header: str, *args: float | str, n: int | None = None, block: bool = False,
             took_effect: Callable[[], bool] | None = None, timeout_s: float | None = None) -> Reply | bytes:
        """Send a command that is safe to repeat and return its reply, retrying as the module docstring says.

        ``n``: the number of values a query must answer (else the reply counts as garbled). ``took_effect``: asked
        after a failed attempt whether the command was carried out anyway (then no resend). ``timeout_s``: how
        long each reply may take, where it is longer than the link's (a camera frame).
        """
        with self._reply_timeout(timeout_s):
            return self._call(header, *args, n=n, block=block, took_effect=took_effect)

    def _call(self, header: str, *args: float | str, n: int | None, block: bool,
              took_effect: Callable[[], bool] | None) -> Reply | bytes:
        line = encode_command(header, *args)
        last = "no attempt"
        for attempt in range(self.retries + 1):
            if attempt and took_effect is not None:
                try:
                    if took_effect():
                        return Reply(ok=True)
                except (_Retryable, DeviceRefused, LinkError) as exc:
                    last = str(exc)
                    self.recover(attempt)
                    continue
            try:
                r = self._exchange(line, block)
            except _Retryable as exc:
                last = str(exc)
                self.recover(attempt)
                continue
            if isinstance(r, bytes):
                return r
            if r.error is not None:
                if r.error[0] in TRANSIENT_CODES:
                    last = f"{r.error[0]},\"{r.error[1]}\""
                    self._pause(attempt)
                    self.drain_errors()
                    continue
                self.drain_errors()
                raise self._refusal(r, line)
            if block:
                last = f"expected a block, got {r}"
                self.recover(attempt)
                continue
            if header.endswith("?"):
                if r.ok or (n is not None and len(r.values) != n):
                    last = f"reply {r} does not fit {header}"
                    self.recover(attempt)
                    continue
            elif not r.ok:
                last = f"expected OK, got {r}"
                self.recover(attempt)
                continue
            return r
        raise LinkError(f"{self.url}: {line.decode().strip()} failed after {self.retries + 1} attempts: {last}")

    def query_numbers(self, header: str, n: int) -> tuple[float, ...]:
        r = self.call(header, n=n)
        if any(isinstance(v, str) for v in r.values):
            raise LinkError(f"{self.url}: {header} answered {r.values}, expected {n} numbers")
        return tuple(float(v) for v in r.values)

    def query_text(self, header: str) -> str:
        r = self.call(header)
        return ",".join(v if isinstance(v, str) else repr(v) for v in r.values)

    def exchange_once(self, header: str, *args: float | str, block: bool = False,
                      timeout_s: float | None = None) -> Reply | bytes:
        """One attempt, no retry: for commands that must not be repeated. Failures raise ``_Retryable``.
        ``timeout_s``: how long this one reply may take, where it is longer than the link's (a CBCT sweep)."""
        with self._reply_timeout(timeout_s):
            return self._exchange(encode_command(header, *args), block)


class _ScpiAxes:
    """Shared by the C-arm and table drivers: ``<prefix>:MOVE``, ``POS?``, ``TARG?``, ``MOV?``, ``STOP``."""

    prefix = ""

    def __init__(self, link: ScpiLink, model: CarmModel):
        super().__init__(model)
        self.link = link
        self.identity = link.query_text("*IDN?")

    def _move(self, target: dict[str, float]) -> None:
        values = [target[a] for a in self.axes]

        def accepted() -> bool:
            # A move that timed out may have been accepted: if the device already heads for this target, it did.
            targ = self.link.query_numbers(f"{self.prefix}:TARG?", len(self.axes))
            return bool(np.allclose(targ, values, rtol=0, atol=1e-6))

        self.link.call(f"{self.prefix}:MOVE", *values, took_effect=accepted)

    def is_moving(self) -> bool:
        (v,) = self.link.query_numbers(f"{self.prefix}:MOV?", 1)
        return v != 0

    def position(self) -> dict[str, float]:
        return dict(zip(self.axes, self.link.query_numbers(f"{self.prefix}:POS?", len(self.axes)), strict=True))

    def stop(self) -> None:
        self.link.call(f"{self.prefix}:STOP")

    def close(self) -> None:
        self.link.close()


class ScpiCarm(_ScpiAxes, Carm):
    """The C-arm over the line protocol. ``CARM:MOVE rx,ry,rz,sid,fov``; ``XRAY:EXP?`` answers the SOP UID;
    ``XRAY:CBCT?`` runs a cone-beam sweep and answers its slices' UIDs."""

    prefix = "CARM"
    #: A sweep and its reconstruction take a minute or two on a real C-arm; the reply waits that long.
    cbct_timeout_s = 600.0

    def cbct(self) -> list[str]:
        """Like an exposure, a sweep is never repeated blindly (dose): after a failed attempt the sweep counter
        (``XRAY:CBCT:LAST?``) tells whether it ran, and then its UIDs are taken from there."""

        def last() -> dict:
            return json.loads(self.link.call("XRAY:CBCT:LAST?", block=True))

        before = last()["count"]
        problem = ""
        for attempt in range(self.link.retries + 1):
            try:
                r = self.link.exchange_once("XRAY:CBCT?", block=True, timeout_s=self.cbct_timeout_s)
            except Exception as exc:  # noqa: BLE001 - whatever failed, find out whether the sweep ran
                problem, r = str(exc), None
            if isinstance(r, bytes):
                return list(json.loads(r)["sop_uids"])
            if r is not None and r.error is not None and r.error[0] not in TRANSIENT_CODES:
                self.link.drain_errors()
                raise DeviceRefused(r.error[0], r.error[1], "XRAY:CBCT?")
            self.link.recover(attempt)
            rec = last()
            if rec["count"] > before:
                return list(rec["sop_uids"])
        raise LinkError(f"{self.link.url}: XRAY:CBCT? failed after {self.link.retries + 1} attempts: {problem}")

    def expose(self) -> str:
        before = int(self.link.query_numbers("XRAY:COUN?", 1)[0])
        last = ""
        for attempt in range(self.link.retries + 1):
            try:
                r = self.link.exchange_once("XRAY:EXP?")
            except Exception as exc:  # noqa: BLE001 - whatever failed, find out whether it fired
                last = str(exc)
                r = None
            if r is not None and r.error is None and len(r.values) == 1 and isinstance(r.values[0], str):
                return r.values[0]
            if r is not None and r.error is not None and r.error[0] not in TRANSIENT_CODES:
                self.link.drain_errors()
                raise DeviceRefused(r.error[0], r.error[1], "XRAY:EXP?")
            if r is not None:
                last = f"reply {r}"
            self.link.recover(attempt)
            try:
                count, uid = self.link.call("XRAY:LAST?", n=2).values
            except (LinkError, DeviceRefused) as exc:
                raise ExposureUncertain(f"{self.link.url}: XRAY:EXP? failed ({last}) and the exposure counter "
                                        f"cannot be read ({exc}); not exposing again") from None
            if int(count) == before + 1:
                return str(uid)  # it fired; only the reply was lost
            if int(count) != before:
                raise ExposureUncertain(f"{self.link.url}: exposure counter went from {before} to {int(count)} "
                                        f"during one XRAY:EXP?; not exposing again")
        raise LinkError(f"{self.link.url}: XRAY:EXP? failed after {self.link.retries + 1} attempts, "
                        f"no exposure was made: {last}")


class ScpiTable(_ScpiAxes, Table):
    """The table over the line protocol: ``TABL:MOVE tx,ty,tz``."""

    prefix = "TABL"


class ScpiCamera(Camera):
    """A camera whose frames come over the line protocol as PNG blocks (``CAM:GRAB?``), as the simulator serves."""

    def __init__(self, link: ScpiLink, timeout_s: float | None = None):
        """``timeout_s``: how long a frame may take to arrive, where it is longer than the link's timeout (a
        rendered or encoded frame takes longer than a command's reply)."""
        self.link = link
        self.timeout_s = timeout_s
        self.identity = link.query_text("*IDN?")

    def grab(self) -> np.ndarray:
        for _ in range(self.link.retries + 1):
            data = self.link.call("CAM:GRAB?", block=True, timeout_s=self.timeout_s)
            img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
            if img is not None:
                return img
        raise CameraError(f"{self.link.url}: CAM:GRAB? kept delivering undecodable PNG data")

    def close(self) -> None:
        self.link.close()
