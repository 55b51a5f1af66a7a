"""One range map per frame from its sources: stereo where it is sure, monocular elsewhere."""

from __future__ import annotations

import numpy as np

from rovervision.depth.maps import RangeMap


def fuse(
    stereo: RangeMap | None, mono: RangeMap | None, max_stereo_error: float = 0.02
) -> RangeMap:
    """Stereo pixels whose error band is within `max_stereo_error` of their range, and the
    aligned monocular map at every other pixel it covers; each pixel keeps its source."""
    maps = [m for m in (stereo, mono) if m is not None]
    if not maps:
        raise ValueError("fusion needs at least one range map")
    if len(maps) == 1:
        return maps[0]
    if stereo.range_m.shape != mono.range_m.shape:
        raise ValueError(f"stereo {stereo.range_m.shape} and mono {mono.range_m.shape} differ")
    with np.errstate(invalid="ignore"):
        sure = stereo.valid & (stereo.error_m <= max_stereo_error * stereo.range_m)
    take = np.where(sure, True, ~mono.valid & stereo.valid)
    return RangeMap(
        np.where(take, stereo.range_m, mono.range_m).astype(np.float32),
        np.where(take, stereo.error_m, mono.error_m).astype(np.float32),
        np.where(take, stereo.source, mono.source).astype(np.uint8),
    )
