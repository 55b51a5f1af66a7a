"""A contact sheet of a drop's left images with their truth boxes, to look at a drop at a glance."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import cv2
import numpy as np

from roverpipeline.synth.yolo import YoloExample

COLOURS = {"crater": (80, 200, 255), "rock": (90, 255, 90), "artifact": (255, 120, 60)}  # BGR


def contact_sheet(
    examples: Sequence[YoloExample], *, columns: int = 4, thumb: int = 384
) -> np.ndarray:
    """Thumbnails of the images with class-coloured boxes, `columns` a row."""
    tiles = []
    for example in examples:
        grey = cv2.imdecode(np.frombuffer(example.png, np.uint8), cv2.IMREAD_GRAYSCALE)
        scale = thumb / max(grey.shape)
        tile = cv2.cvtColor(
            cv2.resize(grey, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA),
            cv2.COLOR_GRAY2BGR,
        )
        for cls, (x0, y0, x1, y1) in example.boxes:
            p0 = (int(x0 * scale), int(y0 * scale))
            p1 = (int((x1 + 1) * scale), int((y1 + 1) * scale))
            cv2.rectangle(tile, p0, p1, COLOURS[cls], 1)
        cv2.putText(
            tile, example.product[12:27], (4, 14), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (255, 255, 255), 1
        )
        tiles.append(tile)
    height, width = tiles[0].shape[:2]
    while len(tiles) % columns:
        tiles.append(np.zeros((height, width, 3), np.uint8))
    rows = [np.hstack(tiles[k : k + columns]) for k in range(0, len(tiles), columns)]
    return np.vstack(rows)


def write_preview(path: Path, examples: Sequence[YoloExample]) -> Path:
    """Write the contact sheet of the left images as a PNG."""
    left = [e for e in examples if "_ncl_" in e.product]
    cv2.imwrite(str(path), contact_sheet(left))
    return path
