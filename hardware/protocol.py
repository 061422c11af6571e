"""The SCPI-flavoured line protocol of the C-arm, table, modality and camera (specified in docs/protocol.md).

A command is one ASCII line: a header (``CARM:MOVE``, ``*IDN``), ``?`` for a query, then optionally a space and
comma-separated arguments (numbers, bare words, or ``"quoted strings"`` with ``""`` for a quote), ending in ``\\n``.
Every command gets exactly one reply line: ``OK`` for a command that was done, the value(s) for a query,
``ERR <code>,"<message>"`` for a refusal, or an IEEE 488.2 definite-length block ``#<n><length><bytes>`` followed by
``\\n`` for binary data (PNG frames, JSON truth).

This module is pure: it turns bytes into values and back and raises :class:`ProtocolError` for anything malformed.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass

#: Longest accepted line in bytes, terminator included; a longer one is refused with -363.
MAX_LINE = 4096

# SCPI error codes used by the simulator and understood by the drivers (docs/protocol.md).
NO_ERROR = 0
COMMAND_ERROR = -100          # unknown header
SYNTAX_ERROR = -102
DATA_TYPE_ERROR = -104        # a string where a number belongs, or the reverse
PARAMETER_NOT_ALLOWED = -108  # too many arguments
MISSING_PARAMETER = -109
SETTINGS_CONFLICT = -221      # e.g. a motion command or an exposure while axes move
DATA_OUT_OF_RANGE = -222
HARDWARE_ERROR = -240         # transient: the command was not carried out and may be sent again
FILE_NOT_FOUND = -256
QUEUE_OVERFLOW = -350
INPUT_BUFFER_OVERRUN = -363

#: Codes after which the command was not carried out and sending it again is the right thing to do.
TRANSIENT_CODES = frozenset({HARDWARE_ERROR})

_HEADER = re.compile(rb"\*?[A-Za-z][A-Za-z0-9]*(?::[A-Za-z][A-Za-z0-9]*)*\??")
_NUMBER = re.compile(rb"[+-]?(?:\d+\.?\d*|\.\d+)(?:[eE][+-]?\d+)?")
_WORD = re.compile(rb"[A-Za-z][A-Za-z0-9_]*")
_ERR = re.compile(rb'ERR (-?\d{1,6}),"((?:[^"\r\n]|"")*)"')


class ProtocolError(ValueError):
    """Malformed bytes on the wire. ``code`` is the SCPI error code a device answers it with."""

    def __init__(self, code: int, message: str):
        self.code = code
        super().__init__(message)


@dataclass(frozen=True)
class Command:
    """A parsed command line. ``header`` is upper case without the ``?``; ``args`` are floats and strings."""

    header: str
    query: bool
    args: tuple[float | str, ...] = ()


def format_number(v: float) -> str:
    """A float as the shortest text that reads back to the same float (``repr``), never ``nan`` or ``inf``; an int
    (an error code, a count) as an integer."""
    if isinstance(v, int) and not isinstance(v, bool):
        return str(v)
    v = float(v)
    if not math.isfinite(v):
        raise ValueError(f"cannot send a non-finite number ({v})")
    return repr(v)


def quote(s: str) -> str:
    if any(c in s for c in "\r\n") or not s.isascii():
        raise ValueError(f"strings on the wire must be one line of ASCII: {s!r}")
    return '"' + s.replace('"', '""') + '"'


def encode_command(header: str, *args: float | str) -> bytes:
    """``encode_command("CARM:MOVE", 10, 0, 0, 1100, 300)`` -> ``b"CARM:MOVE 10.0,0.0,0.0,1100.0,300.0\\n"``."""
    if not _HEADER.fullmatch(header.encode("ascii", "replace")):
        raise ValueError(f"not a valid header: {header!r}")
    parts = [quote(a) if isinstance(a, str) else format_number(a) for a in args]
    line = header + (" " + ",".join(parts) if parts else "") + "\n"
    data = line.encode("ascii")
    if len(data) > MAX_LINE:
        raise ValueError(f"command is {len(data)} bytes; the protocol allows {MAX_LINE}")
    return data


def _parse_args(data: bytes) -> tuple[float | str, ...]:
    args: list[float | str] = []
    i, n = 0, len(data)
    while True:
        while i < n and data[i] == 0x20:
            i += 1
        if i >= n or data[i] == 0x2C:
            raise ProtocolError(MISSING_PARAMETER, "missing parameter (empty between commas)")
        if data[i] == 0x22:  # quoted string, "" stands for one quote
            j, buf = i + 1, bytearray()
            while True:
                if j >= n:
                    raise ProtocolError(SYNTAX_ERROR, "unterminated string")
                if data[j] == 0x22:
                    if j + 1 < n and data[j + 1] == 0x22:
                        buf.append(0x22)
                        j += 2
                        continue
                    break
                buf.append(data[j])
                j += 1
            args.append(buf.decode("ascii"))
            i = j + 1
        else:
            m = _NUMBER.match(data, i)
            if m is not None:
                args.append(float(m.group()))
            else:
                m = _WORD.match(data, i)
                if m is None:
                    raise ProtocolError(SYNTAX_ERROR, f"cannot read a parameter at column {i + 1}")
                args.append(m.group().decode("ascii").upper())
            i = m.end()
        while i < n and data[i] == 0x20:
            i += 1
        if i >= n:
            return tuple(args)
        if data[i] != 0x2C:
            raise ProtocolError(SYNTAX_ERROR, f"expected ',' between parameters at column {i + 1}")
        i += 1


def parse_command(line: bytes) -> Command:
    """Parse one command line (with or without its ``\\n``); raise :class:`ProtocolError` for anything malformed."""
    if len(line) > MAX_LINE:
        raise ProtocolError(INPUT_BUFFER_OVERRUN, f"line longer than {MAX_LINE} bytes")
    line = line.rstrip(b"\r\n")
    if not line.isascii() or any(b < 0x20 or b == 0x7F for b in line):
        raise ProtocolError(SYNTAX_ERROR, "non-printable or non-ASCII bytes in the command")
    line = line.strip(b" ")
    m = _HEADER.match(line)
    if m is None:
        raise ProtocolError(COMMAND_ERROR, "a command starts with a header such as CARM:MOVE or *IDN?")
    head = m.group().decode("ascii").upper()
    rest = line[m.end():]
    if rest and rest[:1] != b" ":
        raise ProtocolError(SYNTAX_ERROR, f"expected a space after the header {head}")
    query = head.endswith("?")
    args = _parse_args(rest[1:]) if rest.strip(b" ") else ()
    return Command(head.rstrip("?"), query, args)


def encode_error(code: int, message: str) -> bytes:
    message = message.replace('"', "'").replace("\n", " ").encode("ascii", "replace").decode("ascii")
    return f'ERR {code},"{message}"\n'.encode("ascii")


def encode_values(*values: float | str) -> bytes:
    return (",".join(quote(v) if isinstance(v, str) else format_number(v) for v in values) + "\n").encode("ascii")


def encode_block(payload: bytes) -> bytes:
    """An IEEE 488.2 definite-length arbitrary block: ``#``, the digit count, the length, the bytes, ``\\n``."""
    n = str(len(payload))
    if len(n) > 9:
        raise ValueError("block too large")
    return b"#" + str(len(n)).encode() + n.encode() + payload + b"\n"


@dataclass(frozen=True)
class Reply:
    """A parsed reply line: ``ok``; or ``values`` (numbers as floats, words and quoted strings as str); or an
    ``error`` (code, message)."""

    ok: bool = False
    values: tuple[float | str, ...] = ()
    error: tuple[int, str] | None = None


def parse_reply(line: bytes) -> Reply:
    """Parse one reply line (not a block); raise :class:`ProtocolError` if it is not well formed."""
    if not line.endswith(b"\n"):
        raise ProtocolError(SYNTAX_ERROR, "reply without its line terminator")
    body = line[:-1].rstrip(b"\r")
    if not body or not body.isascii() or any(b < 0x20 or b == 0x7F for b in body):
        raise ProtocolError(SYNTAX_ERROR, f"garbled reply {line[:60]!r}")
    if body == b"OK":
        return Reply(ok=True)
    if body.startswith(b"ERR"):
        m = _ERR.fullmatch(body)
        if m is None:
            raise ProtocolError(SYNTAX_ERROR, f"garbled error reply {line[:60]!r}")
        return Reply(error=(int(m.group(1)), m.group(2).decode().replace('""', '"')))
    try:
        values = _parse_args(body)
    except ProtocolError:
        raise ProtocolError(SYNTAX_ERROR, f"garbled reply {line[:60]!r}") from None
    return Reply(values=values)


def parse_error_entry(values: tuple[float | str, ...]) -> tuple[int, str]:
    """``SYST:ERR?`` answers ``<code>,"<message>"``; ``0,"No error"`` when the queue is empty."""
    if len(values) != 2 or isinstance(values[0], str) or not isinstance(values[1], str) \
            or values[0] != int(values[0]):
        raise ProtocolError(SYNTAX_ERROR, f"SYST:ERR? reply {values!r} is not <code>,\"<message>\"")
    return int(values[0]), values[1]
