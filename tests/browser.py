"""Open a page in headless Chromium as a reader would (from disk, no server): its console messages and a screenshot.
Chromium is a Debian package (`chromium`) that `.ci/run` installs; where it is missing the tests that need it skip."""

from __future__ import annotations

import re
import shutil
import subprocess
from html.parser import HTMLParser
from pathlib import Path

import cv2
import numpy as np
import pytest

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser") or shutil.which("google-chrome")
needs_chromium = pytest.mark.skipif(CHROMIUM is None, reason="headless Chromium (Debian package chromium) missing")


def render(page: Path, out: Path, size: tuple[int, int] = (1280, 2400)) -> tuple[list[str], np.ndarray]:
    """(the page's console messages, its screenshot (h, w, 3) BGR uint8)."""
    shot = out / f"{page.stem}.screenshot.png"
    r = subprocess.run([CHROMIUM, "--headless=new", "--no-sandbox", "--disable-gpu", "--enable-logging=stderr",
                        "--v=0", f"--window-size={size[0]},{size[1]}", f"--screenshot={shot}",
                        page.resolve().as_uri()], capture_output=True, text=True, timeout=120)
    assert shot.is_file(), r.stderr[-2000:]
    console = [line for line in r.stderr.splitlines() if ":CONSOLE" in line]
    return console, cv2.imread(str(shot))


class _Refs(HTMLParser):
    def __init__(self):
        super().__init__()
        self.refs: list[str] = []

    def handle_starttag(self, tag, attrs):
        for k, v in attrs:
            if k in ("src", "href") and v:
                self.refs.append(v)


def local_references(page: Path) -> tuple[list[str], list[str]]:
    """(every src/href of the page that is a relative file path, those among them that do not exist)."""
    p = _Refs()
    p.feed(page.read_text())
    rel = [r for r in p.refs if not re.match(r"^[a-z]+:", r) and not r.startswith("#")]
    return rel, [r for r in rel if not (page.parent / r).is_file()]


def share(img: np.ndarray, bgr: tuple[int, int, int], tol: int = 40) -> float:
    """The share of the screenshot's pixels within ``tol`` of the colour ``bgr``."""
    return float(np.mean(np.all(np.abs(img.astype(int) - np.array(bgr)) <= tol, axis=2)))


def tinted(img: np.ndarray, channel: int, by: int = 40) -> float:
    """The share of pixels whose ``channel`` (0 B, 1 G, 2 R) exceeds both others by ``by``: thin coloured lines
    of an image scaled down in the page, blended with the grey around them."""
    c = img.astype(int)
    others = [k for k in range(3) if k != channel]
    return float(np.mean((c[..., channel] > c[..., others[0]] + by) & (c[..., channel] > c[..., others[1]] + by)))
