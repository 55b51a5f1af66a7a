"""A frame's dense range map: what every depth source returns and what fusion makes.

Range is metres along each left-image pixel's own camera-model ray (for CAHVORE the ray's
origin moves with the pixel), never a pinhole z. Pixels with no depth (sky, occlusions,
pixels no source could measure) are NaN in `range_m` and `error_m` and NONE in `source`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

# what gave a pixel its range (the `source` layer)
NONE = 0
STEREO = 1
MONO = 2  # our monocular network, aligned to metric
DEPTH_ANYTHING = 3  # Depth Anything V2, aligned to metric (or metric as it came)
SOURCE_NAMES = {NONE: "none", STEREO: "stereo", MONO: "mono", DEPTH_ANYTHING: "depth-anything"}


@dataclass(frozen=True)
class RangeMap:
    """Range (H, W) float32 metres, its error band (one sigma, metres) and source per pixel."""

    range_m: np.ndarray
    error_m: np.ndarray
    source: np.ndarray  # (H, W) uint8, one of the codes above

    def __post_init__(self) -> None:
        shape = self.range_m.shape
        if self.range_m.ndim != 2 or self.error_m.shape != shape or self.source.shape != shape:
            raise ValueError(
                f"range {self.range_m.shape}, error {self.error_m.shape} and source "
                f"{self.source.shape} must be one (H, W) shape"
            )

    @property
    def valid(self) -> np.ndarray:
        """Where a range was measured."""
        return np.isfinite(self.range_m)

    @classmethod
    def from_layers(cls, range_m: np.ndarray, error_m: np.ndarray, source_code: int) -> RangeMap:
        """A map from one source: the code where the range is finite, NONE elsewhere."""
        range_m = np.asarray(range_m, np.float32)
        valid = np.isfinite(range_m)
        error = np.where(valid, np.asarray(error_m, np.float32), np.float32(np.nan))
        source = np.where(valid, np.uint8(source_code), np.uint8(NONE)).astype(np.uint8)
        return cls(np.where(valid, range_m, np.float32(np.nan)), error.astype(np.float32), source)
