"""A site's terrain layers as GeoTIFF files in the site's own local frame.

The site frame is no map projection: it is stated in each file as a local engineering CRS
(WKT2 ENGCRS with metre axes; GDAL stores it in the GeoTIFF keys as a LOCAL_CS with that
name), and in full in the FRAME tag. Its east and north axes are the site frame's x and y,
not true east and north: columns run along +x and row 0 is the largest y.

A GeoTIFF's bands share one data type, so the layers go to two files: measurements in
float32 with NaN for unknown, and class layers (traversability, reasons, filled) in uint8,
where the codes stay exact, take a quarter of the space, read as categories in GIS tools,
and "unknown" is the code 0 rather than NaN. Point counts go with the measurements: float32
holds counts exactly up to 2^24. The height sigma and the hazard measures' bands follow the
layers the files held before them, which so keep their band numbers.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from rovervision.terrain.dem import Dem
from rovervision.terrain.hazards import HazardMaps

HOW_MADE = (
    "rover-vision terrain: the site's fused stereo point cloud gridded point2dem-style "
    "(Gaussian-weighted average within the search radius, bounded hole fill)"
)


def site_frame(site_id: str) -> str:
    """The text that names a site's frame in its files."""
    return (
        f"rover-vision site {site_id}: local level, z up, metres; origin at the rover origin "
        "of the site's first frame, x along its heading"
    )


def _engineering_crs_wkt(frame: str) -> str:
    """WKT2 of a 2-D Cartesian engineering CRS in metres named `frame`."""
    name = frame.replace('"', "'")
    return (
        f'ENGCRS["{name}",EDATUM["{name}"],CS[Cartesian,2],'
        'AXIS["site x",east,ORDER[1],LENGTHUNIT["metre",1]],'
        'AXIS["site y",north,ORDER[2],LENGTHUNIT["metre",1]]]'
    )


def _crs_name(wkt: str) -> str:
    """The name of a WKT CRS: its first quoted string."""
    start = wkt.find('"') + 1
    return wkt[start : wkt.find('"', start)] if start else ""


@dataclass(frozen=True)
class RasterGrid:
    """Where a file's cells lie: cell (0, 0) is centred at site-frame (x0, y0), north up."""

    x0: float
    y0: float
    cell_m: float
    rows: int
    cols: int
    crs_wkt: str
    tags: dict[str, str] = field(default_factory=dict)


def geotiff_bytes(
    layers: Mapping[str, np.ndarray],
    dem_like: Dem,
    frame: str,
    nodata: float = math.nan,
    tags: Mapping[str, str] | None = None,
) -> bytes:
    """`layers` (name -> (rows, cols)) as the bands of one GeoTIFF on `dem_like`'s grid, band
    descriptions the layer names: the file's bytes, so that one writer serves a folder and
    S3. The bands take the layers' common numpy type; floats are stored as float32, booleans
    as uint8. `nodata` is set for float layers; integer layers are written without one unless
    `nodata` is a number (their codes say what is unknown)."""
    from rasterio.crs import CRS  # the optional site extra; the vision core does not need it
    from rasterio.io import MemoryFile
    from rasterio.transform import Affine

    names = list(layers)
    bands = np.stack([np.asarray(layers[name]) for name in names])
    if bands.dtype.kind == "f":
        bands = bands.astype(np.float32)
    elif bands.dtype == bool:
        bands = bands.astype(np.uint8)
    is_float = bands.dtype.kind == "f"
    fill = nodata if is_float or not math.isnan(nodata) else None
    cell = dem_like.cell_m
    # x0, y0 are the centre of cell (0, 0); the transform addresses that cell's outer corner
    transform = Affine(cell, 0.0, dem_like.x0 - cell / 2, 0.0, -cell, dem_like.y0 + cell / 2)
    with MemoryFile() as memory:
        with memory.open(
            driver="GTiff",
            width=bands.shape[2],
            height=bands.shape[1],
            count=len(names),
            dtype=bands.dtype.name,
            crs=CRS.from_wkt(_engineering_crs_wkt(frame)),
            transform=transform,
            nodata=fill,
            compress="deflate",
            predictor=3 if is_float else 2,
            tiled=True,
            blockxsize=256,
            blockysize=256,
        ) as out:
            out.write(bands)
            out.descriptions = tuple(names)
            out.update_tags(
                **{"FRAME": frame, "CELL_M": repr(cell), "HOW_MADE": HOW_MADE, **(tags or {})}
            )
        return bytes(memory.read())


def read_geotiff(path: str | Path) -> tuple[dict[str, np.ndarray], RasterGrid, str]:
    """The layers (description -> array) of a file `geotiff_bytes` made, its grid, and the
    text of its frame."""
    import rasterio  # the optional site extra; the vision core does not need it

    with rasterio.open(path) as src:
        bands = src.read()
        names = [d or f"band{i + 1}" for i, d in enumerate(src.descriptions)]
        t = src.transform
        tags = src.tags()
        grid = RasterGrid(
            x0=t.c + t.a / 2,
            y0=t.f + t.e / 2,
            cell_m=t.a,
            rows=src.height,
            cols=src.width,
            crs_wkt=src.crs.to_wkt() if src.crs else "",
            tags=tags,
        )
    frame = tags.get("FRAME") or _crs_name(grid.crs_wkt)
    return dict(zip(names, bands)), grid, frame


def site_geotiffs(site_id: str, dem: Dem, hazards: HazardMaps | None = None) -> tuple[bytes, bytes]:
    """A site's measurement layers, then their bands (float32), and its class layers (uint8):
    the bytes of its terrain and its classes GeoTIFF."""
    frame = site_frame(site_id)
    tags = {"SITE_ID": site_id}
    measured = {
        "height_m": dem.height,
        "spread_m": dem.spread,
        "ortho": dem.ortho,
        "count": dem.count.astype(np.float32),
    }
    classes = {"filled": dem.filled}
    bands = {"height_sigma_m": dem.height_sigma}
    if hazards is not None:
        measured |= {
            "slope_deg": hazards.slope_deg,
            "step_m": hazards.step_m,
            "roughness_m": hazards.roughness_m,
        }
        bands |= {
            "slope_band_deg": hazards.slope_band_deg,
            "step_band_m": hazards.step_band_m,
            "roughness_band_m": hazards.roughness_band_m,
        }
        classes |= {"traversability": hazards.traversability, "reasons": hazards.reasons}
    measured |= bands
    return (
        geotiff_bytes(measured, dem, frame, tags=tags),
        geotiff_bytes(classes, dem, frame, tags=tags),
    )
