"""Where a Pragyan-size rover may drive: slope, step and roughness maps from a site's DEM.

Each cell is judged as the centre of a rover footprint, as JPL's GESTALT rates rover-size
planar patches of a grid for slope, steps and roughness (Goldberg, Maimone & Matthies,
"Stereo Vision and Rover Navigation Software for Planetary Exploration", IEEE Aerospace
Conference 2002). The heading is not known when a map is made, so the footprint window is a
square as wide as the footprint is long.

- slope: of the least-squares plane through the known cells of the footprint window, from
  box-filtered moments (cv2.boxFilter over the known cells only, float64).
- step: the largest height difference within a wheel-size window (cv2.dilate minus
  cv2.erode, unknown cells left out).
- roughness: as VICAR's MARSROUGH, the peak-to-peak deviation of the window's cells from that
  plane, measured perpendicular to it. It is evaluated exactly, over every known cell of the
  window, at every `roughness_stride_cells`-th cell in each direction; each cell then takes
  the largest of the four evaluated centres around it, so a rough spot's hazard may widen by
  up to one stride but is not smoothed away.

Each measure has a band from the DEM's height sigmas, s being the root-mean-square sigma of
the n known cells of the measure's window, their errors taken as independent:

- slope: the rms error of the fitted gradient, sqrt(var b + var c) of the least-squares
  plane through n cells of sigma s, in degrees; it bounds the error of the gradient's length.
- step and roughness: noise biases a peak-to-peak up, and moves it by at most the noise's
  own peak-to-peak, which is about d2(n) s, d2 the expected range of n standard normals (3.9
  over a 25-cell wheel window, 6.9 over 2025 footprint cells). That is their band;
  roughness's is taken perpendicular to the plane and widened as the roughness is.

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
    min_coverage: float = 0.5  # share of known cells in the footprint window for a verdict
    roughness_stride_cells: int = 4  # roughness is evaluated exactly at every 4th cell
    # a verdict needs its measure 2 bands clear of the limit: noise moves a slope past twice
    # its band (a Rayleigh tail) in 1.8 % of windows, a peak-to-peak past twice its band in
    # about 1 of 200,000 full wheel windows (25 cells), and in fewer of larger windows
    band_k: float = 2.0


@dataclass(frozen=True, eq=False)
class HazardMaps:
    """Per-cell maps on the DEM's grid; NaN (or UNKNOWN) where there is no verdict."""

    slope_deg: np.ndarray  # float32, of the footprint window's least-squares plane
    step_m: np.ndarray  # float32, largest height difference within a wheel-size window
    roughness_m: np.ndarray  # float32, peak-to-peak deviation from the footprint plane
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
    variance: np.ndarray, unbanded: np.ndarray, count: np.ndarray, side: int
) -> np.ndarray:
    """The root-mean-square height sigma of each window's `count` known cells from their
    `variance` (0 where unknown); inf where a known cell of the window has no sigma."""
    with np.errstate(invalid="ignore", divide="ignore"):
        rms = np.sqrt(np.maximum(_box(variance, side), 0.0) / count)
    return np.where(_box(unbanded, side) > 0.5, np.inf, rms)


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
    """d2 of each window's known-cell count (at most `largest`)."""
    n = np.clip(np.rint(count), 0, largest).astype(np.int64)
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


def _step(height: np.ndarray, side: int) -> np.ndarray:
    """Largest minus smallest known height within the side x side window of each cell."""
    known = np.isfinite(height)
    kernel = np.ones((side, side), np.uint8)
    high = cv2.dilate(np.where(known, height, -np.inf).astype(np.float32), kernel)
    low = cv2.erode(np.where(known, height, np.inf).astype(np.float32), kernel)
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
    stride = max(1, conf.roughness_stride_cells)
    perpendicular = 1.0 / np.sqrt(1.0 + tan_slope[::stride, ::stride] ** 2)
    coarse = _peak_to_peak(height, b, c, side, stride) * perpendicular
    rough = _widen_back(coarse, stride, height.shape)
    wheel = _odd_cells(conf.wheel_diameter_m, dem.cell_m)
    step = _step(height, wheel)
    footprint_sigma = _window_sigma(variance, unbanded, known_in_window, side)
    with np.errstate(invalid="ignore"):  # 0 x inf: one cell, its sigma unknown, has no band
        tan_band = np.sqrt(gain) * footprint_sigma / dem.cell_m
        slope_band = np.degrees(tan_band / (1.0 + tan_slope**2))
        noise = _noise_range(known_in_window[::stride, ::stride], side * side)
        coarse_band = noise * footprint_sigma[::stride, ::stride] * perpendicular
        rough_band = _widen_back(coarse_band, stride, height.shape)
        known_in_wheel = _box(known.astype(np.float64), wheel)
        noise = _noise_range(known_in_wheel, wheel * wheel)
        step_band = noise * _window_sigma(variance, unbanded, known_in_wheel, wheel)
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
