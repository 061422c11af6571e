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
import time
import tty
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from xray6d.errors import Xray6dError
from xray6d.calibration.frames import Pose, make_transform
from xray6d.png import png_bytes
from xray6d.calibration.rotations import euler_to_matrix
from xray6d.hardware import protocol as P
from xray6d.hardware.sim.cstore import CStoreSender
from xray6d.hardware.sim.device import SimRefused, SimRig
from xray6d.hardware.sim.faults import FaultInjector

log = logging.getLogger(__name__)

ERROR_QUEUE_DEPTH = 16
MAX_CONNECTIONS = 32  # a rig needs three (C-arm, table, camera); the rest is a leak or an attack
IDLE_TIMEOUT_S = 600.0  # a connection silent this long is closed (a driver reconnects on its next command)
# A full server hands the slot of the connection silent longest, if silent this long, to a new one: idle sockets
# (a crashed client's, a scanner's) must not lock a rig's drivers out for the idle timeout.
RECLAIM_AFTER_S = 10.0
LISTEN_BACKLOG = 64


class _Close(Exception):
    """Close this connection now (an injected disconnect)."""


DEVICES = ("carm", "table")


@dataclass(eq=False)  # one per connection, kept in a set by identity
class Connection:
    """What the server keeps per connection: the device its last command addressed, and for a TCP connection its
    socket and when it last finished a command (monotonic s), so that a full server can reclaim the slot of the
    one silent longest."""

    device: str = "carm"
    sock: socket.socket | None = None
    last_active: float = field(default_factory=time.monotonic)
    busy: bool = False
    reclaimed: bool = False


class ProtocolServer:
    """Answers the line protocol for one :class:`SimRig`.

    Args:
        sim: the simulated rig.
        faults: the fault injector (None: no faults).
        sender: where exposures go by C-STORE (None: nowhere; ``SIM:TRUTH?`` still describes them).
    """

    def __init__(self, sim: SimRig, faults: FaultInjector | None = None, sender: CStoreSender | None = None, *,
                 place_roots: list[str | Path] | None = None, max_connections: int = MAX_CONNECTIONS,
                 idle_timeout_s: float = IDLE_TIMEOUT_S, reclaim_after_s: float = RECLAIM_AFTER_S):
        self.sim = sim
        # SIM:PLACE opens files named by the client: only instrument YAML under these folders (the bundled
        # fixtures unless told otherwise), so that a client cannot make the server read what its user can.
        if place_roots is None:
            from xray6d.resources import bundle_root

            place_roots = [bundle_root()]
        self.place_roots = [Path(r).resolve() for r in place_roots]
        self.max_connections, self.idle_timeout_s = max_connections, idle_timeout_s
        self.connections = 0
        self.refused_connections = 0
        self.reclaimed_connections = 0
        self.reclaim_after_s = reclaim_after_s
        self._open: set[Connection] = set()
        self.faults = faults or FaultInjector()
        self.sender = sender
        # One error queue per device, as two real devices have (the C-arm with its modality and camera, and the
        # table): a connection addresses the device of the last command it sent (TABL:... the table, anything else
        # the C-arm), and SYST:ERR?, *CLS and *RST act on that device only.
        self._errors: dict[str, collections.deque[tuple[int, str]]] = {d: collections.deque() for d in DEVICES}
        self._lock = threading.Lock()
        self.lines_received = 0
        self.headers_received: collections.Counter[str] = collections.Counter()
        self._tcp: socketserver.ThreadingTCPServer | None = None
        self._threads: list[threading.Thread] = []
        self._stop = threading.Event()
        self._default = Connection()  # for respond()/execute() called without a transport (tests, benches)
        self._handlers: dict[tuple[str, bool], Callable[[tuple], bytes]] = {
            ("*IDN", True): lambda a: P.encode_values(sim.identity),
            ("*OPC", True): lambda a: P.encode_values(0 if sim.moving("carm") or sim.moving("table") else 1),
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
            ("XRAY:COUN", True): lambda a: P.encode_values(sim.last_exposure()[0]),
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

    def _push_error(self, code: int, message: str, device: str = "carm") -> bytes:
        with self._lock:
            queue = self._errors[device]
            if len(queue) >= ERROR_QUEUE_DEPTH:
                queue[-1] = (P.QUEUE_OVERFLOW, "Queue overflow")
            else:
                queue.append((code, message))
        return P.encode_error(code, message)

    def _syst_err(self, device: str) -> bytes:
        with self._lock:
            queue = self._errors[device]
            code, msg = queue.popleft() if queue else (P.NO_ERROR, "No error")
        return P.encode_values(int(code), msg)

    def _cls(self, device: str) -> bytes:
        with self._lock:
            self._errors[device].clear()
        return b"OK\n"

    def _rst(self, device: str) -> bytes:
        self.sim.stop(device)
        return self._cls(device)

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
        return P.encode_values(*self.sim.last_exposure())

    def _grab(self, args) -> bytes:
        return P.encode_block(png_bytes(self.sim.grab(), "camera"))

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
        name = Path(path).name[:80]
        real = Path(path).resolve()
        if real.suffix.lower() not in (".yaml", ".yml") or not any(real.is_relative_to(r) for r in self.place_roots):
            raise SimRefused(P.FILE_NOT_FOUND, f"File name not found; {name} is not an instrument file under the "
                             "server's fixture folders (carm-sim serve --place-root DIR)")
        if not real.is_file():
            raise SimRefused(P.FILE_NOT_FOUND, f"File name not found; {name}")
        T = make_transform(euler_to_matrix(np.radians(nums[3:]), "xyz"), nums[:3])
        try:
            self.sim.place(str(real), Pose(T, "board", "obj"))
        except Xray6dError as exc:
            # The reason stays in the server's log: an error reply must not carry the file's content back.
            log.warning("SIM:PLACE %s refused: %s", real, exc)
            raise SimRefused(P.DATA_OUT_OF_RANGE, f"Data out of range; {name} is not a usable instrument "
                             "(details in the server's log)") from None
        return b"OK\n"

    def _phantom(self, args) -> bytes:
        if args[0] not in (0.0, 1.0, "ON", "OFF"):
            raise SimRefused(P.DATA_OUT_OF_RANGE, "Data out of range; SIM:PHANT 0|1|ON|OFF")
        self.sim.set_phantom(args[0] in (1.0, "ON"))
        return b"OK\n"

    # -- one line ----

    def execute(self, cmd: P.Command, conn: "Connection | None" = None) -> bytes:
        """The reply to one parsed command (errors also go to the error queue of the device addressed)."""
        conn = conn or self._default
        # Known headers by name; anything else under one key, so that garbage cannot grow the counter.
        known = (cmd.header, cmd.query) in self._handlers or cmd.header in ("SYST:ERR", "*CLS", "*RST")
        self.headers_received[cmd.header + ("?" if cmd.query else "") if known else "<unknown>"] += 1
        if not cmd.header.startswith("*") and cmd.header != "SYST:ERR":
            conn.device = "table" if cmd.header.startswith("TABL") else "carm"
        device = conn.device
        common = {("SYST:ERR", True): self._syst_err, ("*CLS", False): self._cls, ("*RST", False): self._rst}
        if (cmd.header, cmd.query) in common:
            if cmd.args:
                return self._push_error(P.PARAMETER_NOT_ALLOWED, f"Parameter not allowed; {cmd.header} takes 0",
                                        device)
            return common[(cmd.header, cmd.query)](device)
        handler = self._handlers.get((cmd.header, cmd.query))
        if handler is None:
            return self._push_error(P.COMMAND_ERROR, f"Command error; unknown {cmd.header}{'?' if cmd.query else ''}",
                                    device)
        want = self._arity.get(cmd.header, 0)
        if cmd.header == "SIM:TRUTH":
            want = min(len(cmd.args), 1)  # an optional UID
        if len(cmd.args) < want:
            return self._push_error(P.MISSING_PARAMETER, f"Missing parameter; {cmd.header} takes {want}", device)
        if len(cmd.args) > want:
            return self._push_error(P.PARAMETER_NOT_ALLOWED, f"Parameter not allowed; {cmd.header} takes {want}",
                                    device)
        try:
            return handler(cmd.args)
        except SimRefused as exc:
            text = str(exc)
            if ";" not in text:
                text = f"{_SCPI_TEXT.get(exc.code, 'Error')}; {text}"
            return self._push_error(exc.code, text, device)

    def respond(self, line: bytes, conn: "Connection | None" = None) -> tuple[bytes | None, float]:
        """Reply to a line with faults applied: (reply or None for no reply, delay in seconds before it)."""
        conn = conn or self._default
        with self._lock:
            self.lines_received += 1
        try:
            cmd = P.parse_command(line)
        except P.ProtocolError as exc:  # a malformed line has no header to fault
            return self._push_error(exc.code, f"{_SCPI_TEXT.get(exc.code, 'Error')}; {exc}", conn.device), 0.0
        fault = self.faults.link_fault(cmd.header + ("?" if cmd.query else ""))
        if fault == "disconnect":
            raise _Close()
        if fault == "error":
            return self._push_error(P.HARDWARE_ERROR, "Hardware error; transient, not carried out",
                                    "table" if cmd.header.startswith("TABL") else conn.device), 0.0
        reply = self.execute(cmd, conn)
        if fault == "timeout":
            return None, 0.0
        if fault == "stall":
            return reply, self.faults.spec.stall_s
        if fault == "garbled":
            return self.faults.garble(reply), 0.0
        return reply, 0.0

    # -- transports ----

    def _reclaimable(self) -> Connection | None:
        """The open TCP connection silent longest, between commands, for at least :attr:`reclaim_after_s`; None
        when every one is in use. Called under the lock by a connection that finds the server full."""
        now = time.monotonic()
        idle = [c for c in self._open
                if not c.busy and c.sock is not None and now - c.last_active >= self.reclaim_after_s]
        return min(idle, key=lambda c: c.last_active) if idle else None

    def _serve_stream(self, readline: Callable[[], bytes], write: Callable[[bytes], None],
                      conn: Connection | None = None) -> None:
        conn = conn or Connection()
        while not self._stop.is_set():
            conn.busy, conn.last_active = False, time.monotonic()
            line = readline()
            conn.busy = True  # a command is being read and answered: never reclaimed in the middle of one
            if not line:
                return
            if len(line) > P.MAX_LINE or not line.endswith(b"\n"):
                if not line.endswith(b"\n") and len(line) <= P.MAX_LINE:
                    return  # EOF inside a line
                while line and not line.endswith(b"\n"):  # discard the rest of the over-long line
                    line = readline()
                write(self._push_error(P.INPUT_BUFFER_OVERRUN, "Input buffer overrun; line too long", conn.device))
                continue
            try:
                reply, delay = self.respond(line, conn)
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
                self.connection.settimeout(server.idle_timeout_s)

            def handle(self):
                def write(data: bytes) -> None:
                    self.wfile.write(data)

                conn = Connection(sock=self.connection)
                victim = None
                with server._lock:
                    full = server.connections >= server.max_connections
                    if full:
                        victim = server._reclaimable()
                        if victim is not None:  # its slot passes to this connection
                            victim.reclaimed, full = True, False
                            server.reclaimed_connections += 1
                            server._open.discard(victim)
                        else:
                            server.refused_connections += 1
                    else:
                        server.connections += 1
                    if not full:
                        server._open.add(conn)
                if victim is not None:
                    log.info("connection silent for %.0f s closed: its slot went to a new one",
                             time.monotonic() - victim.last_active)
                    try:
                        victim.sock.shutdown(socket.SHUT_RDWR)  # its handler reads EOF and ends
                    except OSError:
                        pass
                if full:
                    try:
                        write(P.encode_error(P.HARDWARE_ERROR, f"Hardware error; too many connections "
                                             f"({server.max_connections}), try again later"))
                    except OSError:
                        pass
                    return
                try:
                    server._serve_stream(lambda: self.rfile.readline(P.MAX_LINE + 1), write, conn)
                except (ConnectionError, OSError):
                    pass  # the client went away or was idle too long; its next connection starts afresh
                finally:
                    with server._lock:
                        server._open.discard(conn)
                        if not conn.reclaimed:  # a reclaimed slot was handed on, not freed
                            server.connections -= 1

        class TCP(socketserver.ThreadingTCPServer):
            daemon_threads = True
            allow_reuse_address = True
            request_queue_size = LISTEN_BACKLOG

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
