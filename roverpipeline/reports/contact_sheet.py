"""The contact sheet (the paper's figure 2): each pair's enhanced left image with the boxes the
detector found and, on the objects that got one, their distance.

Boxes are drawn after scaling, so the labels stay readable at the size they are shown; a
box with a distance is drawn thick and labelled, a detection that got none thin, so a reader
sees at a glance what matching and triangulation kept.
"""

from __future__ import annotations

from collections.abc import Sequence

import cv2
import numpy as np

CLASS_BGR = {  # one colour per detector class; anything else is white
    "crater": (255, 200, 0),  # cyan-blue
    "rock": (0, 220, 255),  # amber
    "artifact": (255, 0, 255),  # magenta
}
OTHER_BGR = (255, 255, 255)
TILE_PX = 400
_FONT = cv2.FONT_HERSHEY_SIMPLEX


def _bgr(image: np.ndarray) -> np.ndarray:
    """An 8-bit BGR copy of a grey or BGR image of 8 or 16 bits."""
    if image.dtype == np.uint16:
        image = (image >> 8).astype(np.uint8)
    elif image.dtype != np.uint8:
        raise ValueError(f"an image of type {image.dtype} is not an 8- or 16-bit image")
    if image.ndim == 2:
        return cv2.cvtColor(image, cv2.COLOR_GRAY2BGR)
    return image.copy()


def _box(row: dict, prefix: str, scale: float) -> tuple[tuple[int, int], tuple[int, int]]:
    x0, y0, x1, y1 = (row[f"{prefix}{k}"] * scale for k in ("x0", "y0", "x1", "y1"))
    return (round(x0), round(y0)), (round(x1), round(y1))


def _label(tile: np.ndarray, words: str, corner: tuple[int, int], colour) -> None:
    """`words` on a dark band just above `corner` (below it at the top edge)."""
    (width, height), base = cv2.getTextSize(words, _FONT, 0.42, 1)
    x = min(max(corner[0], 0), max(tile.shape[1] - width - 2, 0))
    y = corner[1] - 3 if corner[1] - height - base - 3 >= 0 else corner[1] + height + 4
    cv2.rectangle(tile, (x, y - height - 2), (x + width + 2, y + base), (20, 20, 20), cv2.FILLED)
    cv2.putText(tile, words, (x + 1, y), _FONT, 0.42, colour, 1, cv2.LINE_AA)


def pair_tile(
    left: np.ndarray,
    detections: Sequence[dict],
    objects: Sequence[dict],
    tile_px: int = TILE_PX,
) -> np.ndarray:
    """The left image scaled to `tile_px` on its longer side (BGR), with its `detections` (rows of the
    detections table: x0..y1, class) drawn thin and its `objects` (rows of the objects
    table: left_x0..left_y1, class, range_m) thick, labelled with class and distance."""
    height, width = left.shape[:2]
    scale = tile_px / max(height, width)
    size = (max(1, round(width * scale)), max(1, round(height * scale)))
    interpolation = cv2.INTER_AREA if scale < 1 else cv2.INTER_LINEAR
    tile = _bgr(cv2.resize(left, size, interpolation=interpolation))
    for row in detections:
        start, end = _box(row, "", scale)
        cv2.rectangle(tile, start, end, CLASS_BGR.get(row["class"], OTHER_BGR), 1)
    for row in sorted(objects, key=lambda r: -r["range_m"]):  # the nearest labelled last, on top
        colour = CLASS_BGR.get(row["class"], OTHER_BGR)
        start, end = _box(row, "left_", scale)
        cv2.rectangle(tile, start, end, colour, 2)
        _label(tile, f"{row['class']} {row['range_m']:.2f} m", start, colour)
    return tile
