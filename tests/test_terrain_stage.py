"""The terrain stage's layers in the store: a site's DEM, hazard maps and their bands written
and read back, and the artifacts of stage version 1, which lack the bands, still read."""

from __future__ import annotations

import numpy as np
import pyarrow as pa
import pytest

from roverpipeline.schemas import TERRAIN
from roverpipeline.storage import open_store
from roverpipeline.tasks.readers import ADDED_LAYERS, read_terrain
from roverpipeline.tasks.terrain import TerrainConfig, _layer_rows, site_terrain
from rovervision.fuse import SiteCloud
from rovervision.terrain import DemConfig

SITE = "B12-20230823T031500"


@pytest.fixture(scope="module")
def terrain():
    """A 1 x 1 m patch of level ground seen from 1 m up, 2 mm of noise and bands, on a
    1.2 x 1.2 m grid."""
    rng = np.random.default_rng(41)
    xy = rng.uniform(-0.5, 0.5, (40_000, 2))
    n = len(xy)
    cloud = SiteCloud(
        xyz=np.column_stack([xy, rng.normal(0.0, 0.002, n)]),
        intensity=rng.uniform(0, 1, n),
        frame=np.zeros(n),
        source=np.zeros(n),
        error_m=np.full(n, 0.002),
        normals=np.tile([0.0, 0.0, 1.0], (n, 1)),
    )
    centres = np.array([[0.0, 0.0, 1.0]])
    return site_terrain(cloud, centres, TerrainConfig(dem=DemConfig(half_extent_m=0.6)))


def _written(tmp_path, rows: list[dict], stage_version: int):
    store = open_store(str(tmp_path / "store"))
    with store.writer("terrain", TERRAIN, stage_version=stage_version, params={}) as out:
        out.write(pa.Table.from_pylist(rows, schema=TERRAIN.schema))
    return read_terrain(store, out.ref)[SITE]


def test_the_layers_and_their_bands_read_back_as_written(terrain, tmp_path):
    dem, hazards = terrain
    assert np.isfinite(dem.height_sigma).sum() == np.isfinite(dem.height).sum() > 2500
    assert np.isfinite(hazards.roughness_band_m).any()
    read_dem, read_hazards = _written(tmp_path, _layer_rows(SITE, dem, hazards), 2)
    for name in ("height", "height_sigma", "count", "spread", "ortho", "filled"):
        np.testing.assert_array_equal(getattr(read_dem, name), getattr(dem, name))
    for name in ("slope_deg", "traversability", "slope_band_deg", "step_band_m"):
        np.testing.assert_array_equal(getattr(read_hazards, name), getattr(hazards, name))
    np.testing.assert_array_equal(read_hazards.roughness_band_m, hazards.roughness_band_m)


def test_an_artifact_of_stage_version_1_reads_with_its_bands_unknown(terrain, tmp_path):
    dem, hazards = terrain
    rows = [r for r in _layer_rows(SITE, dem, hazards) if r["layer"] not in ADDED_LAYERS]
    read_dem, read_hazards = _written(tmp_path, rows, 1)
    np.testing.assert_array_equal(read_dem.height, dem.height)
    np.testing.assert_array_equal(read_hazards.traversability, hazards.traversability)
    assert np.isnan(read_dem.height_sigma).all() and read_dem.height_sigma.shape == dem.shape
    for name in ("slope_band_deg", "step_band_m", "roughness_band_m"):
        assert np.isnan(getattr(read_hazards, name)).all()
