"""The site DEM: point2dem-style gridding of a point cloud, its height sigma, its hole fill,
its grid, and the renderings of a DEM."""

from __future__ import annotations

import math

import numpy as np
import pytest

from rovervision.terrain import (
    HAZARD,
    ROUGH,
    SAFE,
    DemConfig,
    HazardConfig,
    grid_dem,
    hazard_maps,
    height_image,
    height_sigma_image,
    hillshade,
    hillshade_image,
    ortho_image,
    vertical_band,
)
from rovervision.terrain.images import UNKNOWN_BGR

CONF = DemConfig(half_extent_m=1.0)  # 101 x 101 cells of 2 cm
SMALL_HOLE = (-0.5, 0.5)  # no point within 5 cm: the 3 x 3 cells around it see none
BIG_HOLE = (0.4, -0.4)  # no point within 32 cm: 31 x 31 cells unknown


def plane(x, y):
    return 0.1 * x + 0.05 * y


def _outside(xy: np.ndarray, centre: tuple[float, float], half: float) -> np.ndarray:
    return np.abs(xy - centre).max(axis=1) >= half


def _gaussians(xy: np.ndarray, dem, row: int, col: int) -> tuple[np.ndarray, np.ndarray]:
    """Which points are within the search radius of cell (row, col), and their Gaussians."""
    x, y = dem.xy_of(row, col)
    d2 = ((xy[:, 0] - x) ** 2 + (xy[:, 1] - y) ** 2) / CONF.cell_m**2
    near = d2 <= CONF.search_radius_cells**2
    return near, np.exp(-math.log(4) * d2[near])


@pytest.fixture(scope="module")
def cloud() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """200k random points on the plane over 2 x 2 m, less the two square holes; their
    intensities and error bands."""
    rng = np.random.default_rng(7)
    xy = rng.uniform(-1.0, 1.0, (200_000, 2))
    xy = xy[_outside(xy, SMALL_HOLE, 0.05) & _outside(xy, BIG_HOLE, 0.32)]
    xyz = np.column_stack([xy, plane(xy[:, 0], xy[:, 1])])
    return xyz, rng.uniform(0.2, 0.8, len(xyz)), rng.uniform(0.005, 0.02, len(xyz))


@pytest.fixture(scope="module")
def dem(cloud):
    xyz, intensity, error = cloud
    return grid_dem(xyz, intensity, CONF, error)


@pytest.fixture(scope="module")
def noisy():
    """200k points of a flat plane with 1 cm of vertical noise, each with that band, and their
    DEM without the sigma floor."""
    rng = np.random.default_rng(29)
    xy = rng.uniform(-1.0, 1.0, (200_000, 2))
    xyz = np.column_stack([xy, rng.normal(0.0, 0.01, len(xy))])
    unfloored = DemConfig(half_extent_m=1.0, min_sigma_m=0.0)
    return xyz, grid_dem(xyz, None, unfloored, np.full(len(xyz), 0.01))


def test_heights_equal_the_plane_to_well_under_a_millimetre(dem):
    rows, cols = np.indices(dem.shape)
    x, y = dem.xy_of(rows, cols)
    interior = (rows >= 3) & (rows < dem.shape[0] - 3) & (cols >= 3) & (cols < dem.shape[1] - 3)
    measured = interior & ~dem.filled & np.isfinite(dem.height)
    assert measured.sum() > 0.85 * interior.sum()
    error = dem.height[measured] - plane(x[measured], y[measured])
    assert np.sqrt(np.mean(error**2)) < 0.001
    assert np.median(dem.count[measured]) == pytest.approx(math.pi * 0.02**2 * 200_000 / 4, 0.2)


def test_a_cell_is_the_gaussian_weighted_mean_of_the_points_within_the_radius(cloud, dem):
    xyz, intensity, error = cloud
    for row, col in [(10, 10), (50, 71), (90, 33)]:
        near, g = _gaussians(xyz[:, :2], dem, row, col)
        w = g / error[near] ** 2
        mean = np.sum(w * xyz[near, 2]) / w.sum()
        spread = math.sqrt(np.sum(w * (xyz[near, 2] - mean) ** 2) / w.sum())
        assert dem.count[row, col] == near.sum()
        assert dem.height[row, col] == pytest.approx(mean, abs=2e-6)
        assert dem.spread[row, col] == pytest.approx(spread, abs=2e-6)
        assert dem.ortho[row, col] == pytest.approx(np.sum(w * intensity[near]) / w.sum(), 1e-5)
        # points on the plane agree far better than their bands: the mean's standard error
        standard_error = math.sqrt(np.sum(g * w)) / w.sum()
        assert dem.height_sigma[row, col] == pytest.approx(standard_error, rel=1e-5)


def test_a_cells_sigma_is_its_points_band_over_the_root_of_their_effective_count(noisy):
    xyz, dem = noisy
    ratios = []
    for row, col in np.random.default_rng(31).integers(0, 101, (60, 2)):
        _, g = _gaussians(xyz[:, :2], dem, row, col)
        n_eff = g.sum() ** 2 / np.sum(g**2)
        ratios.append(dem.height_sigma[row, col] / (0.01 / math.sqrt(n_eff)))
    # it is that, to float32, in half the cells (measured 30 of 60); where the points
    # scatter more than their bands expect it is scaled up (measured at most 1.23 times for
    # chi^2 over some 57 points), never down
    ratios = np.asarray(ratios)
    assert np.mean(np.abs(ratios - 1) < 1e-5) >= 0.4
    assert ratios.min() > 1 - 1e-5 and ratios.max() < 1.4
    # and the sigmas are honest: the heights' errors over them have unit scatter, a little
    # less for the scaling (measured 0.963)
    assert np.std(dem.height / dem.height_sigma) == pytest.approx(0.965, abs=0.03)


def test_points_that_disagree_beyond_their_bands_widen_the_sigma():
    rng = np.random.default_rng(37)
    xy = rng.uniform(-0.2, 0.2, (20_000, 2))
    z = np.where(rng.random(len(xy)) < 0.5, 0.0, 0.01)  # two frames 1 cm apart, 0.5 mm bands
    bands = np.full(len(xy), 0.0005)
    unfloored = DemConfig(half_extent_m=0.2, min_sigma_m=0.0)
    dem = grid_dem(np.column_stack([xy, z]), None, unfloored, bands)
    # uniform points' N_eff: the Gaussian's (3/4 / ln 4)^2 / (15/32 / ln 4) times the count
    n_eff = 0.866 * dem.count[5:-5, 5:-5]
    # a cell's sigma is then its heights' scatter over the root of its count (measured 1.001
    # times it), 0.43 mm, not its bands' 0.043 mm
    expected = dem.spread[5:-5, 5:-5] / np.sqrt(n_eff - 1)
    assert np.median(dem.height_sigma[5:-5, 5:-5] / expected) == pytest.approx(1.0, abs=0.03)
    assert np.median(dem.height_sigma) > 8 * 0.0005 / np.sqrt(np.median(n_eff))
    agreeing = grid_dem(np.column_stack([xy, 0 * z]), None, DemConfig(half_extent_m=0.2), bands)
    assert np.nanmin(agreeing.height_sigma) == pytest.approx(DemConfig().min_sigma_m)  # floored


def test_flat_noisy_ground_is_never_a_hazard_and_its_noise_is_rough_without_the_bands(noisy):
    _, dem = noisy
    # its cells' sigma is some 1.4 mm, so its footprints' wheel-averaged heights read as
    # 2.9 mm rough (the median)
    maps = hazard_maps(dem, HazardConfig(max_roughness_m=0.0015))
    judged = np.isfinite(maps.slope_deg)
    assert judged.sum() > 9000 and not (maps.traversability == HAZARD).any()
    unbanded = hazard_maps(dem, HazardConfig(max_roughness_m=0.0015, band_k=0))  # as before
    assert np.mean(unbanded.traversability[judged] == HAZARD) > 0.99
    assert (unbanded.reasons[unbanded.traversability == HAZARD] == ROUGH).all()
    assert (hazard_maps(dem).traversability[judged] == SAFE).all()


def test_a_band_along_a_ray_is_projected_onto_the_grounds_height():
    centre = np.array([[0.0, 0.0, 0.3]])  # a camera 0.3 m up
    level = np.array([[2.0, 0.0, 0.0], [0.4, 0.0, 0.0]])
    up = np.tile([0.0, 0.0, 1.0], (2, 1))
    band = vertical_band(level, np.full(2, 0.01), centre, up)
    np.testing.assert_allclose(band, 0.01 * 0.3 / np.hypot([2.0, 0.4], 0.3))  # the ray's dz
    # ground rising 20 degrees away from the camera faces it: (n . d) / n_z = |d_z - tan 20 d_x|
    rising = np.array([[-np.sin(np.radians(20)), 0.0, np.cos(np.radians(20))]])
    ray = (level[:1] - centre) / np.linalg.norm(level[:1] - centre)
    facing = abs(ray[0, 2] - np.tan(np.radians(20)) * ray[0, 0])
    assert vertical_band(level[:1], [0.01], centre, rising) == pytest.approx(0.01 * facing)
    assert facing / abs(ray[0, 2]) == pytest.approx(3.43, abs=0.01)  # level ground's share
    grazing = vertical_band(np.array([[5.0, 0.0, 0.3]]), [0.01], centre, up[:1])
    assert grazing == pytest.approx(0.001)  # a ray along the ground: a tenth of its band
    face = np.array([[-1.0, 0.0, 0.0]])  # a face toward the camera: n_z taken as 0.5
    assert vertical_band(level[:1], [0.01], centre, face) == pytest.approx(0.02 * ray[0, 0])


def test_a_three_cell_hole_is_filled_and_a_thirty_cell_hole_is_not(dem):
    row, col = dem.cell_of(*SMALL_HOLE)
    around = (slice(row - 2, row + 3), slice(col - 2, col + 3))
    assert dem.filled[around].sum() == 9 and dem.filled[row - 1 : row + 2, col - 1 : col + 2].all()
    assert (dem.count[dem.filled] == 0).all() and np.isnan(dem.spread[dem.filled]).all()
    rim = np.zeros_like(dem.filled)
    rim[row - 2 : row + 3, col - 2 : col + 3] = True
    rim[row - 2 : row + 3 : 4, col - 2 : col + 3 : 4] = False  # corners touch no hole cell
    rim &= ~dem.filled
    assert (dem.height_sigma[dem.filled] == dem.height_sigma[rim].max()).all()
    x, y = dem.xy_of(row, col)
    assert dem.height[row, col] == pytest.approx(plane(x, y), abs=5e-4)
    assert np.isfinite(dem.ortho[row, col])
    row, col = dem.cell_of(*BIG_HOLE)
    unknown = np.isnan(dem.height[row - 15 : row + 16, col - 15 : col + 16])
    assert unknown.all() and not dem.filled[row - 15 : row + 16, col - 15 : col + 16].any()
    assert dem.filled.sum() == 9


def test_the_grid_is_north_up_and_cells_map_to_their_centres(dem):
    assert dem.shape == (101, 101) and (dem.x0, dem.y0) == pytest.approx((-1.0, 1.0))
    assert dem.xy_of(0, 0) == pytest.approx((dem.x0, dem.y0))
    assert dem.xy_of(100, 100) == pytest.approx((1.0, -1.0))
    assert dem.cell_of(0.0, 0.0) == (50, 50)
    assert np.nanmean(dem.height[0]) > np.nanmean(dem.height[-1])  # row 0 is the largest y
    assert np.nanmean(dem.height[:, -1]) > np.nanmean(dem.height[:, 0])  # last col, largest x
    rows, cols = np.indices(dem.shape)
    back = dem.cell_of(*dem.xy_of(rows, cols))
    assert (back[0] == rows).all() and (back[1] == cols).all()
    jittered = dem.cell_of(*(np.array(dem.xy_of(7, 9)) + 0.009))
    assert jittered == (7, 9)


def test_without_an_extent_the_grid_spans_the_cloud_at_multiples_of_the_cell():
    xyz = np.array([[0.013, -0.2, 1.0], [0.5, 0.325, 1.0], [0.2, 0.0, 1.2]])
    dem = grid_dem(xyz, conf=DemConfig(half_extent_m=None, max_hole_cells=0))
    assert (dem.x0, dem.y0) == pytest.approx((0.02, 0.32))
    assert dem.shape == (27, 25)
    assert np.isfinite(dem.height).sum() == dem.count.astype(bool).sum() <= 3 * 9
    assert np.isnan(dem.ortho).all() and np.isnan(dem.height_sigma).all()  # no bands given


def test_hillshade_lights_slopes_facing_the_sun(dem):
    shade = hillshade(dem, azimuth_deg=315.0, altitude_deg=45.0)
    # the plane rises to the north-east, away from a north-west sun: n.l by hand
    normal = np.array([-0.1, -0.05, 1.0]) / math.sqrt(1 + 0.1**2 + 0.05**2)
    light = np.array([-0.5, 0.5, math.sqrt(0.5)])  # azimuth 315, altitude 45
    assert np.nanmedian(shade) == pytest.approx(normal @ light, abs=0.01)
    assert np.isnan(shade[dem.cell_of(*BIG_HOLE)])


def test_the_renderings_are_images_of_the_grid(dem):
    shade = hillshade_image(dem)
    assert shade.shape == (101, 101, 3)
    row, col = dem.cell_of(*BIG_HOLE)
    assert tuple(shade[row, col]) == UNKNOWN_BGR
    assert abs(int(shade[50, 50, 0]) - 255 * np.nanmedian(hillshade(dem))) <= 2
    ortho = ortho_image(dem)
    assert ortho.shape == (101, 101, 3) and tuple(ortho[row, col]) == UNKNOWN_BGR
    assert abs(int(ortho[50, 50, 1]) - 255 * dem.ortho[50, 50]) <= 1
    heights = height_image(dem, size_px=(640, 480))
    assert heights.shape == (480, 640, 3) and heights.std() > 10
    sigmas = height_sigma_image(dem, size_px=(640, 480))
    assert sigmas.shape == (480, 640, 3) and sigmas.std() > 10
