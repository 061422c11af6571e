"""Self-contained HTML pages (``report.html`` of a dataset and of an evaluation): one file that opens from disk in
any browser, with no network and no server. Plots are embedded as PNG data URIs or inline SVG; the per-frame images
are linked by their paths relative to the page, so that the page stays small and each tile opens the frame's own
files.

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
.note { color: #555; } img.plot, svg.plot { max-width: 100%; height: auto; }
"""


def esc(text) -> str:
    return html.escape(str(text), quote=True)


def data_uri(png: bytes) -> str:
    """A PNG's bytes as an ``img`` source that needs no file."""
    return "data:image/png;base64," + base64.b64encode(png).decode("ascii")


#: the bars' colour: matplotlib's first, as the other plots of the toolkit draw theirs
BAR_COLOUR = "#1f77b4"


def histograms(series: Sequence[tuple[str, Iterable[float]]], bins: int = 30) -> str | None:
    """One inline SVG of a histogram per (title, values), side by side; values that are not finite are left out.
    None when no series has a finite value.

    Drawn as SVG rather than through matplotlib: a dataset's report then costs no plotting library (its import and
    one figure took 1.6 s of a 120-frame ``label project``), and the bars stay sharp at any zoom."""
    data = [(t, np.asarray([v for v in vals if v is not None], dtype=float)) for t, vals in series]
    data = [(t, v[np.isfinite(v)]) for t, v in data]
    data = [(t, v) for t, v in data if v.size]
    if not data:
        return None
    W, H, left, right, top, bottom = 300, 210, 40, 10, 24, 34  # one panel, px
    parts = [f'<svg class="plot" width="{W * len(data)}" height="{H}" '
             f'viewBox="0 0 {W * len(data)} {H}" font-family="system-ui, sans-serif" font-size="11">']
    for k, (title, v) in enumerate(data):
        lo, hi = float(v.min()), float(v.max())
        if hi <= lo:  # one value: a single bar of unit width around it
            lo, hi = lo - 0.5, hi + 0.5
        counts, edges = np.histogram(v, bins=bins, range=(lo, hi))
        x0, pw, ph = k * W + left, W - left - right, H - top - bottom
        peak = int(counts.max())
        bw = pw / len(counts)
        parts.append(f'<text x="{k * W + W / 2:.1f}" y="15" text-anchor="middle" font-size="12">{esc(title)}</text>')
        for i, c in enumerate(counts):
            if c:
                h = ph * c / peak
                parts.append(f'<rect x="{x0 + i * bw:.2f}" y="{top + ph - h:.2f}" width="{max(bw - 0.5, 0.5):.2f}" '
                             f'height="{h:.2f}" fill="{BAR_COLOUR}"/>')
        parts.append(f'<path d="M{x0} {top} V{top + ph} H{x0 + pw}" fill="none" stroke="#333" stroke-width="1"/>')
        parts.append(f'<text x="{x0 - 4}" y="{top + 4}" text-anchor="end">{peak}</text>'
                     f'<text x="{x0 - 4}" y="{top + ph}" text-anchor="end">0</text>')
        parts.append(f'<text x="{x0}" y="{top + ph + 14}" text-anchor="start">{esc(_fmt(edges[0]))}</text>'
                     f'<text x="{x0 + pw}" y="{top + ph + 14}" text-anchor="end">{esc(_fmt(edges[-1]))}</text>'
                     f'<text x="{x0 + pw / 2:.1f}" y="{top + ph + 28}" text-anchor="middle" fill="#555">'
                     f'{len(v)} values</text>')
    parts.append("</svg>")
    return "".join(parts)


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


def plot(image: bytes | str | None, alt: str) -> str:
    """A plot in the page: PNG bytes as an embedded image, an SVG (:func:`histograms`) inline, None as nothing."""
    if image is None:
        return ""
    if isinstance(image, str):
        return f'<figure role="img" aria-label="{esc(alt)}">{image}</figure>'
    return f'<img class="plot" src="{data_uri(image)}" alt="{esc(alt)}">'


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
