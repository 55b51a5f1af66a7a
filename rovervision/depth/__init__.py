"""Dense metric depth of a frame: stereo, monocular networks aligned to metric, and their fusion."""

from rovervision.depth.maps import (
    DEPTH_ANYTHING,
    MONO,
    NONE,
    SOURCE_NAMES,
    STEREO,
    RangeMap,
)

__all__ = ["DEPTH_ANYTHING", "MONO", "NONE", "SOURCE_NAMES", "STEREO", "RangeMap"]
