"""The black lunar sky: never given a depth.

On the Moon the sky is black, but so are hard shadows on the ground. Sky is the dark region
that reaches the top edge of the frame; a shadow is closed off from the top by the lit
terrain of the horizon in between.
"""

from __future__ import annotations

import cv2
import numpy as np

SKY_LEVEL = 8  # grey level (8-bit) at or below which a pixel may be sky


def sky_mask(image: np.ndarray, level: int = SKY_LEVEL) -> np.ndarray:
    """True where `image` (grey, 8 or 16 bit) shows sky: dark pixels connected to the top row."""
    if image.ndim == 3:
        image = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
    if image.dtype == np.uint16:
        image = (image >> 8).astype(np.uint8)
    dark = (cv2.medianBlur(image, 5) <= level).astype(np.uint8)
    count, labels = cv2.connectedComponents(dark, connectivity=4)
    if count <= 1:
        return np.zeros(image.shape, bool)
    touching = np.unique(labels[0][dark[0] > 0])
    return np.isin(labels, touching[touching > 0])
