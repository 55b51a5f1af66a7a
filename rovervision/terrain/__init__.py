"""A site's terrain from its fused point cloud: a DEM gridded as ASP's point2dem grids one,
with each cell's height sigma, hazard maps for a Pragyan-size rover that heed those sigmas,
GeoTIFF files in the site frame and PNG renderings.

numpy and OpenCV only at import; rasterio (the optional `site` extra) is imported by the
GeoTIFF functions when they run.
"""

from rovervision.terrain.dem import Dem, DemConfig, grid_dem, vertical_band
from rovervision.terrain.geotiff import (
    RasterGrid,
    read_geotiff,
    site_frame,
    write_geotiff,
    write_site_terrain,
)
from rovervision.terrain.hazards import (
    HAZARD,
    ROUGH,
    SAFE,
    SLOPE,
    STEP,
    UNKNOWN,
    HazardConfig,
    HazardMaps,
    hazard_maps,
)
from rovervision.terrain.images import (
    hazard_png,
    height_png,
    height_sigma_png,
    hillshade,
    hillshade_png,
    ortho_png,
)

__all__ = [
    "HAZARD",
    "ROUGH",
    "SAFE",
    "SLOPE",
    "STEP",
    "UNKNOWN",
    "Dem",
    "DemConfig",
    "HazardConfig",
    "HazardMaps",
    "RasterGrid",
    "grid_dem",
    "hazard_maps",
    "hazard_png",
    "height_png",
    "height_sigma_png",
    "hillshade",
    "hillshade_png",
    "ortho_png",
    "read_geotiff",
    "site_frame",
    "vertical_band",
    "write_geotiff",
    "write_site_terrain",
]
