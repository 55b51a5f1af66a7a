"""The pictures of one reconstructed site, as image bytes for the page: the fused depth maps,
the cloud from above and from the rover, the DEM, its height sigma, its hillshade and the
hazard map.

They are the renderings the export stage writes as files (rovervision.fuse.views,
rovervision.terrain.images), and the depth quicklooks (rovervision.depth.preview), so the
report shows what a run exports.
"""

from __future__ import annotations

import numpy as np

from roverpipeline.reports import html

MAX_PX = 800  # the longest side of a site picture on the page
DEPTH_MAX_PX = 1200  # a depth quicklook is three frames wide
JPEG_QUALITY = 85


def depth_uri(image: np.ndarray, depth_map) -> str:
    """The quicklook of a fused range map (frame, range, source) as a data: URI."""
    from rovervision.depth.preview import preview

    quicklook = html.fit(preview(image, depth_map), DEPTH_MAX_PX)
    return html.image_uri(quicklook, jpeg_quality=JPEG_QUALITY)


def cloud_uris(cloud, camera=None) -> dict[str, str]:
    """The cloud from above, and through `camera` (the site's first left camera) where given."""
    from rovervision.fuse.views import camera_view, top_view

    views = {"top": html.image_uri(html.fit(top_view(cloud), MAX_PX), jpeg_quality=JPEG_QUALITY)}
    if camera is not None:
        view = html.fit(camera_view(cloud, camera), MAX_PX)
        views["rover"] = html.image_uri(view, jpeg_quality=JPEG_QUALITY)
    return views


def terrain_uris(dem, hazards) -> dict[str, str]:
    """The DEM's heights and height sigmas (with colour bars), hillshade and hazard map as
    data: URIs."""
    from rovervision.terrain import hazard_image, height_image, height_sigma_image, hillshade_image

    shade = html.fit(hillshade_image(dem), MAX_PX)
    return {
        "dem": html.image_uri(height_image(dem)),
        "sigma": html.image_uri(height_sigma_image(dem)),
        "hillshade": html.image_uri(shade, jpeg_quality=JPEG_QUALITY),
        "hazards": html.image_uri(html.fit(hazard_image(hazards, dem), MAX_PX)),
    }
