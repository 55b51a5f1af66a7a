"""A quicklook of a range map: the left image, the range in colour with its scale bar, and
where each pixel's range came from, side by side."""

from __future__ import annotations

import cv2
import numpy as np

from rovervision.depth.maps import SOURCE_NAMES, RangeMap

_SOURCE_COLOURS = {0: (0, 0, 0), 1: (80, 200, 80), 2: (220, 140, 40), 3: (60, 120, 240)}  # BGR
_BAR_PX = 40


def _log_range(range_m: np.ndarray, low: float, high: float) -> np.ndarray:
    with np.errstate(invalid="ignore", divide="ignore"):
        share = (np.log(range_m) - np.log(low)) / (np.log(high) - np.log(low))
    return (np.clip(np.nan_to_num(share, nan=0.0), 0, 1) * 255).astype(np.uint8)


def preview(
    image: np.ndarray, depth: RangeMap, low_m: float = 0.7, high_m: float = 50.0
) -> np.ndarray:
    """One BGR image: the frame, the range on a log colour scale (`low_m` to `high_m`, black
    where none) with a labelled bar below it, and the source of each pixel with a legend."""
    grey = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
    if grey.dtype == np.uint16:
        grey = (grey >> 8).astype(np.uint8)
    height, width = grey.shape
    frame = cv2.cvtColor(grey, cv2.COLOR_GRAY2BGR)
    coloured = cv2.applyColorMap(_log_range(depth.range_m, low_m, high_m), cv2.COLORMAP_TURBO)
    coloured[~depth.valid] = 0
    sources = np.zeros((height, width, 3), np.uint8)
    for code, colour in _SOURCE_COLOURS.items():
        sources[depth.source == code] = colour
    panels = np.hstack([frame, coloured, sources])
    bar = np.full((_BAR_PX, panels.shape[1], 3), 255, np.uint8)
    ramp = np.linspace(0, 255, width).astype(np.uint8)[None, :].repeat(_BAR_PX // 2, 0)
    bar[: _BAR_PX // 2, width : 2 * width] = cv2.applyColorMap(ramp, cv2.COLORMAP_TURBO)
    font, scale = cv2.FONT_HERSHEY_SIMPLEX, max(0.4, width / 1600)
    for value in (low_m, 1, 2, 5, 10, 20, high_m):
        if not low_m <= value <= high_m:
            continue
        share = (np.log(value) - np.log(low_m)) / (np.log(high_m) - np.log(low_m))
        x = width + round(float(share) * (width - 1))
        cv2.putText(
            bar, f"{value:g} m", (min(x, 2 * width - 60), _BAR_PX - 4), font, scale, (0, 0, 0), 1
        )
    x = 2 * width + 5
    for code, colour in _SOURCE_COLOURS.items():
        cv2.rectangle(bar, (x, 4), (x + 12, 16), colour, -1)
        cv2.putText(bar, SOURCE_NAMES[code], (x + 16, 16), font, scale, (0, 0, 0), 1)
        x += 20 + int(len(SOURCE_NAMES[code]) * 11 * scale / 0.4)
    return np.vstack([panels, bar])
