"""The one error-to-exit-code rule every command follows (DESIGN §10), and the progress line it must not glue to.

Bad input -- any :class:`Xray6dError`, an unusable option (click's usage errors), a file system that refuses a
write (a full disk, a read-only mount, ``--out`` under a file) -- is one line on stderr starting ``error:`` and exit
code 2. An error class may say otherwise with an ``exit_code`` attribute: a device that failed is not bad input
(``hardware.errors.DeviceError``: 1). Ctrl-C is 130. Anything else is a bug and keeps its traceback.

Messages are cut to :data:`MAX_CHARS`, so that an error never echoes a megabyte of input back.
"""

from __future__ import annotations

import errno
import functools
import sys

import typer

from xray6d.errors import Xray6dError

# Typer 0.2x carries its own click; older Typer runs on click itself. Usage errors derive from one or the other.
_USAGE: tuple[type[BaseException], ...] = (typer.TyperException,)
_ABORT: tuple[type[BaseException], ...] = (typer.Abort,)
try:  # pragma: no cover - depends on the installed Typer
    import click

    _USAGE += (click.ClickException,)
    _ABORT += (click.exceptions.Abort,)
except ImportError:
    pass

MAX_CHARS = 400


def make_app(help_text: str, **kw) -> typer.Typer:
    """The Typer app of every command, in one style: plain help (click's layout, no boxes, whose narrow columns
    cut sentences mid-line and show a ``<bool>`` beside every flag), no shell-completion options, and no
    pretty tracebacks (a bug's traceback is printed as Python prints it)."""
    return typer.Typer(add_completion=False, pretty_exceptions_enable=False, rich_markup_mode=None,
                       help=help_text, **kw)

_pending = False  # a progress line ends in \r without a newline


def progress(text: str, stream=None) -> None:
    """Rewrite the progress line on stderr (no newline), so that a later error starts on a line of its own."""
    global _pending
    stream = stream or sys.stderr
    stream.write("\r" + text)
    stream.flush()
    _pending = True


def progress_done(stream=None) -> None:
    """End the progress line."""
    global _pending
    if _pending:
        (stream or sys.stderr).write("\n")
        (stream or sys.stderr).flush()
    _pending = False


def error_line(message: str, prefix: str = "error") -> None:
    """Print ``prefix: message`` as one line of at most :data:`MAX_CHARS` on stderr, after any progress line."""
    global _pending
    text = " ".join(str(message).split())  # one line, whatever the message held
    if len(text) > MAX_CHARS:
        text = text[: MAX_CHARS - 25] + f" ... ({len(text)} chars)"
    if _pending:
        sys.stderr.write("\n")
        _pending = False
    sys.stderr.write(f"{prefix}: {text}\n")
    sys.stderr.flush()


def os_error_message(exc: OSError) -> str:
    """``path: what the system said``, with the remedy for the cases a user meets (full disk, read-only, a file
    where a folder must be)."""
    where = exc.filename if exc.filename is not None else "?"
    what = exc.strerror or str(exc)
    hint = {errno.ENOSPC: "free space or choose another --out; nothing half-written was kept",
            errno.EROFS: "the file system is read-only; choose another --out",
            errno.ENOTDIR: "a part of this path is a file, not a folder",
            errno.EEXIST: "a file of this name is in the way: it is not a folder",
            errno.EACCES: "permission denied; choose another --out or fix the folder's permissions",
            errno.EISDIR: "this is a folder; a file was expected"}.get(exc.errno)
    return f"{where}: {what}" + (f" ({hint})" if hint else "")


def exits_2_on_bad_input(fn):
    """Wrap a Typer command so that bad input ends it with one line and its exit code."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        try:
            return fn(*args, **kwargs)
        except Xray6dError as exc:
            code = getattr(exc, "exit_code", 2)
            error_line(str(exc), "device error" if code == 1 else "error")
            raise typer.Exit(code) from None
        except OSError as exc:
            if exc.errno is None:
                raise
            error_line(os_error_message(exc))
            raise typer.Exit(2) from None

    return wrapper


def run_app(app: typer.Typer, argv: list[str] | None = None) -> None:
    """Run a Typer app as a console script: usage errors are one line (not Typer's boxed panel), exit code 2."""
    try:
        rv = app(args=argv, standalone_mode=False)
    except _ABORT:
        error_line("interrupted")
        sys.exit(130)
    except _USAGE as exc:
        ctx = getattr(exc, "ctx", None)
        see = f" (see {ctx.command_path} --help)" if ctx is not None else ""
        error_line(exc.format_message() + see)
        sys.exit(exc.exit_code)
    sys.exit(rv if isinstance(rv, int) else 0)
