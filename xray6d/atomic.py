"""Durable, all-or-nothing file writes: a temporary file in the target folder, fsync, rename.

It lives in ``calibration`` because that is the one package every other may import (DESIGN §1), and every package
writes files that must never be seen half-written.
"""

from __future__ import annotations

import contextlib
import glob
import os
import secrets
from pathlib import Path
from typing import BinaryIO, Iterator


@contextlib.contextmanager
def atomic_open(path: str | Path) -> Iterator[BinaryIO]:
    """Open ``path`` for binary writing; it appears, complete and fsynced, only if the block succeeds."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    # Opened with mode 0666 as an ordinary open() would, the kernel applying the umask, so that sessions and
    # datasets on a shared lab drive stay readable by the group (mkstemp's 0600 would not, and reading the umask
    # means setting it, a race with any thread creating files).
    for _ in range(100):
        tmp = path.parent / f".{path.name}.{secrets.token_hex(4)}.tmp"
        try:
            fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_CLOEXEC", 0), 0o666)
            break
        except FileExistsError:
            continue
        except OSError as exc:  # a read-only or full file system: name the file the user asked for
            raise OSError(exc.errno, exc.strerror, str(path)) from None
    else:  # pragma: no cover - 100 collisions of 32 random bits
        raise FileExistsError(f"{path.parent}: cannot create a temporary file for {path.name}")
    try:
        with os.fdopen(fd, "wb") as fh:
            yield fh
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except OSError as exc:
        Path(tmp).unlink(missing_ok=True)
        if exc.filename is None and exc.errno is not None:  # fsync and write errors (ENOSPC) carry no name
            raise OSError(exc.errno, exc.strerror, str(path)) from None
        raise
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def write_bytes_atomic(path: str | Path, data: bytes) -> Path:
    """Write ``data`` to ``path`` atomically and durably."""
    with atomic_open(path) as fh:
        fh.write(data)
    return Path(path)


def remove_temporaries(path: str | Path) -> int:
    """Delete what killed writes of ``path`` left beside it (``.<name>.<random>.tmp``, :func:`atomic_open`'s
    temporaries); returns how many. A command calls it for its outputs before it writes them, so that its next
    run cleans what an interrupted one left."""
    path = Path(path)
    n = 0
    for tmp in path.parent.glob(f".{glob.escape(path.name)}.*.tmp"):
        tmp.unlink(missing_ok=True)
        n += 1
    return n


class BackgroundWriter:
    """:func:`write_bytes_atomic` done in order by one thread, so that the wait for each fsync (about a quarter of
    labeling a frame on a VM's disk) overlaps the caller's work on the next frame. :meth:`wait` returns once every
    file submitted so far is durable, re-raising the first write's error; until then none may be reported as
    written. The files keep their order: a frame's last file appears after the others."""

    def __init__(self) -> None:
        from concurrent.futures import ThreadPoolExecutor

        self._pool = ThreadPoolExecutor(1, thread_name_prefix="xray6d-write")
        self._pending: list = []
        self._failed = False

    def write(self, path: str | Path, data: bytes) -> None:
        self._pending.append(self._pool.submit(self._write, Path(path), data))

    def _write(self, path: Path, data: bytes) -> None:
        # After a failed write the later files are not written: a frame's label file must never outlive its image.
        if self._failed:
            raise OSError(f"{path}: not written, an earlier file failed")
        try:
            write_bytes_atomic(path, data)
        except BaseException:
            self._failed = True
            raise

    def wait(self) -> None:
        pending, self._pending = self._pending, []
        error = None
        for fut in pending:  # all of them, so that none is still writing when an error is raised
            exc = fut.exception()
            error = error or exc
        if error is not None:
            raise error

    def close(self) -> None:
        try:
            self.wait()
        finally:
            self._pool.shutdown()
