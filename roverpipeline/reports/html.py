"""A self-contained HTML page: inline CSS, images as data: URIs, every text escaped.

A report is one file that a person opens from the store, copies or mails on; nothing it shows
may depend on a server, a network, a script or a file beside it. Builders return `Html`, text
already escaped; they take plain text and escape it themselves, and a page refuses a part
that is not `Html`, so no name read from a drop reaches the page unescaped.
"""

from __future__ import annotations

import base64
import math
from collections.abc import Iterable, Sequence
from html import escape

import cv2
import numpy as np

_CSS = """
body { font-family: system-ui, sans-serif; margin: 24px auto; max-width: 1240px;
       padding: 0 16px; color: #1d232a; background: #fff; }
h1 { font-size: 1.6em; margin-bottom: 0.2em; }
h2 { font-size: 1.25em; border-bottom: 1px solid #ccd3da; padding-bottom: 4px;
     margin-top: 1.8em; }
h3 { font-size: 1.05em; margin-top: 1.2em; }
p.note { color: #55606b; font-size: 0.9em; }
nav a { margin-right: 14px; }
table { border-collapse: collapse; font-size: 0.88em; margin: 8px 0; }
th, td { border: 1px solid #d5dbe1; padding: 3px 8px; text-align: left; }
th { background: #eef1f4; }
td.num { text-align: right; font-variant-numeric: tabular-nums; }
tr.failed td { background: #fdecea; }
.gallery { display: grid; grid-template-columns: repeat(auto-fill, minmax(380px, 1fr));
           gap: 12px; }
figure { margin: 0; }
figure img { max-width: 100%; height: auto; border: 1px solid #ccd3da; display: block; }
figcaption { font-size: 0.8em; color: #44505b; margin-top: 3px; overflow-wrap: anywhere; }
"""


class Html(str):
    """Text that is HTML already (built here, its parts escaped)."""


def text(value: object) -> Html:
    """`value` as page text, with &, <, > and quotes escaped."""
    return Html(escape(str(value), quote=True))


def _join(parts: Iterable[Html]) -> Html:
    parts = list(parts)
    for part in parts:
        if not isinstance(part, Html):
            raise TypeError(f"a page part must be Html (escaped), got {type(part).__name__}")
    return Html("\n".join(parts))


def data_uri(data: bytes, mime: str) -> str:
    """`data` inline, as a data: URI of type `mime` (base64)."""
    return f"data:{mime};base64,{base64.b64encode(data).decode('ascii')}"


def encode_image(image: np.ndarray, *, jpeg_quality: int | None = None) -> tuple[bytes, str]:
    """An image array (grey or BGR) as PNG bytes, or JPEG with `jpeg_quality` (photographs
    of regolith are ten times smaller as JPEG); returns the bytes and their MIME type."""
    if jpeg_quality is None:
        ok, encoded = cv2.imencode(".png", image)
        mime = "image/png"
    else:
        ok, encoded = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, jpeg_quality])
        mime = "image/jpeg"
    if not ok:
        raise ValueError(f"an image of shape {image.shape} and type {image.dtype} did not encode")
    return encoded.tobytes(), mime


def image_uri(image: np.ndarray, *, jpeg_quality: int | None = None) -> str:
    """An image array as a data: URI (PNG, or JPEG with `jpeg_quality`)."""
    return data_uri(*encode_image(image, jpeg_quality=jpeg_quality))


def fit(image: np.ndarray, max_px: int) -> np.ndarray:
    """`image` shrunk (area-averaged) so that neither side exceeds `max_px`; never enlarged."""
    height, width = image.shape[:2]
    scale = max_px / max(height, width)
    if scale >= 1:
        return image
    size = (max(1, round(width * scale)), max(1, round(height * scale)))
    return cv2.resize(image, size, interpolation=cv2.INTER_AREA)


def figure(uri: str, alt: str, caption: str = "") -> Html:
    """An image (a data: URI) with its alternative text and an optional caption."""
    if not uri.startswith("data:"):
        raise ValueError("a report image must be inline (a data: URI), not a link")
    body = f'<img src="{escape(uri, quote=True)}" alt="{text(alt)}">'
    if caption:
        body += f"<figcaption>{text(caption)}</figcaption>"
    return Html(f"<figure>{body}</figure>")


def gallery(figures: Sequence[Html]) -> Html:
    """Figures in a grid of columns."""
    return Html(f'<div class="gallery">\n{_join(figures)}\n</div>')


def paragraph(value: str, *, note: bool = False) -> Html:
    """A paragraph of text; a `note` is set smaller and grey (what was left out, and why)."""
    opening = '<p class="note">' if note else "<p>"
    return Html(f"{opening}{text(value)}</p>")


def heading(value: str, level: int = 3) -> Html:
    """A sub-heading inside a section (h3 by default)."""
    return Html(f"<h{level}>{text(value)}</h{level}>")


def _cell(value: object) -> str:
    if value is None:
        return '<td class="num">-</td>'
    if isinstance(value, bool):
        return f"<td>{'yes' if value else 'no'}</td>"
    if isinstance(value, int):
        return f'<td class="num">{value}</td>'
    if isinstance(value, float):
        if not math.isfinite(value):
            return f'<td class="num">{text(value)}</td>'
        shown = f"{value:.3g}" if value and abs(value) < 1e-3 else f"{value:.3f}"
        return f'<td class="num">{shown}</td>'
    return f"<td>{text(value)}</td>"


def table(
    columns: Sequence[str],
    rows: Iterable[Sequence[object]],
    *,
    table_id: str | None = None,
    failed: Sequence[bool] | None = None,
) -> Html:
    """A table: a header of `columns`, a row per item of `rows`; numbers right-aligned,
    None as a dash; rows flagged in `failed` are shaded."""
    head = "".join(f"<th>{text(c)}</th>" for c in columns)
    body = []
    for index, row in enumerate(rows):
        if len(row) != len(columns):
            raise ValueError(f"row {index} has {len(row)} cells for {len(columns)} columns")
        shade = ' class="failed"' if failed is not None and failed[index] else ""
        body.append(f"<tr{shade}>{''.join(_cell(v) for v in row)}</tr>")
    ident = f' id="{text(table_id)}"' if table_id else ""
    return Html(
        f"<table{ident}><thead><tr>{head}</tr></thead>\n<tbody>\n"
        + "\n".join(body)
        + "\n</tbody></table>"
    )


def section(anchor: str, title: str, parts: Sequence[Html]) -> tuple[str, str, Html]:
    """A titled section of the page, reachable at #`anchor` from the page's contents."""
    return (
        anchor,
        title,
        Html(f'<section id="{text(anchor)}">\n<h2>{text(title)}</h2>\n{_join(parts)}\n</section>'),
    )


def page(title: str, intro: Sequence[Html], sections: Sequence[tuple[str, str, Html]]) -> str:
    """The whole document: title, an introduction, a contents line and the sections."""
    contents = " ".join(f'<a href="#{text(a)}">{text(t)}</a>' for a, t, _ in sections)
    return (
        "<!DOCTYPE html>\n"
        '<html lang="en">\n<head>\n<meta charset="utf-8">\n'
        # nothing may leave the file: no script, no fetch, images only from inside it
        '<meta http-equiv="Content-Security-Policy" '
        "content=\"default-src 'none'; img-src data:; style-src 'unsafe-inline'\">\n"
        f"<title>{text(title)}</title>\n<style>{_CSS}</style>\n</head>\n<body>\n"
        f"<h1>{text(title)}</h1>\n{_join(intro)}\n<nav>{contents}</nav>\n"
        + _join(body for _, _, body in sections)
        + "\n</body>\n</html>\n"
    )
