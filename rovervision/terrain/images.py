"""Renderings of a site's DEM and hazard maps as BGR images (arrays, as
`rovervision.fuse.views` renders the cloud: the export encodes them as PNG files, the report
puts them in its page), north up (row 0, the largest y, at the top), one pixel per cell except
the colour-barred height maps; nothing is displayed.

Cells with nothing known are drawn in one neutral slate grey in every rendering, a colour no
shading, intensity or hazard class takes.
"""

from __future__ import annotations

import math

import cv2
import numpy as np

from rovervision.terrain.dem import Dem
from rovervision.terrain.hazards import ROUGH, SAFE, SLOPE, STEP, UNKNOWN, HazardMaps

UNKNOWN_BGR = (144, 128, 112)  # slate grey
SAFE_BGR = (0, 200, 0)
REASON_BGR = {  # hazards, in reds by the test that failed
    SLOPE: (0, 140, 255),  # orange
    STEP: (0, 0, 230),  # red
    ROUGH: (170, 0, 230),  # crimson-magenta
}
SEVERAL_BGR = (0, 0, 130)  # dark red: more than one test failed
OVERLAY_OPACITY = 0.55  # hazard colours over the hillshade
LEGEND_HEIGHT_PX = 56
LEGEND_MIN_WIDTH_PX = 440
_FONT = cv2.FONT_HERSHEY_SIMPLEX


def hillshade(dem: Dem, azimuth_deg: float = 315.0, altitude_deg: float = 45.0) -> np.ndarray:
    """Lambertian shade 0-1 of the DEM lit from `azimuth_deg` (clockwise from +y, north) at
    `altitude_deg` above the horizon; NaN where a height or a neighbour's is unknown."""
    d_row, d_col = np.gradient(dem.height.astype(np.float64), dem.cell_m)
    dz_dx, dz_dy = d_col, -d_row  # rows run south
    az, alt = math.radians(azimuth_deg), math.radians(altitude_deg)
    light = (math.sin(az) * math.cos(alt), math.cos(az) * math.cos(alt), math.sin(alt))
    lit = (-dz_dx * light[0] - dz_dy * light[1] + light[2]) / np.sqrt(1 + dz_dx**2 + dz_dy**2)
    return np.clip(lit, 0.0, 1.0).astype(np.float32)


def _grey_bgr(values: np.ndarray) -> np.ndarray:
    """0-1 values as a BGR grey image, unknown (NaN) cells slate grey."""
    grey = np.clip(np.nan_to_num(values) * 255.0 + 0.5, 0, 255).astype(np.uint8)
    image = cv2.cvtColor(grey, cv2.COLOR_GRAY2BGR)
    image[~np.isfinite(values)] = UNKNOWN_BGR
    return image


def hillshade_image(dem: Dem, azimuth_deg: float = 315.0, altitude_deg: float = 45.0) -> np.ndarray:
    """The DEM's hillshade, one pixel per cell."""
    return _grey_bgr(hillshade(dem, azimuth_deg, altitude_deg))


def ortho_image(dem: Dem) -> np.ndarray:
    """The orthoimage (intensity 0-1 as grey), one pixel per cell."""
    return _grey_bgr(dem.ortho)


def _hazard_colours(hazards: HazardMaps) -> np.ndarray:
    """BGR class colour of each judged cell."""
    colours = np.empty(hazards.traversability.shape + (3,), np.uint8)
    colours[...] = SEVERAL_BGR
    colours[hazards.traversability == SAFE] = SAFE_BGR
    for reason, bgr in REASON_BGR.items():
        colours[hazards.reasons == reason] = bgr
    return colours


def _scale_bar_m(width_m: float) -> float:
    """The longest 1-2-5 length no more than a quarter of the map's width."""
    for exponent in range(3, -4, -1):
        for mantissa in (5, 2, 1):
            length = mantissa * 10.0**exponent
            if length <= width_m / 4:
                return length
    return width_m / 4


def _legend(width: int, map_cols: int, cell_m: float) -> np.ndarray:
    """A white strip `width` pixels wide with the class swatches, a scale bar for a map of
    `map_cols` cells and the map's orientation."""
    strip = np.full((LEGEND_HEIGHT_PX, width, 3), 255, np.uint8)
    entries = [("safe", SAFE_BGR), ("slope", REASON_BGR[SLOPE]), ("step", REASON_BGR[STEP])]
    entries += [("rough", REASON_BGR[ROUGH]), ("several", SEVERAL_BGR)]
    entries += [("unknown", UNKNOWN_BGR)]
    for i, (label, bgr) in enumerate(entries):
        x = 6 + 72 * i
        cv2.rectangle(strip, (x, 8), (x + 12, 20), bgr, cv2.FILLED)
        cv2.putText(strip, label, (x + 16, 19), _FONT, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
    bar_m = _scale_bar_m(map_cols * cell_m)
    bar_px = max(1, round(bar_m / cell_m))
    cv2.rectangle(strip, (6, 34), (6 + bar_px, 40), (0, 0, 0), cv2.FILLED)
    label = f"{bar_m:g} m" + "    north up: row 0 is the largest site y"
    cv2.putText(strip, label, (12 + bar_px, 44), _FONT, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
    return strip


def hazard_image(hazards: HazardMaps, dem: Dem) -> np.ndarray:
    """The hazard classes over the hillshade (one pixel per cell) with a legend strip below:
    safe green, hazards in reds by the failed test, unknown grey, a scale bar, north up."""
    shade = np.nan_to_num(hillshade(dem), nan=0.5)[..., None] * 255.0
    colours = _hazard_colours(hazards).astype(np.float32)
    blend = OVERLAY_OPACITY * colours + (1.0 - OVERLAY_OPACITY) * shade
    blend[hazards.traversability == UNKNOWN] = UNKNOWN_BGR
    rows, cols = hazards.traversability.shape
    width = max(cols, LEGEND_MIN_WIDTH_PX)
    image = np.full((rows + LEGEND_HEIGHT_PX, width, 3), 255, np.uint8)
    image[:rows, :cols] = np.clip(blend + 0.5, 0, 255).astype(np.uint8)
    image[rows:] = _legend(width, cols, dem.cell_m)
    return image


def height_image(dem: Dem, size_px: tuple[int, int] = (800, 640)) -> np.ndarray:
    """The heights colour-mapped (viridis) with a colour bar and site-frame axes in metres,
    `size_px` (width, height) pixels."""
    return _mapped_image(dem.height, dem, "viridis", "height (m)", size_px)


def height_sigma_image(dem: Dem, size_px: tuple[int, int] = (800, 640)) -> np.ndarray:
    """The heights' one-sigma bands in millimetres, colour-mapped (magma) as `height_image`;
    the scale stops at the 99th percentile, so that a few far cells do not wash out the rest."""
    values = dem.height_sigma * 1000.0
    known = values[np.isfinite(values)]
    top = float(np.percentile(known, 99)) if known.size else None
    return _mapped_image(values, dem, "magma", "height sigma (mm)", size_px, top)


def _mapped_image(
    values: np.ndarray,
    dem: Dem,
    cmap: str,
    label: str,
    size_px: tuple[int, int],
    vmax: float | None = None,
) -> np.ndarray:
    """`values` on the DEM's grid colour-mapped (up to `vmax` if given) with a colour bar
    `label`led, unknown slate."""
    # imported here: matplotlib is slow to import and only these renderings use it
    from matplotlib import colormaps
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    dpi = 100
    figure = Figure(figsize=(size_px[0] / dpi, size_px[1] / dpi), dpi=dpi)
    canvas = FigureCanvasAgg(figure)
    axes = figure.add_subplot()
    rows, cols = dem.shape
    half = dem.cell_m / 2
    extent = (
        dem.x0 - half,
        dem.x0 + (cols - 1) * dem.cell_m + half,
        dem.y0 - (rows - 1) * dem.cell_m - half,
        dem.y0 + half,
    )
    slate = tuple(c / 255 for c in reversed(UNKNOWN_BGR))
    shown = axes.imshow(
        np.ma.masked_invalid(values),
        extent=extent,
        origin="upper",
        cmap=colormaps[cmap].with_extremes(bad=slate),
        vmax=vmax,
        interpolation="nearest",
    )
    figure.colorbar(shown, ax=axes, label=label)
    axes.set_xlabel("site x (m)")
    axes.set_ylabel("site y (m), north up")
    axes.set_aspect("equal")
    canvas.draw()
    return cv2.cvtColor(np.asarray(canvas.buffer_rgba()), cv2.COLOR_RGBA2BGR)
