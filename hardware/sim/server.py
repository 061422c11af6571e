"""``carm-sim serve``: the simulated rig behind the line protocol (docs/protocol.md), on TCP or a pseudo-terminal.

One thread per connection; all of them drive the one :class:`SimRig`, so a C-arm driver and a table driver (and a
camera driver) may hold their own connections, as they would on separate serial lines. Each exposure is pushed by
C-STORE to the configured storage SCP. Faults (``hardware.sim.faults``) are injected per command line.
"""

from __future__ import annotations

import collections
import json
import logging
import os
import socket
import socketserver
import threading
import tty
from pathlib import Path
from typing import Callable

import numpy as np

from calibration.errors import Xray6dError
from calibration.frames import Pose, make_transform
from calibration.png import png_bytes
from calibration.rotations import euler_to_matrix
from hardware import protocol as P
from hardware.sim.cstore import CStoreSender
from hardware.sim.device import SimRefused, SimRig
from hardware.sim.faults import FaultInjector

log = logging.getLogger(__name__)

ERROR_QUEUE_DEPTH = 16


class _Close(Exception):
    """Close this connection now (an injected disconnect)."""


class ProtocolServer:
    """Answers the line protocol for one :class:`SimRig`.

    Args:
        sim: the simulated rig.
        faults: the fault injector (None: no faults).
        sender: where exposures go by C-STORE (None: nowhere; ``SIM:TRUTH?`` still describes them).
    """

    def __init__(self, sim: SimRig, faults: FaultInjector | None = None, sender: CStoreSender | None = None):
        self.sim = sim
        self.faults = faults or FaultInjector()
        self.sender = sender
        self._errors: collections.deque[tuple[int, str]] = collections.deque()
        self._lock = threading.Lock()
        self.lines_received = 0
        self.headers_received: collections.Counter[str] = collections.Counter()
        self._tcp: socketserver.ThreadingTCPServer | None = None
        self._threads: list[threading.Thread] = []
        self._stop = threading.Event()
        self._handlers: dict[tuple[str, bool], Callable[[tuple], bytes]] = {
            ("*IDN", True): lambda a: P.encode_values(sim.identity),
            ("*RST", False): self._rst,
            ("*CLS", False): self._cls,
            ("*OPC", True): lambda a: P.encode_values(0 if sim.moving("carm") or sim.moving("table") else 1),
            ("SYST:ERR", True): self._syst_err,
            ("CARM:MOVE", False): lambda a: self._move("carm", a, 5),
            ("TABL:MOVE", False): lambda a: self._move("table", a, 3),
            ("CARM:POS", True): lambda a: P.encode_values(*sim.reported("carm")),
            ("TABL:POS", True): lambda a: P.encode_values(*sim.reported("table")),
            ("CARM:TARG", True): lambda a: P.encode_values(*sim.target("carm")),
            ("TABL:TARG", True): lambda a: P.encode_values(*sim.target("table")),
            ("CARM:MOV", True): lambda a: P.encode_values(int(sim.moving("carm"))),
            ("TABL:MOV", True): lambda a: P.encode_values(int(sim.moving("table"))),
            ("CARM:STOP", False): lambda a: self._ok(sim.stop("carm")),
            ("TABL:STOP", False): lambda a: self._ok(sim.stop("table")),
            ("XRAY:EXP", True): self._expose,
            ("XRAY:COUN", True): lambda a: P.encode_values(len(sim.exposures)),
            ("XRAY:LAST", True): self._last,
            ("XRAY:CBCT", True): self._cbct,
            ("XRAY:CBCT:LAST", True): self._cbct_last,
            ("SIM:CBCT", True): self._cbct_truth,
            ("CAM:GRAB", True): self._grab,
            ("SIM:PLACE", False): self._place,
            ("SIM:CLEAR", False): lambda a: self._ok(sim.clear()),
            ("SIM:PHANT", False): self._phantom,
            ("SIM:TRUTH", True): self._truth,
            ("SIM:RIG", True): lambda a: P.encode_block(json.dumps(sim.lab.rig_truth()).encode()),
        }
        self._arity = {"CARM:MOVE": 5, "TABL:MOVE": 3, "SIM:PLACE": 7, "SIM:PHANT": 1}

    # -- the error queue ----

    def _push_error(self, code: int, message: str) -> bytes:
        with self._lock:
            if len(self._errors) >= ERROR_QUEUE_DEPTH:
                self._errors[-1] = (P.QUEUE_OVERFLOW, "Queue overflow")
            else:
                self._errors.append((code, message))
        return P.encode_error(code, message)

    def _syst_err(self, args) -> bytes:
        with self._lock:
            code, msg = self._errors.popleft() if self._errors else (P.NO_ERROR, "No error")
        return P.encode_values(code, msg)

    def _cls(self, args) -> bytes:
        with self._lock:
            self._errors.clear()
        return b"OK\n"

    def _rst(self, args) -> bytes:
        self.sim.stop()
        return self._cls(args)

    @staticmethod
    def _ok(_=None) -> bytes:
        return b"OK\n"

    # -- commands ----

    def _move(self, group: str, args, n: int) -> bytes:
        if any(isinstance(a, str) for a in args):
            raise SimRefused(P.DATA_TYPE_ERROR, "Data type error; positions are numbers")
        (self.sim.move_carm if group == "carm" else self.sim.move_table)(*args)
        return b"OK\n"

    def _expose(self, args) -> bytes:
        exp = self.sim.expose()
        if self.sender is not None:
            for _ in range(self.faults.cstore_copies()):
                self.sender.send(exp.dataset)
        return P.encode_values(exp.uid)

    def _cbct(self, args) -> bytes:
        """``XRAY:CBCT?``: a CBCT sweep at the current state; its slices follow by C-STORE; block: JSON with the
        sweep count, series and slice UIDs."""
        series = self.sim.cbct()
        if self.sender is not None:
            for ds in series:
                for _ in range(self.faults.cstore_copies()):
                    self.sender.send(ds)
        return self._cbct_last(())

    def _cbct_last(self, args) -> bytes:
        sweeps = self.sim.cbct_sweeps
        last = sweeps[-1] if sweeps else {"series_uid": "", "sop_uids": []}
        return P.encode_block(json.dumps({"count": len(sweeps), **last}).encode())

    def _cbct_truth(self, args) -> bytes:
        if self.sim.last_cbct_truth is None:
            raise SimRefused(P.SETTINGS_CONFLICT, "Settings conflict; no CBCT sweep yet")
        return P.encode_block(json.dumps(self.sim.last_cbct_truth).encode())

    def _last(self, args) -> bytes:
        exps = self.sim.exposures
        return P.encode_values(len(exps), exps[-1].uid if exps else "")

    def _grab(self, args) -> bytes:
        return P.encode_block(png_bytes(self.sim.grab()))

    def _truth(self, args) -> bytes:
        """``SIM:TRUTH?`` the last exposure, or ``SIM:TRUTH? "<uid>"`` a given one: JSON in a block."""
        exps = self.sim.exposures
        if args:
            if not isinstance(args[0], str):
                raise SimRefused(P.DATA_TYPE_ERROR, "Data type error; SIM:TRUTH? takes a quoted UID")
            found = [e for e in exps if e.uid == args[0]]
            if not found:
                raise SimRefused(P.DATA_OUT_OF_RANGE, f"Data out of range; no exposure {args[0]}")
            exp = found[0]
        elif exps:
            exp = exps[-1]
        else:
            raise SimRefused(P.SETTINGS_CONFLICT, "Settings conflict; no exposure yet")
        return P.encode_block(json.dumps(exp.truth).encode())

    def _place(self, args) -> bytes:
        """``SIM:PLACE "<instrument yaml>",tx,ty,tz,rx,ry,rz``: T_board_from_obj, mm and extrinsic xyz degrees."""
        path, *nums = args
        if not isinstance(path, str) or any(isinstance(v, str) for v in nums):
            raise SimRefused(P.DATA_TYPE_ERROR, "Data type error; SIM:PLACE \"<file>\",tx,ty,tz,rx,ry,rz")
        if not Path(path).is_file():
            raise SimRefused(P.FILE_NOT_FOUND, f"File name not found; {path}")
        T = make_transform(euler_to_matrix(np.radians(nums[3:]), "xyz"), nums[:3])
        try:
            self.sim.place(path, Pose(T, "board", "obj"))
        except Xray6dError as exc:
            raise SimRefused(P.DATA_OUT_OF_RANGE, f"Data out of range; {exc}") from None
        return b"OK\n"

    def _phantom(self, args) -> bytes:
        if args[0] not in (0.0, 1.0, "ON", "OFF"):
            raise SimRefused(P.DATA_OUT_OF_RANGE, "Data out of range; SIM:PHANT 0|1|ON|OFF")
        self.sim.set_phantom(args[0] in (1.0, "ON"))
        return b"OK\n"

    # -- one line ----

    def execute(self, cmd: P.Command) -> bytes:
        """The reply to one parsed command (errors also go to the error queue)."""
        self.headers_received[cmd.header + ("?" if cmd.query else "")] += 1
        handler = self._handlers.get((cmd.header, cmd.query))
        if handler is None:
            return self._push_error(P.COMMAND_ERROR, f"Command error; unknown {cmd.header}{'?' if cmd.query else ''}")
        want = self._arity.get(cmd.header, 0)
        if cmd.header == "SIM:TRUTH":
            want = min(len(cmd.args), 1)  # an optional UID
        if len(cmd.args) < want:
            return self._push_error(P.MISSING_PARAMETER, f"Missing parameter; {cmd.header} takes {want}")
        if len(cmd.args) > want:
            return self._push_error(P.PARAMETER_NOT_ALLOWED, f"Parameter not allowed; {cmd.header} takes {want}")
        try:
            return handler(cmd.args)
        except SimRefused as exc:
            text = str(exc)
            if ";" not in text:
                text = f"{_SCPI_TEXT.get(exc.code, 'Error')}; {text}"
            return self._push_error(exc.code, text)

    def respond(self, line: bytes) -> tuple[bytes | None, float]:
        """Reply to a line with faults applied: (reply or None for no reply, delay in seconds before it)."""
        with self._lock:
            self.lines_received += 1
        try:
            cmd = P.parse_command(line)
        except P.ProtocolError as exc:  # a malformed line has no header to fault
            return self._push_error(exc.code, f"{_SCPI_TEXT.get(exc.code, 'Error')}; {exc}"), 0.0
        fault = self.faults.link_fault(cmd.header + ("?" if cmd.query else ""))
        if fault == "disconnect":
            raise _Close()
        if fault == "error":
            return self._push_error(P.HARDWARE_ERROR, "Hardware error; transient, not carried out"), 0.0
        reply = self.execute(cmd)
        if fault == "timeout":
            return None, 0.0
        if fault == "stall":
            return reply, self.faults.spec.stall_s
        if fault == "garbled":
            return self.faults.garble(reply), 0.0
        return reply, 0.0

    # -- transports ----

    def _serve_stream(self, readline: Callable[[], bytes], write: Callable[[bytes], None]) -> None:
        while not self._stop.is_set():
            line = readline()
            if not line:
                return
            if len(line) > P.MAX_LINE or not line.endswith(b"\n"):
                if not line.endswith(b"\n") and len(line) <= P.MAX_LINE:
                    return  # EOF inside a line
                while line and not line.endswith(b"\n"):  # discard the rest of the over-long line
                    line = readline()
                write(self._push_error(P.INPUT_BUFFER_OVERRUN, "Input buffer overrun; line too long"))
                continue
            try:
                reply, delay = self.respond(line)
            except _Close:
                return
            if delay:
                self._stop.wait(delay)
            if reply is not None:
                write(reply)

    def serve_tcp(self, host: str = "127.0.0.1", port: int = 0) -> tuple[str, int]:
        """Listen on ``host:port`` (0: a free port) in the background; returns the bound address."""
        server = self

        class Handler(socketserver.StreamRequestHandler):
            def setup(self):
                super().setup()
                self.connection.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)

            def handle(self):
                def write(data: bytes) -> None:
                    self.wfile.write(data)

                try:
                    server._serve_stream(lambda: self.rfile.readline(P.MAX_LINE + 1), write)
                except (ConnectionError, OSError):
                    pass  # the client went away; its next connection starts afresh

        class TCP(socketserver.ThreadingTCPServer):
            daemon_threads = True
            allow_reuse_address = True

        self._tcp = TCP((host, port), Handler)
        t = threading.Thread(target=self._tcp.serve_forever, kwargs={"poll_interval": 0.1}, name="scpi-tcp",
                             daemon=True)
        t.start()
        self._threads.append(t)
        return self._tcp.server_address[:2]

    def serve_pty(self) -> str:
        """Serve on a new pseudo-terminal pair and return the path of its slave end (a 'serial port')."""
        master, slave = os.openpty()
        tty.setraw(slave)
        path = os.ttyname(slave)
        reader = os.fdopen(master, "rb", buffering=0)

        def readline() -> bytes:
            buf = bytearray()
            while not buf.endswith(b"\n") and len(buf) <= P.MAX_LINE:
                b = reader.read(1)
                if not b:
                    break
                buf += b
            return bytes(buf)

        def run() -> None:
            try:
                self._serve_stream(readline, lambda data: os.write(master, data))
            except OSError:
                pass
            finally:
                os.close(slave)  # kept open until now so that the pair survives clients coming and going

        t = threading.Thread(target=run, name="scpi-pty", daemon=True)
        t.start()
        self._threads.append(t)
        return path

    def shutdown(self) -> None:
        self._stop.set()
        if self._tcp is not None:
            self._tcp.shutdown()
            self._tcp.server_close()
        if self.sender is not None:
            self.sender.close()


_SCPI_TEXT = {
    P.COMMAND_ERROR: "Command error", P.SYNTAX_ERROR: "Syntax error", P.DATA_TYPE_ERROR: "Data type error",
    P.PARAMETER_NOT_ALLOWED: "Parameter not allowed", P.MISSING_PARAMETER: "Missing parameter",
    P.SETTINGS_CONFLICT: "Settings conflict", P.DATA_OUT_OF_RANGE: "Data out of range",
    P.HARDWARE_ERROR: "Hardware error", P.FILE_NOT_FOUND: "File name not found",
    P.INPUT_BUFFER_OVERRUN: "Input buffer overrun",
}
