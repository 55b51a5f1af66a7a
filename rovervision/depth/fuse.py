"""One range map per frame from its sources: stereo where it is sure, the monocular map
elsewhere, corrected by what the sure stereo pixels around it say.

One scale and shift per frame (rovervision.depth.align) leaves the monocular map wrong by a
share that varies over the frame (the network's relative depth is not exact), most where
stereo is missing: the far field and the strip of the left image the right camera does not
see. Where both measured, the log ratio stereo / mono is that error; spread by normalised
convolution at a few scales (a scale's kernel holding enough stereo pixels speaks for its
pixel, a coarser one where it does not) it corrects the monocular pixels between and beside
them, and the spread of the ratio under the kernel is their error band. Far from any stereo
pixel the correction fades out and the global fit's band stays.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from rovervision.depth.maps import RangeMap


@dataclass(frozen=True)
class RangeFusionConfig:
    """How the maps are combined (all enter the depth stage's key)."""

    max_stereo_error: float = 0.02  # stereo pixels surer than this share of range are kept
    scales_px: tuple[float, ...] = (16.0, 64.0, 256.0)  # Gaussian sigmas of the correction
    support: float = 0.3  # share of stereo pixels under a kernel for it to speak alone
    shrink: int = 4  # the correction is computed at 1/shrink of the frame's size


def sure_stereo(stereo: RangeMap, max_stereo_error: float) -> np.ndarray:
    """Stereo pixels whose error band is within `max_stereo_error` of their range."""
    with np.errstate(invalid="ignore"):
        return stereo.valid & (stereo.error_m <= max_stereo_error * stereo.range_m)


def local_correction(
    stereo: RangeMap, mono: RangeMap, conf: RangeFusionConfig
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per pixel: the log factor that takes the monocular range to stereo's, its spread (one
    sigma, as a share of range), and how much of it the stereo pixels support (0-1)."""
    height, width = mono.range_m.shape
    both = sure_stereo(stereo, conf.max_stereo_error) & mono.valid
    with np.errstate(invalid="ignore", divide="ignore"):
        ratio = np.where(both, np.log(stereo.range_m / mono.range_m), 0.0).astype(np.float32)
    small = (max(1, width // conf.shrink), max(1, height // conf.shrink))
    weight = cv2.resize(both.astype(np.float32), small, interpolation=cv2.INTER_AREA)
    first = cv2.resize(ratio, small, interpolation=cv2.INTER_AREA)
    second = cv2.resize(ratio * ratio, small, interpolation=cv2.INTER_AREA)
    factor = np.zeros(small[::-1], np.float32)
    square = np.zeros(small[::-1], np.float32)
    supported = np.zeros(small[::-1], np.float32)
    for sigma in sorted(conf.scales_px, reverse=True):  # coarse first, finer where it holds
        blur = [cv2.GaussianBlur(x, (0, 0), sigma / conf.shrink) for x in (weight, first, second)]
        mass = np.maximum(blur[0], 1e-6)
        share = np.clip(blur[0] / conf.support, 0.0, 1.0)
        factor = share * blur[1] / mass + (1 - share) * factor
        square = share * blur[2] / mass + (1 - share) * square
        supported = np.maximum(supported, share)
    spread = np.sqrt(np.maximum(square - factor * factor, 0.0))
    size = (width, height)
    return tuple(
        cv2.resize(x, size, interpolation=cv2.INTER_LINEAR) for x in (factor, spread, supported)
    )


def fuse(
    stereo: RangeMap | None, mono: RangeMap | None, conf: RangeFusionConfig | None = None
) -> RangeMap:
    """Sure stereo pixels, and the locally corrected monocular map at every other pixel it
    covers (stereo's unsure ranges where it covers none); each pixel keeps its source."""
    conf = conf or RangeFusionConfig()
    maps = [m for m in (stereo, mono) if m is not None]
    if not maps:
        raise ValueError("fusion needs at least one range map")
    if len(maps) == 1:
        return maps[0]
    if stereo.range_m.shape != mono.range_m.shape:
        raise ValueError(f"stereo {stereo.range_m.shape} and mono {mono.range_m.shape} differ")
    factor, spread, supported = local_correction(stereo, mono, conf)
    corrected = mono.range_m * np.exp(factor)
    with np.errstate(invalid="ignore"):
        fitted = mono.error_m / mono.range_m  # the global fit's band, as a share of range
    band = corrected * (supported * spread + (1 - supported) * np.nan_to_num(fitted))
    take = np.where(sure_stereo(stereo, conf.max_stereo_error), True, ~mono.valid & stereo.valid)
    return RangeMap(
        np.where(take, stereo.range_m, corrected).astype(np.float32),
        np.where(take, stereo.error_m, band).astype(np.float32),
        np.where(take, stereo.source, mono.source).astype(np.uint8),
    )
