import os

import pytest

from xray6d.atomic import BackgroundWriter, atomic_open, write_bytes_atomic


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


def test_background_writer_reports_written_only_after_wait_and_in_order(tmp_path):
    w = BackgroundWriter()
    for k in range(20):
        w.write(tmp_path / f"{k:02d}.bin", bytes([k]) * 1000)
    w.wait()
    files = sorted(tmp_path.iterdir())
    assert [p.name for p in files] == [f"{k:02d}.bin" for k in range(20)]
    assert all(p.read_bytes() == bytes([k]) * 1000 for k, p in enumerate(files))
    # written in the order given: each file's change time is no later than the next one's
    times = [p.stat().st_mtime_ns for p in files]
    assert times == sorted(times)
    w.close()


def test_background_writer_raises_the_first_error_and_writes_nothing_after_it(tmp_path):
    (tmp_path / "blocker").write_bytes(b"")  # a file where a folder should be: the second write fails
    w = BackgroundWriter()
    w.write(tmp_path / "image.png", b"a")
    w.write(tmp_path / "blocker" / "mask.png", b"b")
    w.write(tmp_path / "label.txt", b"c")  # a frame's last file must not appear without the others
    with pytest.raises(OSError, match="blocker"):
        w.close()
    assert (tmp_path / "image.png").read_bytes() == b"a"
    assert not (tmp_path / "label.txt").exists()
    assert not [p for p in tmp_path.iterdir() if p.name.endswith(".tmp")]
