"""A monocular map made metric: scale and shift in inverse depth, fitted robustly per frame.

Monocular networks give depth up to an unknown scale and shift of its inverse. The pipeline
already knows metric ranges at some pixels (the objects' matched keypoints, triangulated by
CAHV, and confident stereo pixels), so each frame's map is fitted to those: RANSAC over
pairs of points, then least squares on the inliers. The fit is in inverse depth along the
camera axis (what a network sees), and the result is turned back into range along each
pixel's own ray. A frame whose fit leaves too few points or large residuals is flagged, not
used.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from rovervision.camera import CameraModel
from rovervision.depth.maps import RangeMap
from rovervision.depth.sky import sky_mask


@dataclass(frozen=True)
class AlignConfig:
    """The robust fit (all enter the depth stage's key)."""

    max_points: int = 20000  # anchors drawn at most, evenly
    iterations: int = 200  # RANSAC draws of two points
    inlier_residual: float = 0.03  # relative residual in inverse depth of an inlier
    min_points: int = 50  # fewer anchors: no fit
    max_median_residual: float = 0.05  # a fit whose inliers miss by more is flagged
    # a fit that explains less of its anchors is flagged: a map with no consensus (noise, the
    # wrong frame) explains a few; a real frame's map, off by more than the inliers' 3 % on
    # much of the ground, still explains a third of them
    min_inlier_share: float = 0.25
    max_spread: float = 0.1  # a fit whose anchors miss by more (robust sigma) is flagged
    max_extrapolation: float = 1.5  # no range beyond this many times the farthest inlier's
    seed: int = 0


@dataclass(frozen=True)
class Alignment:
    """The fit of one frame: inverse depth = scale * relative + shift, and how well it held."""

    scale: float
    shift: float
    n_points: int
    n_inliers: int
    median_residual: float  # relative, in inverse depth, over the inliers
    spread: float  # robust sigma of the relative residuals over all the anchors
    ok: bool
    reason: str | None  # why it is flagged (None when ok)
    farthest_inverse: float = float("nan")  # the smallest inverse depth among the inliers


@lru_cache(maxsize=8)
def axis_cosines(model: CameraModel) -> np.ndarray:
    """Per pixel, the cosine between its ray and the camera axis (range * it = axial depth)."""
    width, height = model.image_size
    xs, ys = np.meshgrid(np.arange(width, dtype=np.float64), np.arange(height, dtype=np.float64))
    _, directions = model.unproject(np.stack([xs.ravel(), ys.ravel()], axis=1))
    return (directions @ model.unit_axis).reshape(height, width).astype(np.float32)


def fit_inverse_depth(
    relative: np.ndarray, inverse_metric: np.ndarray, conf: AlignConfig | None = None
) -> Alignment:
    """Fit inverse_metric ~ scale * relative + shift (both (N,)), robustly."""
    conf = conf or AlignConfig()
    keep = np.isfinite(relative) & np.isfinite(inverse_metric) & (inverse_metric > 0)
    x, y = relative[keep].astype(np.float64), inverse_metric[keep].astype(np.float64)
    if len(x) > conf.max_points:
        pick = np.linspace(0, len(x) - 1, conf.max_points).astype(np.int64)
        x, y = x[pick], y[pick]
    n = len(x)
    if n < conf.min_points:
        return Alignment(np.nan, np.nan, n, 0, np.nan, np.nan, False, f"{n} anchor points")
    rng = np.random.default_rng(conf.seed)
    best = np.zeros(n, bool)
    for _ in range(conf.iterations):
        i, j = rng.choice(n, 2, replace=False)
        if x[i] == x[j]:
            continue
        scale = (y[i] - y[j]) / (x[i] - x[j])
        inliers = np.abs(scale * x + (y[i] - scale * x[i]) - y) <= conf.inlier_residual * y
        if inliers.sum() > best.sum():
            best = inliers
    if best.sum() < 2:
        return Alignment(np.nan, np.nan, n, 0, np.nan, np.nan, False, "no consistent fit")
    scale, shift = np.polyfit(x[best], y[best], 1, w=1 / y[best])  # relative residuals
    residual = np.abs(scale * x + shift - y) / y
    inliers = residual <= conf.inlier_residual
    if inliers.sum() >= 2:
        scale, shift = np.polyfit(x[inliers], y[inliers], 1, w=1 / y[inliers])
        residual = np.abs(scale * x + shift - y) / y
        inliers = residual <= conf.inlier_residual
    median = float(np.median(residual[inliers])) if inliers.any() else float("nan")
    # over every anchor, not only the inliers: the map's band, which on a real frame whose
    # inliers are half its anchors is twice the inliers' own
    spread = float(1.4826 * np.median(residual))
    share = inliers.mean()
    reason = None
    if scale <= 0:
        reason = "the fit reverses depth"
    elif share < conf.min_inlier_share:
        reason = f"the fit explains {share:.0%} of {n} anchors"
    elif not median <= conf.max_median_residual:
        reason = f"median residual {median:.3f}"
    elif not spread <= conf.max_spread:
        reason = f"the anchors' spread {spread:.3f}"
    farthest = float(y[inliers].min()) if inliers.any() else float("nan")
    return Alignment(
        float(scale),
        float(shift),
        n,
        int(inliers.sum()),
        median,
        spread,
        reason is None,
        reason,
        farthest,
    )


def anchors_from_ranges(
    model: CameraModel, ranges: np.ndarray, mask: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Pixel indices (flat) and inverse axial depths of the metric ranges in `ranges` (H, W)."""
    cos = axis_cosines(model)
    valid = np.isfinite(ranges) if mask is None else (mask & np.isfinite(ranges))
    flat = np.flatnonzero(valid)
    return flat, 1.0 / (ranges.ravel()[flat] * cos.ravel()[flat])


def anchors_from_points(
    model: CameraModel, pixels: np.ndarray, ranges: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Flat pixel indices and inverse axial depths of keypoints (pixels (N, 2), ranges (N,))."""
    width, height = model.image_size
    cols = np.clip(np.rint(pixels[:, 0]).astype(np.int64), 0, width - 1)
    rows = np.clip(np.rint(pixels[:, 1]).astype(np.int64), 0, height - 1)
    flat = rows * width + cols
    return flat, 1.0 / (ranges * axis_cosines(model).ravel()[flat])


def align(
    relative: np.ndarray,
    model: CameraModel,
    anchors: tuple[np.ndarray, np.ndarray],
    source_code: int,
    image: np.ndarray,
    conf: AlignConfig | None = None,
) -> tuple[RangeMap, Alignment]:
    """The metric range map of a relative inverse-depth map (H, W) fitted to `anchors` (flat
    pixel indices, inverse axial depths); nothing where the fit is flagged or in the sky."""
    flat, inverse = anchors
    fit = fit_inverse_depth(relative.ravel()[flat], inverse, conf)
    shape = relative.shape
    if not fit.ok:
        empty = np.full(shape, np.nan, np.float32)
        return RangeMap.from_layers(empty, empty, source_code), fit
    inverse_depth = fit.scale * relative.astype(np.float64) + fit.shift
    with np.errstate(divide="ignore", invalid="ignore"):
        ranges = np.where(inverse_depth > 0, 1.0 / (inverse_depth * axis_cosines(model)), np.nan)
    # beyond the anchors the fit is an extrapolation, and near zero inverse depth a wild one
    ranges[inverse_depth < fit.farthest_inverse / (conf or AlignConfig()).max_extrapolation] = (
        np.nan
    )
    ranges[sky_mask(image)] = np.nan
    return RangeMap.from_layers(ranges, ranges * fit.spread, source_code), fit
