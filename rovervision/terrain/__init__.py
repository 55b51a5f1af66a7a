"""A site's terrain from its fused point cloud: a DEM gridded as ASP's point2dem grids one,
with each cell's height sigma, hazard maps for a Pragyan-size rover that heed those sigmas,
GeoTIFF files in the site frame and renderings (BGR images).

numpy and OpenCV only at import; rasterio (the optional `site` extra) is imported by the
GeoTIFF functions when they run.
"""

from rovervision.terrain.dem import Dem, DemConfig, grid_dem, vertical_band
from rovervision.terrain.geotiff import (
    RasterGrid,
    geotiff_bytes,
    read_geotiff,
    site_frame,
    site_geotiffs,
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
    hazard_image,
    height_image,
    height_sigma_image,
    hillshade,
    hillshade_image,
    ortho_image,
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
    "geotiff_bytes",
    "grid_dem",
    "hazard_image",
    "hazard_maps",
    "height_image",
    "height_sigma_image",
    "hillshade",
    "hillshade_image",
    "ortho_image",
    "read_geotiff",
    "site_frame",
    "site_geotiffs",
    "vertical_band",
]
