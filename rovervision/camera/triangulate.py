"""Two-ray least-squares (closest-approach midpoint) triangulation, vectorized."""

from __future__ import annotations

import numpy as np

from rovervision.camera.models import CameraModel

# 1 - cos^2 of the smallest ray angle accepted: 1e-12 is an angle of 1e-6 rad, a range
# of about 240 km on the 0.24 m NavCam baseline.
PARALLEL_TOLERANCE = 1e-12


def _rows_dot(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    return np.einsum("ij,ij->i", x, y)


def _dot(directions: np.ndarray, offsets: np.ndarray) -> np.ndarray:
    return directions @ offsets if offsets.ndim == 1 else _rows_dot(directions, offsets)


def triangulate_rays(
    origin_left: np.ndarray,
    direction_left: np.ndarray,
    origin_right: np.ndarray,
    direction_right: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """Midpoints (N, 3) of closest approach of ray pairs, and their miss distances (N,).

    Directions are unit rows (N, 3); an origin is (N, 3) or one (3,) point for all rays.
    Pairs whose rays are parallel, or meet behind either origin, are NaN.
    """
    o1, o2 = np.asarray(origin_left, dtype=np.float64), np.asarray(origin_right, dtype=np.float64)
    u1 = np.asarray(direction_left, dtype=np.float64).reshape(-1, 3)
    u2 = np.asarray(direction_right, dtype=np.float64).reshape(-1, 3)
    w = o1 - o2
    b = _rows_dot(u1, u2)
    d = _dot(u1, w)
    e = _dot(u2, w)
    denom = 1.0 - b * b
    with np.errstate(divide="ignore", invalid="ignore"):
        s = (b * e - d) / denom
        t = (e - b * d) / denom
    near_left = s[:, None] * u1
    near_left += o1
    near_right = t[:, None] * u2
    near_right += o2
    gap = near_left - near_right
    miss = np.sqrt(_rows_dot(gap, gap))
    points = near_left
    points += near_right
    points *= 0.5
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
    pl = np.asarray(px_left, dtype=np.float64).reshape(-1, 2)
    pr = np.asarray(px_right, dtype=np.float64).reshape(-1, 2)
    if len(pl) != len(pr):
        raise ValueError(f"{len(pl)} left pixels but {len(pr)} right pixels")
    return triangulate_rays(*left._unproject_rows(pl), *right._unproject_rows(pr))
