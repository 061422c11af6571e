import os

import pytest

from xray6d.atomic import atomic_open, write_bytes_atomic


def test_atomic_file_gets_the_ordinary_mode_and_content(tmp_path):
    old = os.umask(0o022)
    try:
        p = write_bytes_atomic(tmp_path / "a" / "x.bin", b"abc")
    finally:
        os.umask(old)
    assert p.read_bytes() == b"abc"
    assert p.stat().st_mode & 0o777 == 0o644


def test_failed_write_leaves_neither_file_nor_temporary(tmp_path):
    with pytest.raises(RuntimeError):
        with atomic_open(tmp_path / "x.bin") as fh:
            fh.write(b"half")
            raise RuntimeError
    assert list(tmp_path.iterdir()) == []
