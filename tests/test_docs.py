"""Every command in the docs runs: the ```sh blocks of README.md and docs/*.md, in reading order, in one scratch
folder, as a user would type them (so a renamed option, a bundled name that went away or a path one step no longer
writes fails here).

The commands run as written except for their sizes, which `_scaled` lowers (a 6000-frame plan stops after a few
frames with `--frames`, the session resumable as documented; 50 epochs become 1; a sim-oracle dataset of 600 frames
becomes 12): what the docs promise is that the commands work, and the sizes only change how long they take.
A line ending in `&` starts a server that the rest of its document talks to; it is stopped at the document's end.
The toolkit's commands run in this process through their console-script entry points (`[project.scripts]`, the
function the installed script calls, with the same argv and working folder), which spares each one the import of
torch; servers and `torchrun` run as processes of their own.
"""

from __future__ import annotations

import contextlib
import importlib
import io
import os
import re
import shlex
import socket
import subprocess
import sys
import time
import tomllib
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent
# The order a reader takes: quickstart first (it calibrates the rig and makes the datasets the others use).
DOCS = ["docs/quickstart.md", "README.md", "docs/training.md", "docs/hardware.md", "docs/design.md",
        "docs/formats.md", "docs/protocol.md"]
SCRIPTS = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["scripts"]  # name -> "module:function"
# Set-up commands a reader runs once in the checkout, never inside a scratch folder: `.ci/run` and the README's
# two commands cover them.
SETUP = {"make", "pip", "git", "python3", "source"}
BIG_PLAN = 100     # frames; a larger plan (or the resume of its session) runs with --frames LIMIT
LIMIT = 6
CAPS = {"--epochs": 1, "--frames": 12, "--backgrounds": 2, "--screw-frames": 6}


def shell_blocks(path: Path) -> list[list[str]]:
    """The command lines of each ```sh block of ``path`` (continuations joined, comments kept for shlex)."""
    blocks, cur = [], None
    for line in path.read_text().splitlines():
        if cur is None:
            if line.strip() in ("```sh", "```bash", "```console"):
                cur = []
            continue
        if line.strip() == "```":
            blocks.append(cur)
            cur = None
        elif cur and cur[-1].endswith("\\"):
            cur[-1] = cur[-1][:-1] + " " + line.strip()
        elif line.strip() and not line.strip().startswith("#"):
            cur.append(line.strip())
    assert cur is None, f"{path}: a ```sh block is not closed"
    return blocks


def _plan_frames(plan: str, cwd: Path) -> int:
    from xray6d.acquire.plan import load_plan
    from xray6d.resources import resolve

    local = cwd / plan  # as the command resolves it: a file in its folder first, then a bundled name
    return len(load_plan(local if local.is_file() else resolve(plan, "plans", "--plan")).frames)


def _scaled(argv: list[str], cwd: Path, big_sessions: set[Path]) -> list[str]:
    """``argv`` with its sizes lowered (module docstring); the options themselves are never changed."""
    out = list(argv)
    for i, a in enumerate(out[:-1]):
        if a in CAPS and re.fullmatch(r"\d+", out[i + 1]):
            out[i + 1] = str(min(int(out[i + 1]), CAPS[a]))
    if Path(out[0]).name == "acquire" and out[1:2] == ["run"] and "--frames" not in out:  # out[0]: the command
        if "--plan" in out and _plan_frames(out[out.index("--plan") + 1], cwd) > BIG_PLAN:
            big_sessions.add((cwd / out[out.index("--out") + 1]).resolve())
        session = out[out.index("--out") + 1] if "--out" in out else out[out.index("--resume") + 1]
        if (cwd / session).resolve() in big_sessions:
            out += ["--frames", str(LIMIT)]
    return out


def _argv(line: str) -> tuple[list[str], bool]:
    """The argv of a documented line (the command's name first; torchrun as ``python -m torch.distributed.run``
    with the script's path) and whether it runs in the background."""
    words = shlex.split(line, comments=True)
    background = bool(words) and words[-1] == "&"
    words = words[:-1] if background else words
    head = words[0].removeprefix(".venv/bin/")
    if head in SCRIPTS:
        return [head, *words[1:]], background
    if head == "torchrun":
        return [sys.executable, "-m", "torch.distributed.run", *[
            str(BIN / w.removeprefix(".venv/bin/")) if w.removeprefix(".venv/bin/") in SCRIPTS else w
            for w in words[1:]]], background
    raise AssertionError(f"a documented command this test does not know how to run: {line!r}")


def _run_in_process(argv: list[str], cwd: Path) -> tuple[int, str]:
    """Call the console script's entry point with ``argv`` in ``cwd``; (exit code, stdout and stderr)."""
    module, func = SCRIPTS[argv[0]].split(":")
    entry = getattr(importlib.import_module(module), func)
    out, old_argv, old_cwd = io.StringIO(), sys.argv, os.getcwd()
    code = 0
    try:
        os.chdir(cwd)
        sys.argv = list(argv)
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(out):
            try:
                entry()
            except SystemExit as exc:
                code = exc.code if isinstance(exc.code, int) else (0 if exc.code is None else 1)
    finally:
        sys.argv = old_argv
        os.chdir(old_cwd)
    return code, out.getvalue()


def _wait_for_port(port: int, proc: subprocess.Popen, timeout: float = 30.0) -> None:
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        assert proc.poll() is None, f"the server exited with {proc.returncode}"
        try:
            socket.create_connection(("127.0.0.1", port), timeout=0.5).close()
            return
        except OSError:
            time.sleep(0.1)
    raise AssertionError(f"nothing listens on port {port} after {timeout} s")


@pytest.fixture(scope="module")
def scratch(tmp_path_factory):
    return tmp_path_factory.mktemp("docs"), set()


def test_every_doc_is_listed():
    on_disk = {"README.md", *(f"docs/{p.name}" for p in (ROOT / "docs").glob("*.md"))}
    assert on_disk == set(DOCS)


def test_the_block_reader_takes_continuations_and_skips_comments(tmp_path):
    doc = tmp_path / "d.md"
    doc.write_text("text\n```sh\n# a comment\nacquire plan smoke \\\n  --list\nlabel --help  # why\n```\n"
                   "```yaml\nnot: run\n```\n")
    assert shell_blocks(doc) == [["acquire plan smoke  --list", "label --help  # why"]]
    assert _argv("label --help  # why")[0][1:] == ["--help"]
    with pytest.raises(AssertionError, match="does not know"):
        _argv("rm -rf /")


@pytest.mark.parametrize("doc", DOCS)
def test_documented_commands_run(doc, scratch):
    cwd, big_sessions = scratch
    servers = []
    try:
        for block in shell_blocks(ROOT / doc):
            for line in block:
                if shlex.split(line, comments=True)[0].removeprefix(".venv/bin/") in SETUP:
                    continue
                argv, background = _argv(line)
                argv = _scaled(argv, cwd, big_sessions)
                if background:
                    exe = [str(BIN / argv[0]), *argv[1:]]
                    proc = subprocess.Popen(exe, cwd=cwd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
                    servers.append(proc)
                    _wait_for_port(int(argv[argv.index("--port") + 1]), proc)
                    continue
                if argv[0] in SCRIPTS:
                    code, output = _run_in_process(argv, cwd)
                else:
                    r = subprocess.run(argv, cwd=cwd, capture_output=True, text=True, timeout=600)
                    code, output = r.returncode, r.stdout + r.stderr
                assert code == 0, f"{doc}: `{line}` exited {code}:\n{output[-4000:]}"
    finally:
        for proc in servers:
            proc.terminate()
            proc.wait(timeout=10)
