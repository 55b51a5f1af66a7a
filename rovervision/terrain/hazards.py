"""Where a Pragyan-size rover may drive: slope, step and roughness maps from a site's DEM.

Each cell is judged as the centre of a rover footprint, as JPL's GESTALT rates rover-size
planar patches of a grid for slope, steps and roughness (Goldberg, Maimone & Matthies,
"Stereo Vision and Rover Navigation Software for Planetary Exploration", IEEE Aerospace
Conference 2002). The heading is not known when a map is made, so the footprint window is a
square as wide as the footprint is long.

A wheel does not feel terrain finer than its contact patch, and a DEM's noise is finest of
all. So step and roughness are measured on the heights averaged over a wheel-size window
(`wheel_diameter_m`: 5 x 5 cells of 2 cm), a box filter over the known cells only (the
filtered heights over the filtered known-cell mask), an average known where `min_coverage` of
its wheel window is. Independent errors of sigma s give a footprint's 2025 raw cells a
peak-to-peak of about d2(2025) = 6.9 s, and their wheel averages one of 1.3 s (measured).
Real DEMs gain less: on the NavCam pair of sol 1280 the average lowered the median roughness
from 8.0 to 6.7 cm (5th percentile 5.4 to 3.9 cm), most of what it shows being coarser than
a wheel, terrain or errors shared by neighbouring cells.

- slope: of the least-squares plane through the known cells of the footprint window, from
  box-filtered moments (cv2.boxFilter over the known cells only, float64).
- step: the largest difference between the averaged heights of wheel positions up to about a
  wheel diameter apart: their largest minus smallest within a disc one cell wider than the
  wheel window each way (7 cells across, cv2.dilate minus cv2.erode, unknown cells left
  out). The average spreads a vertical step into a ramp as wide as the wheel window; the disc
  spans that ramp whole, and a plane at the 20 degree slope limit reads as 4.4 cm across it,
  within the 5 cm step limit.
- roughness: as VICAR's MARSROUGH, the peak-to-peak deviation of the window's averaged
  heights from that plane, measured perpendicular to it. It is evaluated exactly, over every
  known cell of the window, at every `roughness_stride_cells`-th cell in each direction; each
  cell then takes the largest of the four evaluated centres around it, so a rough spot's
  hazard may widen by up to one stride but is not smoothed away.

Each measure has a band from the DEM's height sigmas:

- slope: the rms error of the fitted gradient, sqrt(var b + var c) of the least-squares
  plane through the window's n known cells of root-mean-square sigma s, their errors taken
  as independent, in degrees; it bounds the error of the gradient's length.
- step and roughness: noise biases a peak-to-peak up, and moves it by at most the noise's
  own peak-to-peak. An averaged height keeps its cells' root-mean-square sigma: most of a
  cell's error is common to its wheel window (`_wheel_average` says why), so averaging is
  not taken to shrink it. The noise's peak-to-peak is then about d2(n) s, d2 the expected
  range of n standard normals, s the root-mean-square sigma of the window's averaged heights
  and n the number of independent wheel-size patches of cells they draw on (`_patches`,
  rounded up): d2(97) = 5.0 over a full footprint, d2(5) = 2.3 over a step's disc. Counting
  patches, not cells, suits errors correlated over a few cells: simulated (Gaussian noise of
  sigma s blurred over 0-8 cells, then averaged over the wheel), the noise's mean
  peak-to-peak was 1.3-4.7 s over a footprint and 0.6-1.5 s over a step's disc, within
  those bands for every blur. That is their band; roughness's is taken perpendicular to the
  plane and widened as the roughness is.

A test calls a cell a hazard only where its measure exceeds the limit by more than
`band_k` bands, and safe only where the measure plus `band_k` bands is within the limit. A
cell is a hazard if a test calls it one, safe if every test does, and unknown where a band
straddles a limit and no test calls it a hazard: the data cannot tell. A cell gets no
verdict either unless its own height is known (measured or hole-filled) and at least
`min_coverage` of its footprint window is known.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import cv2
import numpy as np
from numpy.lib.stride_tricks import sliding_window_view

from rovervision.terrain.dem import Dem

UNKNOWN, SAFE, HAZARD = 0, 1, 2
SLOPE, STEP, ROUGH = 1, 2, 4  # bits of HazardMaps.reasons


@dataclass(frozen=True)
class HazardConfig:
    """The rover and its limits. ISRO's published design figures for Pragyan are not in this
    repository: each default below says where it comes from."""

    # assumed from the issue: Pragyan is about 0.9 x 0.75 m, wheels about 0.1 m
    footprint_m: tuple[float, float] = (0.9, 0.75)
    wheel_diameter_m: float = 0.1
    # a conservative limit chosen here for a small rover on loose regolith, not a flight
    # value: GESTALT (above) tests slope this way, but the searched references did not give
    # MER's or MSL's numeric limit
    max_slope_deg: float = 20.0
    # half the wheel diameter, chosen here: a step taller than the wheel's radius meets the
    # wheel above its axle, where the step pushes the wheel down rather than up
    max_step_m: float = 0.05
    # half the wheel diameter again, as a bump or dip under the footprint, for want of
    # Pragyan's belly clearance
    max_roughness_m: float = 0.05
    # share of known cells in the footprint window for a verdict, and in a wheel window for
    # its averaged height
    min_coverage: float = 0.5
    roughness_stride_cells: int = 4  # roughness is evaluated exactly at every 4th cell
    # a verdict needs its measure 2 bands clear of the limit: noise moves a slope past twice
    # its band (a Rayleigh tail) in 1.8 % of windows; in the simulation of the module's
    # docstring the noise's peak-to-peak passed twice its band in at most 4 of 100,000 step
    # discs and in none of 29,000 footprints, whatever the blur
    band_k: float = 2.0


@dataclass(frozen=True, eq=False)
class HazardMaps:
    """Per-cell maps on the DEM's grid; NaN (or UNKNOWN) where there is no verdict."""

    slope_deg: np.ndarray  # float32, of the footprint window's least-squares plane
    step_m: np.ndarray  # float32, largest difference of wheel-averaged heights nearby
    roughness_m: np.ndarray  # float32, their peak-to-peak deviation from the footprint plane
    traversability: np.ndarray  # uint8: UNKNOWN 0, SAFE 1, HAZARD 2
    reasons: np.ndarray  # uint8 bits of the failed tests: SLOPE 1, STEP 2, ROUGH 4
    slope_band_deg: np.ndarray  # float32, each measure's band from the height sigmas
    step_band_m: np.ndarray
    roughness_band_m: np.ndarray


def _odd_cells(length_m: float, cell_m: float) -> int:
    """A window's side in cells: the nearest odd count, so that it is centred on a cell."""
    n = max(1, round(length_m / cell_m))
    return n if n % 2 else n + 1


def _box(image: np.ndarray, side: int) -> np.ndarray:
    """Sum over the side x side window around each cell; cells off the grid count zero."""
    return cv2.boxFilter(
        image, cv2.CV_64F, (side, side), normalize=False, borderType=cv2.BORDER_CONSTANT
    )


def _window_sigma(
    variance: np.ndarray, unbanded: np.ndarray, count: np.ndarray, window: int | np.ndarray
) -> np.ndarray:
    """The root-mean-square height sigma of each window's `count` known cells from their
    `variance` (0 where unknown); inf where a known cell of the window has no sigma. The
    window is a square of that side or a disc (`_disc`)."""

    def total(image: np.ndarray) -> np.ndarray:
        return _box(image, window) if isinstance(window, int) else _disc_sum(image, window)

    with np.errstate(invalid="ignore", divide="ignore"):
        rms = np.sqrt(np.maximum(total(variance), 0.0) / count)
    return np.where(total(unbanded) > 0.5, np.inf, rms)


@functools.lru_cache(maxsize=4)
def _range_table(largest: int) -> np.ndarray:
    """d2(n) for n = 0..largest: the expected range of n independent standard normals,
    the integral of 1 - Phi^n - (1 - Phi)^n over the line (zero at both ends of this one)."""
    x, dx = np.linspace(-8.5, 8.5, 851, retstep=True)
    cdf = 0.5 * (1.0 + np.array([math.erf(v / math.sqrt(2.0)) for v in x]))
    n = np.arange(largest + 1, dtype=np.float64)[:, None]
    table = (1.0 - cdf**n - (1.0 - cdf) ** n).sum(axis=1) * dx
    table[0] = 0.0
    return table


def _noise_range(count: np.ndarray, largest: int) -> np.ndarray:
    """d2 of each window's count of known cells or wheel patches (at most `largest`), the
    count rounded up: a part of a patch still brings a patch's worth of noise."""
    n = np.clip(np.ceil(count - 1e-9), 0, largest).astype(np.int64)
    return _range_table(largest)[n]


def _plane_fit(
    height: np.ndarray, side: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Least-squares plane z = a + b col + c row over the known cells of each window:
    (b, c) in metres per cell, the window's known-cell count, and var b + var c for cells
    of unit height variance, (sxx + syy) / (n det)."""
    known = np.isfinite(height)
    z = np.where(known, height, 0.0)
    k = known.astype(np.float64)
    rows, cols = height.shape
    col, row = np.meshgrid(np.arange(cols) - cols / 2, np.arange(rows) - rows / 2)
    n = _box(k, side)
    with np.errstate(invalid="ignore", divide="ignore"):
        mean = {name: _box(k * v, side) / n for name, v in (("x", col), ("y", row), ("z", z))}
        sxx = _box(k * col * col, side) / n - mean["x"] ** 2
        syy = _box(k * row * row, side) / n - mean["y"] ** 2
        sxy = _box(k * col * row, side) / n - mean["x"] * mean["y"]
        sxz = _box(col * z, side) / n - mean["x"] * mean["z"]
        syz = _box(row * z, side) / n - mean["y"] * mean["z"]
        det = sxx * syy - sxy * sxy
        b = (syy * sxz - sxy * syz) / det
        c = (sxx * syz - sxy * sxz) / det
        gain = (sxx + syy) / (n * det)
    return b, c, n, gain


def _peak_to_peak(
    height: np.ndarray, b: np.ndarray, c: np.ndarray, side: int, stride: int
) -> np.ndarray:
    """Peak-to-peak vertical deviation from the plane of slopes (b, c) of each window's
    known cells, at every `stride`-th cell in each direction (NaN where b is NaN)."""
    half = side // 2
    padded = np.pad(height.astype(np.float32), half, constant_values=np.nan)
    windows = sliding_window_view(padded, (side, side))[::stride, ::stride]
    b_s, c_s = b[::stride, ::stride], c[::stride, ::stride]
    offsets = np.arange(side, dtype=np.float32) - half
    out = np.full(b_s.shape, np.nan, np.float32)
    rows_at_once = max(1, 4_000_000 // (windows.shape[1] * side * side))
    for r in range(0, b_s.shape[0], rows_at_once):
        block = slice(r, r + rows_at_once)
        tilt = (
            b_s[block, :, None, None].astype(np.float32) * offsets[None, None, None, :]
            + c_s[block, :, None, None].astype(np.float32) * offsets[None, None, :, None]
        )
        residual = windows[block] - tilt
        out[block] = np.fmax.reduce(residual, axis=(2, 3)) - np.fmin.reduce(residual, axis=(2, 3))
    out[~np.isfinite(b_s)] = np.nan
    return out


def _widen_back(coarse: np.ndarray, stride: int, shape: tuple[int, int]) -> np.ndarray:
    """Each cell's largest value among the four evaluated centres around it."""
    if stride == 1:
        return coarse
    rows, cols = shape
    r0 = np.arange(rows) // stride
    c0 = np.arange(cols) // stride
    r1 = np.minimum(r0 + 1, coarse.shape[0] - 1)
    c1 = np.minimum(c0 + 1, coarse.shape[1] - 1)
    out = np.fmax(coarse[np.ix_(r0, c0)], coarse[np.ix_(r0, c1)])
    out = np.fmax(out, coarse[np.ix_(r1, c0)])
    return np.fmax(out, coarse[np.ix_(r1, c1)])


def _disc(side: int) -> np.ndarray:
    """A side x side disc of ones (OpenCV's ellipse structuring element), uint8."""
    return cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (side, side))


def _disc_sum(image: np.ndarray, disc: np.ndarray) -> np.ndarray:
    """Sum over the disc around each cell; cells off the grid count zero."""
    return cv2.filter2D(image, cv2.CV_64F, disc.astype(np.float64), borderType=cv2.BORDER_CONSTANT)


def _wheel_average(
    height: np.ndarray, variance: np.ndarray, unbanded: np.ndarray, wheel: int, least: float
) -> tuple[np.ndarray, np.ndarray]:
    """Each cell's height averaged over the known cells of its wheel x wheel window, NaN
    where fewer than `least` of them are known, and that average's sigma: the root-mean-square
    sigma of those cells, not divided by sqrt(n) (inf where one of them has no sigma)."""
    known = np.isfinite(height)
    count = _box(known.astype(np.float64), wheel)
    kept = count >= least
    with np.errstate(invalid="ignore", divide="ignore"):
        mean = _box(np.where(known, height, 0.0), wheel) / count
        # The sigma of a mean of n cells is s / sqrt(n) times a correlation factor, 1 only if
        # their errors are independent, and here they are not: a stereo point's disparity
        # is refined over a 9 px window at half size, which spans 3-16 cells of the ground at
        # 3-5 m from Mars 2020's NavCam (1.3 mrad per pixel of its 1280 px frames), so
        # neighbouring cells share most of their error. Measured on sol 1280 (cells with a
        # full wheel window), the cells scatter about their wheel average by 3.8 mm rms
        # against sigmas of 6.2 mm (median), where independent errors would scatter by
        # 6.1 mm. Terrain only adds to that scatter and a cell's error variance is the
        # scatter's plus its average's, so the average's error is at least
        # sqrt(1 - (3.8 / 6.2)^2) = 0.79 of a cell's. The DEM's sigmas were also found 2.3x
        # too small on a rendered site. So the factor taken is sqrt(n), the conservative
        # end: the average keeps its cells' root-mean-square sigma, at most 1 / 0.79 = 1.27x
        # what sol 1280 allows. The gain is in the measures, not in this sigma: noise finer
        # than a wheel no longer reads as step or roughness, and their bands count wheel
        # patches, not cells (`_patches`).
        sigma = _window_sigma(variance, unbanded, count, wheel)
    return np.where(kept, mean, np.nan), np.where(kept, sigma, np.nan)


def _patches(known: np.ndarray, reach: int | np.ndarray, wheel: int) -> np.ndarray:
    """The number of independent wheel-size patches a window's averaged heights draw on: the
    known cells within `reach` (the window grown by the wheel window: a square of that side
    or a kernel) over the wheel window's cells."""
    k = known.astype(np.float64)
    total = _box(k, reach) if isinstance(reach, int) else _disc_sum(k, reach)
    return total / (wheel * wheel)


def _step(smooth: np.ndarray, disc: np.ndarray) -> np.ndarray:
    """Largest minus smallest known height within the disc around each known cell."""
    known = np.isfinite(smooth)
    high = cv2.dilate(np.where(known, smooth, -np.inf).astype(np.float32), disc)
    low = cv2.erode(np.where(known, smooth, np.inf).astype(np.float32), disc)
    with np.errstate(over="ignore", invalid="ignore"):  # -inf - inf where nothing is known
        return np.where(known, high - low, np.nan)


def hazard_maps(dem: Dem, conf: HazardConfig = HazardConfig()) -> HazardMaps:
    """Slope, step and roughness maps of `dem`, their bands, and each cell's verdict for the
    rover. A known height without a sigma gives the windows holding it no band: no verdict."""
    height = dem.height.astype(np.float64)
    known = np.isfinite(height)
    height -= height[known].mean() if known.any() else 0.0  # small numbers keep moments exact
    given = dem.height_sigma.astype(np.float64)
    banded = known & np.isfinite(given)
    variance = np.where(banded, given**2, 0.0)
    unbanded = (known & ~banded).astype(np.float64)
    side = _odd_cells(max(conf.footprint_m), dem.cell_m)
    b, c, known_in_window, gain = _plane_fit(height, side)
    covered = known & (known_in_window >= conf.min_coverage * side * side)
    b[~covered] = np.nan
    c[~covered] = np.nan
    tan_slope = np.hypot(b, c) / dem.cell_m
    slope = np.degrees(np.arctan(tan_slope))
    wheel = _odd_cells(conf.wheel_diameter_m, dem.cell_m)
    smooth, smooth_sigma = _wheel_average(
        height, variance, unbanded, wheel, conf.min_coverage * wheel * wheel
    )
    smoothed = np.isfinite(smooth)
    smooth_variance = np.where(smoothed & np.isfinite(smooth_sigma), smooth_sigma, 0.0) ** 2
    smooth_unbanded = (smoothed & np.isinf(smooth_sigma)).astype(np.float64)
    stride = max(1, conf.roughness_stride_cells)
    perpendicular = 1.0 / np.sqrt(1.0 + tan_slope[::stride, ::stride] ** 2)
    coarse = _peak_to_peak(smooth, b, c, side, stride) * perpendicular
    rough = _widen_back(coarse, stride, height.shape)
    disc = _disc(wheel + 2)
    step = _step(smooth, disc)
    # the cells the averaged heights of a window draw on: the window grown by a wheel window
    rough_reach = side + wheel - 1
    step_reach = cv2.dilate(np.pad(disc, wheel // 2), np.ones((wheel, wheel), np.uint8))
    footprint_sigma = _window_sigma(variance, unbanded, known_in_window, side)
    smoothed_in_window = _box(smoothed.astype(np.float64), side)
    smoothed_in_disc = _disc_sum(smoothed.astype(np.float64), disc)
    with np.errstate(invalid="ignore"):  # 0 x inf: one cell, its sigma unknown, has no band
        tan_band = np.sqrt(gain) * footprint_sigma / dem.cell_m
        slope_band = np.degrees(tan_band / (1.0 + tan_slope**2))
        rough_sigma = _window_sigma(smooth_variance, smooth_unbanded, smoothed_in_window, side)
        patches = _patches(known, rough_reach, wheel)[::stride, ::stride]
        noise = _noise_range(patches, math.ceil(rough_reach**2 / wheel**2))
        coarse_band = noise * rough_sigma[::stride, ::stride] * perpendicular
        rough_band = _widen_back(coarse_band, stride, height.shape)
        step_sigma = _window_sigma(smooth_variance, smooth_unbanded, smoothed_in_disc, disc)
        patches = _patches(known, step_reach, wheel)
        step_band = _noise_range(patches, math.ceil(step_reach.sum() / wheel**2)) * step_sigma
    judged = covered & np.isfinite(slope) & np.isfinite(rough) & np.isfinite(step)
    reasons = np.zeros(height.shape, np.uint8)
    safe = judged.copy()
    tests = (
        (slope, slope_band, conf.max_slope_deg, SLOPE),
        (step, step_band, conf.max_step_m, STEP),
        (rough, rough_band, conf.max_roughness_m, ROUGH),
    )
    for measure, band, limit, bit in tests:
        reasons[judged & (measure - conf.band_k * band > limit)] |= bit
        safe &= measure + conf.band_k * band <= limit
    verdict = np.where(reasons > 0, HAZARD, np.where(safe, SAFE, UNKNOWN)).astype(np.uint8)

    def masked(values: np.ndarray) -> np.ndarray:
        return np.where(judged, values, np.nan).astype(np.float32)

    return HazardMaps(
        slope_deg=masked(slope),
        step_m=masked(step),
        roughness_m=masked(rough),
        traversability=verdict,
        reasons=reasons,
        slope_band_deg=masked(slope_band),
        step_band_m=masked(step_band),
        roughness_band_m=masked(rough_band),
    )
