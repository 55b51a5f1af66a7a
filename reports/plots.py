"""Scatter plots as SVG text, for the report's figures of distances.

A report holds a few plots of some hundred points each; writing them as SVG here takes a
fraction of what importing and drawing with matplotlib took, and the page stays one
self-contained file (the SVG is inlined as a data: URI like the images).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from xml.sax.saxutils import escape, quoteattr

WIDTH, HEIGHT = 560, 500  # pixels of the whole figure
LEFT, RIGHT, TOP, BOTTOM = 64, 16, 36, 52  # the margins around the plotting area
COLOURS = ("#1f77b4", "#ff7f0e", "#2ca02c", "#d62728", "#9467bd", "#8c564b")  # per series
BAND = "#dfe8f1"
SVG_NS = "http://www.w3.org/2000/svg"
FONT = {"font_family": "sans-serif", "font_size": 12}
TITLE_FONT = {"font_family": "sans-serif", "font_size": 14}


@dataclass(frozen=True)
class Axes:
    """The plotting area's data limits, and the mapping of data to pixels."""

    x: tuple[float, float]
    y: tuple[float, float]

    def px(self, x: float, y: float) -> tuple[float, float]:
        """Pixel coordinates of the data point (x, y)."""
        width, height = WIDTH - LEFT - RIGHT, HEIGHT - TOP - BOTTOM
        fx = (x - self.x[0]) / ((self.x[1] - self.x[0]) or 1.0)
        fy = (y - self.y[0]) / ((self.y[1] - self.y[0]) or 1.0)
        return LEFT + fx * width, TOP + (1 - fy) * height


def ticks(low: float, high: float, most: int = 8) -> list[float]:
    """Round values (1, 2 or 5 times a power of ten apart) from `low` to `high`, at most
    `most` of them."""
    span = high - low
    if not math.isfinite(span) or span <= 0:
        return [low]
    power = 10.0 ** math.floor(math.log10(span / most))
    step = next(m * power for m in (1, 2, 5, 10) if span / (m * power) <= most)
    first = math.ceil(low / step - 1e-9)
    return [round(i * step, 12) for i in range(first, math.floor(high / step + 1e-9) + 1)]


def _attributes(**attributes: object) -> str:
    """SVG attributes, their names with `-` for `_`, their values escaped."""
    return " ".join(
        f"{key.replace('_', '-')}={quoteattr(_number(value))}" for key, value in attributes.items()
    )


def _tag(name: str, content: str = "", **attributes: object) -> str:
    """One SVG element, empty unless given `content` (SVG already)."""
    shown = _attributes(**attributes)
    return f"<{name} {shown}>{content}</{name}>" if content else f"<{name} {shown}/>"


def _number(value: object) -> str:
    return f"{value:.1f}" if isinstance(value, float) else str(value)


def _text(words: str, x: float, y: float, **attributes: object) -> str:
    return _tag("text", escape(words), x=x, y=y, **FONT, **attributes)


def _frame(axes: Axes, title: str, x_label: str, y_label: str) -> list[str]:
    """The axes' box, ticks with their values, the axis labels and the title."""
    x0, y0 = axes.px(axes.x[0], axes.y[0])
    x1, y1 = axes.px(axes.x[1], axes.y[1])
    box = {"fill": "none", "stroke": "black", "stroke_width": 0.8}
    parts = [_tag("rect", x=x0, y=y1, width=x1 - x0, height=y0 - y1, **box)]
    for value in ticks(*axes.x):
        x, _ = axes.px(value, axes.y[0])
        parts.append(_tag("line", x1=x, y1=y0, x2=x, y2=y0 + 4, stroke="black"))
        parts.append(_text(f"{value:g}", x, y0 + 17, text_anchor="middle"))
    for value in ticks(*axes.y):
        _, y = axes.px(axes.x[0], value)
        parts.append(_tag("line", x1=x0 - 4, y1=y, x2=x0, y2=y, stroke="black"))
        parts.append(_text(f"{value:g}", x0 - 7, y + 4, text_anchor="end"))
    middle_y = (y0 + y1) / 2
    turned = f"rotate(-90 16 {middle_y:.1f})"
    return [
        *parts,
        _text(x_label, (x0 + x1) / 2, HEIGHT - 12, text_anchor="middle"),
        _text(y_label, 16, middle_y, text_anchor="middle", transform=turned),
        _tag("text", escape(title), x=WIDTH / 2, y=22, text_anchor="middle", **TITLE_FONT),
    ]


def _legend(entries: Sequence[tuple[str, str]]) -> list[str]:
    """(name, SVG mark at the origin) entries listed at the plotting area's top left."""
    parts = []
    for row, (name, mark) in enumerate(entries):
        x, y = LEFT + 14, TOP + 16 + 18 * row
        parts.append(_tag("g", mark, transform=f"translate({x} {y})"))
        parts.append(_text(name, x + 14, y + 4))
    return parts


def _band(axes: Axes, start: float, end: float) -> str:
    """A shaded strip from x `start` to `end`, the plotting area's height."""
    x0, y0 = axes.px(max(start, axes.x[0]), axes.y[0])
    x1, y1 = axes.px(min(end, axes.x[1]), axes.y[1])
    return _tag("rect", x=x0, y=y1, width=max(x1 - x0, 0.0), height=y0 - y1, fill=BAND)


def _points(axes: Axes, xs: Sequence[float], ys: Sequence[float], colour: str) -> str:
    dots = "".join(
        f'<circle cx="{px:.1f}" cy="{py:.1f}" r="2.6"/>'
        for px, py in (axes.px(x, y) for x, y in zip(xs, ys, strict=True))
    )
    return _tag("g", dots, fill=colour)


def scatter_svg(
    series: Mapping[str, tuple[Sequence[float], Sequence[float]]],
    *,
    title: str,
    x_label: str,
    y_label: str,
    x_limits: tuple[float, float],
    y_limits: tuple[float, float],
    line: tuple[str, tuple[float, float], tuple[float, float]] | None = None,
    band: tuple[str, float, float] | None = None,
) -> bytes:
    """Points of each named series (x values, y values) in a colour of their own, with an
    optional `line` (name, from, to) in black and a shaded vertical `band` (name, x from,
    x to) behind them, as SVG."""
    axes = Axes(x_limits, y_limits)
    parts, legend = [], []
    if band is not None:
        parts.append(_band(axes, band[1], band[2]))
        legend.append((band[0], _tag("rect", x=-5, y=-5, width=10, height=10, fill=BAND)))
    for index, (name, (xs, ys)) in enumerate(series.items()):
        colour = COLOURS[index % len(COLOURS)]
        parts.append(_points(axes, xs, ys, colour))
        legend.append((name, _tag("circle", r=3.5, fill=colour)))
    if line is not None:
        name, start, end = line
        (x0, y0), (x1, y1) = axes.px(*start), axes.px(*end)
        parts.append(_tag("line", x1=x0, y1=y0, x2=x1, y2=y1, stroke="black", stroke_width=0.8))
        legend.append((name, _tag("line", x1=-6, y1=0, x2=6, y2=0, stroke="black")))
    body = "\n".join([*parts, *_frame(axes, title, x_label, y_label), *_legend(legend)])
    size = _attributes(width=WIDTH, height=HEIGHT, viewBox=f"0 0 {WIDTH} {HEIGHT}")
    background = _tag("rect", width="100%", height="100%", fill="white")
    return f'<svg xmlns="{SVG_NS}" {size}>\n{background}\n{body}\n</svg>\n'.encode()
