"""Terrain layers as GeoTIFF in the site frame, made and read back with rasterio."""

from __future__ import annotations

import numpy as np
import pytest
import rasterio

from rovervision.terrain import (
    SAFE,
    DemConfig,
    geotiff_bytes,
    grid_dem,
    hazard_maps,
    read_geotiff,
    site_frame,
    site_geotiffs,
)

SITE = "B12-20230823T031500"


@pytest.fixture(scope="module")
def dem():
    """A 1.2 x 0.8 m patch of a gentle slope off the origin with 3 mm of noise (the points'
    bands), one corner left unknown."""
    rng = np.random.default_rng(2)
    xy = rng.uniform((1.0, -0.6), (2.2, 0.2), (60_000, 2))
    xy = xy[(xy[:, 0] < 2.0) | (xy[:, 1] > -0.4)]
    xyz = np.column_stack([xy, 0.03 * xy[:, 0] + 1.0 + rng.normal(0, 0.003, len(xy))])
    intensity, bands = rng.uniform(0, 1, len(xyz)), np.full(len(xyz), 0.003)
    return grid_dem(xyz, intensity, DemConfig(half_extent_m=None), bands)


def test_layers_transform_frame_and_nodata_survive_the_round_trip(dem, tmp_path):
    layers = {"height_m": dem.height, "spread_m": dem.spread, "ortho": dem.ortho}
    path = tmp_path / "dem.tif"
    path.write_bytes(geotiff_bytes(layers, dem, site_frame(SITE), tags={"SITE": SITE}))
    read, grid, frame = read_geotiff(path)
    assert list(read) == list(layers) and frame == site_frame(SITE)
    for name, values in layers.items():
        assert read[name].dtype == np.float32
        np.testing.assert_array_equal(read[name], values)  # NaN where NaN
    assert np.isnan(read["height_m"]).any()
    assert (grid.x0, grid.y0, grid.cell_m) == pytest.approx((dem.x0, dem.y0, dem.cell_m))
    assert (grid.rows, grid.cols) == dem.shape and grid.tags["SITE"] == SITE
    with rasterio.open(path) as src:
        assert src.count == 3 and src.descriptions == ("height_m", "spread_m", "ortho")
        assert src.xy(0, 0) == pytest.approx((dem.x0, dem.y0))  # the centre of cell (0, 0)
        last = dem.shape[0] - 1, dem.shape[1] - 1
        assert src.xy(*last) == pytest.approx(dem.xy_of(*last))
        assert src.bounds.left == pytest.approx(dem.x0 - dem.cell_m / 2)
        assert src.bounds.top == pytest.approx(dem.y0 + dem.cell_m / 2)
        assert np.isnan(src.nodata) and src.dtypes == ("float32",) * 3
        wkt = src.crs.to_wkt()
        assert "rover-vision site " + SITE in wkt and "metre" in wkt and not src.crs.is_geographic
        tags = src.tags()
        assert tags["FRAME"] == site_frame(SITE) and float(tags["CELL_M"]) == dem.cell_m
        assert "point2dem" in tags["HOW_MADE"]


def test_a_site_writes_its_measurements_and_bands_as_float32_and_its_classes_as_uint8(
    dem, tmp_path
):
    maps = hazard_maps(dem)
    measured, classes = tmp_path / "terrain.tif", tmp_path / "classes.tif"
    for path, data in zip((measured, classes), site_geotiffs(SITE, dem, maps)):
        path.write_bytes(data)
    values, _, _ = read_geotiff(measured)
    assert list(values) == [
        "height_m",
        "spread_m",
        "ortho",
        "count",
        "slope_deg",
        "step_m",
        "roughness_m",
        "height_sigma_m",
        "slope_band_deg",
        "step_band_m",
        "roughness_band_m",
    ]
    np.testing.assert_array_equal(values["count"], dem.count)
    np.testing.assert_array_equal(values["slope_deg"], maps.slope_deg)
    layers = {
        "height_sigma_m": dem.height_sigma,
        "slope_band_deg": maps.slope_band_deg,
        "step_band_m": maps.step_band_m,
        "roughness_band_m": maps.roughness_band_m,
    }
    for name, band in layers.items():
        np.testing.assert_array_equal(values[name], band)  # NaN where NaN
        assert np.isfinite(band).sum() > 1000 and np.isnan(band).any()
    codes, grid, frame = read_geotiff(classes)
    assert list(codes) == ["filled", "traversability", "reasons"]
    assert all(band.dtype == np.uint8 for band in codes.values())
    np.testing.assert_array_equal(codes["traversability"], maps.traversability)
    np.testing.assert_array_equal(codes["filled"].astype(bool), dem.filled)
    assert grid.tags["SITE_ID"] == SITE and frame == site_frame(SITE)
    assert (maps.traversability == SAFE).sum() > 1000  # the bands let the 3 mm noise pass
    with rasterio.open(classes) as src:
        assert src.nodata is None  # 0 is "unknown" among the codes
