"""Hazard maps for a Pragyan-size rover: slope, steps, roughness, their bands from the DEM's
height sigmas, the verdicts, and their PNG."""

from __future__ import annotations

import dataclasses
import math

import cv2
import numpy as np
import pytest
from numpy.lib.stride_tricks import sliding_window_view

from rovervision.terrain import (
    HAZARD,
    ROUGH,
    SAFE,
    SLOPE,
    STEP,
    UNKNOWN,
    Dem,
    HazardConfig,
    hazard_image,
    hazard_maps,
)
from rovervision.terrain.images import LEGEND_HEIGHT_PX, LEGEND_MIN_WIDTH_PX, UNKNOWN_BGR

CELL = 0.02
N = 151  # 3 x 3 m, the origin at cell (75, 75)
SURE = 0.001  # the DEM's floor on a cell's height sigma


def _dem(height: np.ndarray, sigma: float = SURE) -> Dem:
    shape = height.shape
    return Dem(
        height=height.astype(np.float32),
        height_sigma=np.full(shape, sigma, np.float32),
        count=np.ones(shape, np.int32),
        spread=np.zeros(shape, np.float32),
        ortho=np.full(shape, 0.5, np.float32),
        filled=np.zeros(shape, bool),
        x0=-(shape[1] // 2) * CELL,
        y0=(shape[0] // 2) * CELL,
        cell_m=CELL,
    )


def _xy() -> tuple[np.ndarray, np.ndarray]:
    rows, cols = np.indices((N, N))
    return (cols - N // 2) * CELL, (N // 2 - rows) * CELL


def _col_at(x: float) -> int:
    return N // 2 + round(x / CELL)


def _shares(maps) -> dict[int, float]:
    """The share of the judged cells (those with measures) of each verdict."""
    verdict = maps.traversability[np.isfinite(maps.slope_deg)]
    return {code: float(np.mean(verdict == code)) for code in (UNKNOWN, SAFE, HAZARD)}


def test_the_slope_of_a_tilted_plane_is_atan_of_its_gradient():
    x, y = _xy()
    maps = hazard_maps(_dem(0.1 * x + 0.05 * y))
    judged = maps.traversability != UNKNOWN
    assert judged[20:-20, 20:-20].all()
    expected = math.degrees(math.atan(math.hypot(0.1, 0.05)))
    assert np.abs(maps.slope_deg[judged] - expected).max() < 0.2
    assert (maps.traversability[judged] == SAFE).all()
    steep = hazard_maps(_dem(0.5 * x))  # 26.6 degrees
    assert (steep.reasons[steep.traversability != UNKNOWN] & SLOPE).all()
    # just under the slope limit, along an axis or a diagonal, the step's disc of averaged
    # heights (7 cells) reads the tilt as 4.1 and 3.9 cm: within the 5 cm step limit
    tan_19 = math.tan(math.radians(19.0))
    for height in (tan_19 * x, tan_19 * (x + y) / math.sqrt(2)):
        maps = hazard_maps(_dem(height))
        judged = maps.traversability != UNKNOWN
        assert judged[22:-22, 22:-22].all() and (maps.traversability[judged] == SAFE).all()
        assert np.nanmax(maps.step_m) < 0.042


def test_a_cliff_is_a_step_hazard_along_its_line_and_not_a_metre_away():
    x, _ = _xy()
    maps = hazard_maps(_dem(np.where(x > 0, 0.2, 0.0)))
    line = slice(20, -20), slice(_col_at(0.0), _col_at(0.0) + 2)
    assert (maps.reasons[line] & STEP).all() and (maps.traversability[line] == HAZARD).all()
    assert maps.step_m[line] == pytest.approx(0.2, abs=1e-6)
    for x_away in (-1.0, 1.0):
        away = slice(20, -20), _col_at(x_away)
        assert (maps.traversability[away] == SAFE).all() and (maps.step_m[away] == 0).all()


def test_a_rough_patch_is_rough_there_only():
    x, y = _xy()
    patch = (np.abs(x) < 0.15) & (np.abs(y) < 0.15)  # 15 x 15 cells
    # bumps and dips of a wheel's size: a checkerboard of 5 x 5 cell blocks at +-5 cm, whose
    # block centres keep their heights in the wheel-size average
    block = (np.arange(N) - N // 2 + 2) // 5
    checker = np.where((block[:, None] + block[None, :]) % 2 == 0, 0.05, -0.05)
    maps = hazard_maps(_dem(np.where(patch, checker, 0.0)))
    assert (maps.reasons[patch] & ROUGH).all()
    assert maps.roughness_m[N // 2, N // 2] == pytest.approx(0.1, abs=0.001)
    far = np.hypot(x, y) > 1.0
    judged = maps.traversability != UNKNOWN
    assert (maps.traversability[far & judged] == SAFE).all() and (far & judged).sum() > 2000
    # a texture finer than the wheel is what the wheel averages away: +-5 cm drawn anew in
    # each 2 cm cell reads as 2.0 cm (measured), safe within the 5 cm limit
    fine = np.where(patch, np.random.default_rng(3).uniform(-0.05, 0.05, (N, N)), 0.0)
    maps = hazard_maps(_dem(fine))
    assert maps.roughness_m[N // 2, N // 2] < 0.03 and (maps.traversability[patch] == SAFE).all()


def test_a_fifteen_centimetre_rock_on_flat_noisy_ground_is_a_hazard_there_only():
    x, y = _xy()
    r = np.hypot(x, y)
    rock = 0.15 * np.sqrt(np.clip(1.0 - (r / 0.15) ** 2, 0.0, None))  # 30 cm across
    noise = np.random.default_rng(37).normal(0.0, 0.004, (N, N))
    maps = hazard_maps(_dem(rock + noise, 0.004))
    on_rock = r < 0.15
    assert (maps.traversability[r < 0.3] == HAZARD).all() and (maps.reasons[on_rock] & ROUGH).all()
    assert maps.roughness_m[N // 2, N // 2] == pytest.approx(0.15, abs=0.01)
    assert np.mean((maps.reasons[on_rock] & STEP) > 0) > 0.8  # its flanks (measured 0.88)
    ring = (r > 0.9) & (r < 1.0) & (maps.traversability != UNKNOWN)
    assert ring.sum() > 500 and (maps.traversability[ring] == SAFE).all()


def test_a_smooth_flat_plane_is_safe_everywhere_judged():
    maps = hazard_maps(_dem(np.full((N, N), 1.5)))
    judged = maps.traversability != UNKNOWN
    assert judged[:, 22:-22].all() and judged[22:-22].all()  # all but the corners
    assert (maps.traversability[judged] == SAFE).all()
    assert not maps.reasons.any()
    assert np.nanmax(maps.slope_deg) == 0 and np.nanmax(maps.roughness_m) < 1e-6


def test_cells_with_too_few_known_cells_around_are_unknown():
    rng = np.random.default_rng(5)
    sparse = np.where(rng.random((N, N)) < 0.3, 0.0, np.nan)
    maps = hazard_maps(_dem(sparse))
    assert (maps.traversability == UNKNOWN).all() and np.isnan(maps.slope_deg).all()
    # a strip of known cells in an unknown field: each window of 45 x 45 cells sees the
    # whole strip, so 22 columns (0.49 of the window) are too few and 23 (0.51) enough
    for columns, verdict in ((22, UNKNOWN), (23, SAFE)):
        height = np.full((N, N), np.nan)
        height[:, 60 : 60 + columns] = 0.0
        maps = hazard_maps(_dem(height))
        assert (maps.traversability[75, 60 : 60 + columns] == verdict).all()
    height = np.zeros((N, N))
    height[100, 100] = np.nan
    maps = hazard_maps(_dem(height))
    assert maps.traversability[100, 100] == UNKNOWN  # its own height is unknown
    assert maps.traversability[100, 101] == SAFE


def test_roughness_is_the_peak_to_peak_perpendicular_deviation_from_the_window_plane():
    rng = np.random.default_rng(11)
    x, _ = _xy()
    height = 0.2 * x + rng.normal(0, 0.01, (N, N))
    exact = hazard_maps(_dem(height), HazardConfig(roughness_stride_cells=1)).roughness_m
    strided = hazard_maps(_dem(height)).roughness_m
    row, col, half = 60, 90, 22
    window = height[row - half : row + half + 1, col - half : col + half + 1]
    v, u = np.indices(window.shape)
    design = np.column_stack([np.ones(window.size), u.ravel(), v.ravel()])
    coeffs, *_ = np.linalg.lstsq(design, window.ravel(), rcond=None)
    # the deviations are those of the heights averaged over the 5 x 5 cell wheel window
    # from the plane fitted to the cells
    averaged = sliding_window_view(np.pad(height, 2), (5, 5)).mean(axis=(2, 3))
    around = averaged[row - half : row + half + 1, col - half : col + half + 1]
    residual = around.ravel() - design[:, 1:] @ coeffs[1:]
    perpendicular = np.ptp(residual) / math.sqrt(1 + (coeffs[1] ** 2 + coeffs[2] ** 2) / CELL**2)
    assert exact[row, col] == pytest.approx(perpendicular, abs=1e-5)
    # the strided evaluation is exact at its centres and takes the largest around each cell
    centres = np.isfinite(exact[::4, ::4])
    assert (strided[::4, ::4][centres] >= exact[::4, ::4][centres] - 1e-6).all()
    judged = np.isfinite(exact) & np.isfinite(strided)
    assert np.median(strided[judged] - exact[judged]) < 0.003


def test_the_hazard_image_colours_safe_green_hazards_red_and_unknown_grey():
    x, _ = _xy()
    height = np.where(x > 0, 0.2, 0.0)
    height[:10] = np.nan
    dem = _dem(height)
    maps = hazard_maps(dem)
    image = hazard_image(maps, dem)
    assert image.shape == (N + LEGEND_HEIGHT_PX, max(N, LEGEND_MIN_WIDTH_PX), 3)
    blue, green, red = (image[75, _col_at(0.0)]).astype(int)
    assert red > green + 40 and red > blue + 40
    blue, green, red = (image[75, _col_at(-1.0)]).astype(int)
    assert green > red + 40 and green > blue + 40
    assert tuple(image[5, 75]) == UNKNOWN_BGR
    assert (image[N:] < 128).any()  # the legend's text and scale bar


def test_noise_within_its_band_is_never_a_hazard():
    sigma = 0.002
    height = np.random.default_rng(13).normal(0.0, sigma, (N, N))
    # averaged over the wheel, independent noise of 2 mm reads as 2.6 mm of roughness (median)
    tight = HazardConfig(max_roughness_m=0.0015)
    # band_k 0 gives the verdicts before the bands: the noise reads as rough nearly everywhere
    unbanded = hazard_maps(_dem(height, sigma), dataclasses.replace(tight, band_k=0))
    assert _shares(unbanded)[HAZARD] > 0.99
    assert (unbanded.reasons[unbanded.reasons > 0] == ROUGH).all()
    maps = hazard_maps(_dem(height, sigma), tight)
    assert _shares(maps)[HAZARD] == 0 and _shares(maps)[UNKNOWN] == 1  # 1.5 mm: cannot tell
    assert _shares(hazard_maps(_dem(height, sigma)))[SAFE] == 1  # within 5 cm it can
    # the bands take most of a cell's error as shared with its neighbours, so independent
    # noise reads well within them (measured 0.26 of the band for roughness, 0.25 for step)
    for measure, band in (
        (maps.roughness_m, maps.roughness_band_m),
        (maps.step_m, maps.step_band_m),
    ):
        assert np.nanmedian(measure) < 0.35 * np.nanmedian(band)
    assert np.nanmedian(maps.roughness_band_m) == pytest.approx(4.99 * sigma, rel=0.01)  # d2(97)
    assert np.nanmedian(maps.step_band_m) == pytest.approx(2.33 * sigma, rel=0.01)  # d2(5)


def test_noise_shared_by_neighbouring_cells_reads_within_its_band():
    # errors correlated over a few cells, the bands' worst case (the module's docstring):
    # noise blurred over 2 cells, then scaled to the cells' sigma of 2 mm
    sigma = 0.002
    noise = np.random.default_rng(43).normal(0.0, 1.0, (N + 60, N + 60))
    noise = cv2.GaussianBlur(noise, (0, 0), 2.0)[30:-30, 30:-30]
    maps = hazard_maps(_dem(noise * sigma / noise.std(), sigma))
    assert _shares(maps)[SAFE] == 1
    rough = maps.roughness_m / maps.roughness_band_m
    step = maps.step_m / maps.step_band_m
    # measured: roughness 0.91 of its band at the median and 1.16 at most, so at no limit
    # can such noise make a roughness hazard, which needs 2 bands; step 0.63 and 1.95
    assert np.nanmedian(rough) < 1.0 and np.nanmax(rough) < 1.5
    assert np.nanmedian(step) < 0.75 and np.mean(step[np.isfinite(step)] > 2.0) < 0.001


def test_flat_ground_under_four_millimetres_of_noise_is_safe_on_most_cells():
    # a real NavCam DEM's cells (2 cm) have sigmas of 4-7 mm (sol 1280): on the raw cells a
    # footprint's noise alone read as d2(2025) x 4 mm = 2.8 cm of roughness with a band as
    # wide, and no cell was ever safe (this grid: every judged cell unknown)
    sigma = 0.004
    for seed in (29, 30, 31):
        height = np.random.default_rng(seed).normal(0.0, sigma, (N, N))
        maps = hazard_maps(_dem(height, sigma))
        # measured 1.0 of the judged cells for each draw; a margin of 5 % for other draws
        assert _shares(maps)[SAFE] > 0.95 and _shares(maps)[HAZARD] == 0
        # measured at most 4.6 cm: the roughness plus 2 bands of 2.0 cm, under the 5 cm limit
        assert np.nanmax(maps.roughness_m + 2 * maps.roughness_band_m) < 0.048


def test_a_ten_centimetre_step_under_five_millimetres_of_noise_is_still_a_hazard():
    x, _ = _xy()
    height = np.where(x > 0, 0.1, 0.0) + np.random.default_rng(17).normal(0.0, 0.005, (N, N))
    maps = hazard_maps(_dem(height, 0.005))
    line = slice(20, -20), slice(_col_at(0.0), _col_at(0.0) + 2)
    assert (maps.traversability[line] == HAZARD).all() and (maps.reasons[line] & STEP).all()
    # measured at least 7.5 cm past twice the band, against the 5 cm limit
    assert (maps.step_m[line] - 2 * maps.step_band_m[line]).min() > 0.06
    for x_away in (-1.0, 1.0):  # a metre away the 5 mm noise leaves flat ground undecided
        assert (maps.traversability[20:-20, _col_at(x_away)] == UNKNOWN).all()


def test_a_step_near_its_limit_is_unknown_under_a_wide_band_and_a_hazard_under_a_narrow_one():
    x, _ = _xy()
    line = slice(20, -20), slice(_col_at(0.0), _col_at(0.0) + 2)
    for sigma, verdict in ((0.005, UNKNOWN), (0.0005, HAZARD)):
        noise = np.random.default_rng(19).normal(0.0, sigma, (N, N))
        maps = hazard_maps(_dem(np.where(x > 0, 0.055, 0.0) + noise, sigma))
        assert (maps.traversability[line] == verdict).all()
        assert bool(maps.reasons[line].any()) == (verdict == HAZARD)


def test_the_slope_band_is_the_plane_fits_gradient_error():
    sigma, side = 0.01, 45
    x, y = _xy()
    true = math.degrees(math.atan(math.hypot(0.1, 0.05)))
    errors, bands = [], []
    for seed in range(4):
        noise = np.random.default_rng(23 + seed).normal(0.0, sigma, (N, N))
        maps = hazard_maps(_dem(0.1 * x + 0.05 * y + noise, sigma))
        errors.append(maps.slope_deg[22:-22, 22:-22] - true)
        bands.append(maps.slope_band_deg[22:-22, 22:-22])
    # a full window: var b = var c = sigma^2 / (n sxx), sxx that of 45 evenly spaced cells
    tan_band = math.sqrt(2 * sigma**2 / (side**2 * (side**2 - 1) / 12)) / CELL
    expected = math.degrees(tan_band / (1 + 0.1**2 + 0.05**2))
    assert np.asarray(bands) == pytest.approx(expected, rel=1e-3)  # at the measured slope
    # the band bounds the gradient's error; a tilted plane's slope errs by its radial part
    # alone, 1 / sqrt(2) of it (measured 0.72 over these 4 noise draws, 0.70 over 20)
    rms = math.sqrt(np.mean(np.square(errors)))
    assert rms / expected == pytest.approx(1 / math.sqrt(2), abs=0.08)


def test_a_known_height_without_a_sigma_gets_no_verdict_within_its_windows():
    dem = _dem(np.zeros((N, N)))
    dem.height_sigma[100, 100] = np.nan
    maps = hazard_maps(dem)
    assert np.isinf(maps.step_band_m[100, 100]) and np.isinf(maps.roughness_band_m[100, 80])
    # the averages of the wheel windows holding it (2 cells each way) have no sigma, nor the
    # step's discs around those (3 cells more)
    assert np.isinf(maps.step_band_m[100, 95]) and np.isfinite(maps.step_band_m[100, 94])
    # the footprint windows holding those averages (24 cells each way), widened to the
    # strided centres
    assert (maps.traversability[100, 72:128] == UNKNOWN).all()
    assert maps.traversability[100, 71] == maps.traversability[100, 128] == SAFE
    assert maps.traversability[40, 40] == SAFE
