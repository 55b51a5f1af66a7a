"""One range map per frame from its sources: stereo where it is sure, the monocular map
elsewhere, corrected by what the sure stereo pixels around it say.

One scale and shift per frame (rovervision.depth.align) leaves the monocular map wrong by a
share that varies over the frame (the network's relative depth is not exact), most where
stereo is missing: the far field, the ground behind a rock that the right camera does not
see, the strip of the left image outside the right camera's view. Around each pixel, the
sure stereo pixels and the monocular map say how one maps to the other: a line from log
monocular range to log stereo range, fitted by least squares over a Gaussian window (a
guided filter's local linear model, its slope pulled towards 1 so that a window holding one
range says "a factor" and not "a slope"). A line, not a factor: a window that holds a near
rock and the ground behind it, which the network has each wrong by its own share, corrects
both. The fit is made at a few scales, coarse first, a finer scale's where its window holds
enough stereo pixels; the residual of the fit there is the pixel's error band. Far from any
stereo pixel the correction fades out and the global fit's band stays.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from rovervision.depth.maps import RangeMap

_CELLS_PER_SIGMA = 4  # a window's fit is made on cells at most this many to its sigma


@dataclass(frozen=True)
class RangeFusionConfig:
    """How the maps are combined (all enter the depth stage's key)."""

    max_stereo_error: float = 0.02  # stereo pixels surer than this share of range are kept
    scales_px: tuple[float, ...] = (8.0, 16.0, 64.0, 256.0)  # Gaussian sigmas of the windows
    support: float = 0.3  # share of stereo pixels under a window for it to speak alone
    # the slope's pull towards 1: as if each window also held log ranges of this variance
    # that stereo and mono give alike
    slope_prior: float = 0.003
    shrink: int = 2  # the fit is made at 1/shrink of the frame's size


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
        x = np.where(mono.valid, np.log(mono.range_m), 0.0).astype(np.float32)
        y = np.where(both, np.log(stereo.range_m), 0.0).astype(np.float32)
    weight = both.astype(np.float32)
    wx = weight * x
    small = (max(1, width // conf.shrink), max(1, height // conf.shrink))
    # the weighted sums of 1, x, y, x^2, xy and y^2, averaged down to the fitting size
    sums = [
        cv2.resize(v, small, interpolation=cv2.INTER_AREA)
        for v in (weight, wx, y, wx * x, wx * y, y * y)
    ]
    offset = np.zeros(small[::-1], np.float32)
    slope = np.ones(small[::-1], np.float32)
    residual = np.zeros(small[::-1], np.float32)
    supported = np.zeros(small[::-1], np.float32)
    prior = np.float32(conf.slope_prior)
    for sigma in sorted(conf.scales_px, reverse=True):  # coarse first, finer where it holds
        a, b, miss, share = _window_fit(sums, sigma / conf.shrink, prior, conf.support)
        offset = share * a + (1 - share) * offset
        slope = share * b + (1 - share) * slope
        residual = share * miss + (1 - share) * residual
        supported = np.maximum(supported, share)
    offset, slope, residual, supported = (
        cv2.resize(v, (width, height), interpolation=cv2.INTER_LINEAR)
        for v in (offset, slope, residual, supported)
    )
    factor = offset + (slope - 1) * x
    return factor, np.sqrt(residual), supported


def _window_fit(
    sums: list[np.ndarray], sigma: float, prior: np.float32, support: float
) -> tuple[np.ndarray, ...]:
    """The line's offset and slope, its mean squared miss and the window's support, per cell
    of `sums`, over Gaussian windows of `sigma` cells. A wide window is fitted on cells
    averaged `sigma / _CELLS_PER_SIGMA` at a time and its fields resized back: they are as
    smooth as the window, and a blur's cost grows with its width."""
    height, width = sums[0].shape
    step = max(1, int(sigma // _CELLS_PER_SIGMA))
    if step > 1:
        coarse = (max(1, width // step), max(1, height // step))
        sums = [cv2.resize(v, coarse, interpolation=cv2.INTER_AREA) for v in sums]
    mass, *moments = (cv2.GaussianBlur(v, (0, 0), sigma / step) for v in sums)
    held = np.maximum(mass, 1e-6)
    mx, my, mxx, mxy, myy = (m / held for m in moments)
    var_x = np.maximum(mxx - mx * mx, 0.0)
    cov = mxy - mx * my
    var_y = np.maximum(myy - my * my, 0.0)
    slope = (cov + prior) / (var_x + prior)
    offset = my - slope * mx
    # the window's mean squared miss of the line: var_y - 2 b cov + b^2 var_x
    miss = np.maximum(var_y - 2 * slope * cov + slope * slope * var_x, 0.0)
    share = np.clip(mass / support, 0.0, 1.0)
    fields = (offset, slope, miss, share)
    if step > 1:
        fields = tuple(
            cv2.resize(v, (width, height), interpolation=cv2.INTER_LINEAR) for v in fields
        )
    return fields


def fuse(
    stereo: RangeMap | None,
    mono: RangeMap | None,
    conf: RangeFusionConfig | None = None,
    anchors: RangeMap | None = None,
) -> RangeMap:
    """Sure stereo pixels, and the locally corrected monocular map at every other pixel it
    covers (stereo's unsure ranges where it covers none); each pixel keeps its source. The
    correction fits on the sure pixels of `anchors` (default `stereo`): the stereo's ranges
    before its specks were dropped (`StereoDepth.matched_map`) anchor the monocular map where
    stereo is sparse, while the fused map takes none of them."""
    conf = conf or RangeFusionConfig()
    maps = [m for m in (stereo, mono) if m is not None]
    if not maps:
        raise ValueError("fusion needs at least one range map")
    if len(maps) == 1:
        return maps[0]
    if stereo.range_m.shape != mono.range_m.shape:
        raise ValueError(f"stereo {stereo.range_m.shape} and mono {mono.range_m.shape} differ")
    anchors = stereo if anchors is None else anchors
    if anchors.range_m.shape != mono.range_m.shape:
        raise ValueError(f"anchors {anchors.range_m.shape} and mono {mono.range_m.shape} differ")
    factor, spread, supported = local_correction(anchors, mono, conf)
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
