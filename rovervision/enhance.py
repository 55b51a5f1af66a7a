"""Stage 2's science: contrast-limited adaptive histogram equalization (CLAHE) of a NavCam image.

Low-sun lunar frames put most of the scene in a few grey levels with deep shadows beside
bright rims; CLAHE spreads them tile by tile without blowing out noise (the clip limit),
which the detector and the SIFT matcher both need.
"""

from __future__ import annotations

import cv2
import numpy as np

CLIP_LIMIT = 2.0
TILES = (8, 8)


def clahe(
    image: np.ndarray, clip_limit: float = CLIP_LIMIT, tiles: tuple[int, int] = TILES
) -> np.ndarray:
    """The CLAHE-enhanced copy of a single-channel 8- or 16-bit image."""
    if image.ndim != 2 or image.dtype not in (np.uint8, np.uint16):
        raise ValueError(
            f"CLAHE needs a single-channel uint8 or uint16 image, got {image.dtype} {image.shape}"
        )
    if clip_limit <= 0 or min(tiles) < 1:
        raise ValueError(
            f"clip limit must be positive and tiles at least 1x1, got {clip_limit} and {tiles}"
        )
    return cv2.createCLAHE(clipLimit=clip_limit, tileGridSize=tuple(tiles)).apply(image)
