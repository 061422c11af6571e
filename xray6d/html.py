"""Self-contained HTML pages (``report.html`` of a dataset and of an evaluation): one file that opens from disk in
any browser, with no network and no server. Plots are embedded as PNG data URIs; the per-frame images are linked
by their paths relative to the page, so that the page stays small and each tile opens the frame's own files.

It lives in the top package because labeling and the model both write such a page, and neither may import the
other (DESIGN §1).
"""

from __future__ import annotations

import base64
import html
from pathlib import Path
from typing import Iterable, Sequence

import numpy as np

_STYLE = """
body { font: 14px/1.45 system-ui, sans-serif; margin: 24px auto; max-width: 1280px; color: #1b1b1b; }
h1 { font-size: 22px; } h2 { font-size: 17px; margin-top: 28px; border-bottom: 1px solid #ddd; }
table { border-collapse: collapse; margin: 8px 0; } td, th { padding: 3px 10px; border-bottom: 1px solid #eee; }
th { text-align: left; background: #f4f4f4; } td.n { text-align: right; font-variant-numeric: tabular-nums; }
.grid { display: grid; grid-template-columns: repeat(auto-fill, minmax(230px, 1fr)); gap: 10px; }
.tile { border: 1px solid #ddd; padding: 4px; font-size: 12px; } .tile img { width: 100%; display: block; }
.note { color: #555; } img.plot { max-width: 100%; }
"""


def esc(text) -> str:
    return html.escape(str(text), quote=True)


def data_uri(png: bytes) -> str:
    """A PNG's bytes as an ``img`` source that needs no file."""
    return "data:image/png;base64," + base64.b64encode(png).decode("ascii")


def figure_png(fig, dpi: int = 80) -> bytes:
    """A matplotlib Figure (not pyplot: no backend is switched) as PNG bytes."""
    import io

    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi)
    return buf.getvalue()


def histograms(series: Sequence[tuple[str, Iterable[float]]], bins: int = 30) -> bytes | None:
    """One PNG of a histogram per (title, values); values that are not finite are left out. None when no series
    has a finite value."""
    from matplotlib.figure import Figure

    data = [(t, np.asarray([v for v in vals if v is not None], dtype=float)) for t, vals in series]
    data = [(t, v[np.isfinite(v)]) for t, v in data]
    data = [(t, v) for t, v in data if v.size]
    if not data:
        return None
    fig = Figure(figsize=(4 * len(data), 3))
    for ax, (title, v) in zip(np.atleast_1d(fig.subplots(1, len(data))), data):
        ax.hist(v, bins=bins)
        ax.set_title(title, fontsize=10)
    fig.tight_layout()
    return figure_png(fig)


class Raw(str):
    """A table cell that is HTML already (links), not text to escape."""


def links(items: Iterable[tuple[str, str]]) -> Raw:
    """Links (text, relative path) as one cell."""
    return Raw(" · ".join(f'<a href="{esc(href)}">{esc(text)}</a>' for text, href in items))


def table(header: Sequence[str], rows: Iterable[Sequence]) -> str:
    """An HTML table; numbers right-aligned; :class:`Raw` cells as they are."""
    def cell(v) -> str:
        if isinstance(v, Raw):
            return f"<td>{v}</td>"
        if isinstance(v, (int, float, np.floating, np.integer)) and not isinstance(v, bool):
            return f'<td class="n">{esc(_fmt(v))}</td>'
        return f"<td>{esc(v)}</td>"

    head = "".join(f"<th>{esc(h)}</th>" for h in header)
    body = "\n".join("<tr>" + "".join(cell(v) for v in r) + "</tr>" for r in rows)
    return f"<table><tr>{head}</tr>\n{body}</table>"


def _fmt(v) -> str:
    if isinstance(v, (int, np.integer)):
        return str(int(v))
    v = float(v)
    if not np.isfinite(v):
        return "—"
    return f"{v:.4g}" if abs(v) < 1e4 else f"{v:.0f}"


def tiles(items: Iterable[tuple[str, str, Sequence[tuple[str, str]]]]) -> str:
    """A grid of image tiles: (image path relative to the page, caption, [(link text, relative path), ...])."""
    out = []
    for src, caption, files in items:
        a = links(files)
        out.append(f'<div class="tile"><a href="{esc(src)}"><img src="{esc(src)}" alt="{esc(caption)}" '
                   f'loading="lazy"></a><div>{esc(caption)}</div><div>{a}</div></div>')
    return '<div class="grid">' + "\n".join(out) + "</div>"


def plot(png: bytes | None, alt: str) -> str:
    return "" if png is None else f'<img class="plot" src="{data_uri(png)}" alt="{esc(alt)}">'


def page(title: str, sections: Sequence[tuple[str, str]], note: str = "") -> str:
    """The whole document: ``sections`` are (heading, HTML body)."""
    parts = [f"<!doctype html>\n<html lang=\"en\"><head><meta charset=\"utf-8\"><title>{esc(title)}</title>"
             f"<style>{_STYLE}</style></head><body>\n<h1>{esc(title)}</h1>"]
    if note:
        parts.append(f'<p class="note">{esc(note)}</p>')
    for heading, body in sections:
        parts.append(f"<h2>{esc(heading)}</h2>\n{body}")
    parts.append("</body></html>\n")
    return "\n".join(parts)


def write_page(path: Path, text: str) -> Path:
    from xray6d.atomic import write_bytes_atomic

    return write_bytes_atomic(path, text.encode("utf-8"))
