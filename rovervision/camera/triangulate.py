"""Two-ray least-squares (closest-approach midpoint) triangulation, vectorized."""

from __future__ import annotations

import numpy as np

from rovervision.camera.models import CameraModel

# 1 - cos^2 of the smallest ray angle accepted: 1e-12 is an angle of 1e-6 rad, a range
# of about 240 km on the 0.24 m NavCam baseline.
PARALLEL_TOLERANCE = 1e-12


def triangulate_rays(
    origin_left: np.ndarray,
    direction_left: np.ndarray,
    origin_right: np.ndarray,
    direction_right: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """Midpoints (N, 3) of closest approach of ray pairs with unit directions, and miss distances (N,).

    Pairs whose rays are parallel, or meet behind either origin, are NaN.
    """
    o1x, o1y, o1z = np.asarray(origin_left, dtype=np.float64).reshape(-1, 3).T
    u1x, u1y, u1z = np.asarray(direction_left, dtype=np.float64).reshape(-1, 3).T
    o2x, o2y, o2z = np.asarray(origin_right, dtype=np.float64).reshape(-1, 3).T
    u2x, u2y, u2z = np.asarray(direction_right, dtype=np.float64).reshape(-1, 3).T
    wx, wy, wz = o1x - o2x, o1y - o2y, o1z - o2z
    b = u1x * u2x + u1y * u2y + u1z * u2z
    d = u1x * wx + u1y * wy + u1z * wz
    e = u2x * wx + u2y * wy + u2z * wz
    denom = 1.0 - b * b
    with np.errstate(divide="ignore", invalid="ignore"):
        s = (b * e - d) / denom
        t = (e - b * d) / denom
    p1x, p1y, p1z = o1x + s * u1x, o1y + s * u1y, o1z + s * u1z
    p2x, p2y, p2z = o2x + t * u2x, o2y + t * u2y, o2z + t * u2z
    points = np.empty((len(b), 3))
    points[:, 0] = 0.5 * (p1x + p2x)
    points[:, 1] = 0.5 * (p1y + p2y)
    points[:, 2] = 0.5 * (p1z + p2z)
    gx, gy, gz = p1x - p2x, p1y - p2y, p1z - p2z
    miss = np.sqrt(gx * gx + gy * gy + gz * gz)
    invalid = ~((denom > PARALLEL_TOLERANCE) & (s > 0) & (t > 0))
    points[invalid] = np.nan
    miss[invalid] = np.nan
    return points, miss


def triangulate(
    left: CameraModel, right: CameraModel, px_left: object, px_right: object
) -> tuple[np.ndarray, np.ndarray]:
    """3D points (N, 3) seen at pixels px_left in `left` and px_right in `right`, and ray miss distances.

    Points are in the models' common frame and length unit; NaN where the rays are
    parallel, meet behind a camera, or a pixel has no ray.
    """
    origins_left, directions_left = left.unproject(np.asarray(px_left).reshape(-1, 2))
    origins_right, directions_right = right.unproject(np.asarray(px_right).reshape(-1, 2))
    return triangulate_rays(origins_left, directions_left, origins_right, directions_right)
