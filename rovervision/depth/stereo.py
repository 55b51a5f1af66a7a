"""Stereo range: OpenCV's semi-global matching on the epipolar-aligned pair, back on the left
image's own pixels.

The pair is resampled once per rig onto two aligned CAHV models (`linearize_pair`) at half
the frame's size: SGBM's cost grows with width x height x disparities, and at half size the
near field's disparity (about 250 px at 0.7 m on Pragyan's 0.24 m baseline) fits a 256 search
while the far field keeps a precision of 1/16 px at half size. SGBM's own left-right check
(disp12MaxDiff), uniqueness test and speckle filter drop unsure matches; its parabola fit
gives the sub-pixel disparity. The disparity map, which is affine in the image for a plane,
is interpolated onto the original left pixels, and each pixel's point comes from
triangulating the two aligned rays, so its range is along that pixel's own ray.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property

import cv2
import numpy as np

from rovervision.camera import StereoRig, linearize_pair
from rovervision.camera.linearize import EpipolarPair
from rovervision.camera.triangulate import triangulate_rays
from rovervision.depth.maps import STEREO, RangeMap
from rovervision.depth.sky import sky_mask

_FIXED_POINT = 16  # OpenCV's disparities are integers in 1/16 px


@dataclass(frozen=True)
class StereoConfig:
    """Matching parameters (all enter the depth stage's key)."""

    scale: float = 0.5  # the matching resolution, as a share of the frame's
    margin: float = 0.06  # the aligned views widened by this share a side (linearize_pair)
    min_range_m: float = 0.7  # the nearest range searched: sets the disparity range
    block_px: int = 5  # SGBM block at the matching resolution
    uniqueness: int = 10  # percent by which the best cost must beat the second
    lr_max_diff_px: int = 1  # left-right consistency, px at the matching resolution
    speckle_px: int = 100  # connected regions smaller than this are dropped...
    speckle_range_px: int = 2  # ...when their disparities vary by at most this
    max_gap_ratio: float = 0.03  # interpolation across larger relative range jumps is refused
    edge_px: int = 7  # matches within this window of a disparity jump...
    edge_ratio: float = 0.1  # ...of more than this share are dropped (SGBM fattens edges)
    sigma_px: float = 0.25  # disparity error (one sigma, matching px): the error band
    max_range_m: float = 80.0  # beyond this a disparity of a few px says little


class StereoDepth:
    """Range maps of the left images of one rig's pairs (the rig's grids are made once)."""

    def __init__(self, rig: StereoRig, conf: StereoConfig | None = None) -> None:
        self.rig = rig
        self.conf = conf or StereoConfig()
        size = rig.left.image_size
        if size is None:
            raise ValueError("stereo depth needs the left model's image size")
        self.size = size
        self.match_size = (
            max(16, round(size[0] * self.conf.scale)),
            max(16, round(size[1] * self.conf.scale)),
        )

    @cached_property
    def _aligned(self) -> EpipolarPair:
        return linearize_pair(
            self.rig.left, self.rig.right, image_size=self.match_size, margin=self.conf.margin
        )

    @cached_property
    def _back(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """For each original left pixel: where it lies in the aligned left image, and its own
        ray (origin, unit direction)."""
        pair = self._aligned
        width, height = self.size
        xs, ys = np.meshgrid(
            np.arange(width, dtype=np.float64), np.arange(height, dtype=np.float64)
        )
        origins, directions = self.rig.left.unproject(np.stack([xs.ravel(), ys.ravel()], axis=1))
        at = pair.left.model.project(origins + 10.0 * directions)
        grid = np.nan_to_num(at, nan=-1.0).reshape(height, width, 2).astype(np.float32)
        return grid, origins, directions

    @cached_property
    def _matcher(self) -> cv2.StereoSGBM:
        widest = self.focal_px * self.rig.baseline / self.conf.min_range_m
        disparities = _FIXED_POINT * math.ceil(widest / _FIXED_POINT)
        block = self.conf.block_px
        return cv2.StereoSGBM.create(
            minDisparity=0,
            numDisparities=disparities,
            blockSize=block,
            P1=8 * block * block,
            P2=32 * block * block,
            disp12MaxDiff=self.conf.lr_max_diff_px,
            uniquenessRatio=self.conf.uniqueness,
            speckleWindowSize=self.conf.speckle_px,
            speckleRange=self.conf.speckle_range_px,
            mode=cv2.STEREO_SGBM_MODE_SGBM_3WAY,
        )

    @property
    def focal_px(self) -> float:
        """The aligned models' horizontal focal length in matching pixels."""
        return self._aligned.left.model.hs

    def disparity(self, left: np.ndarray, right: np.ndarray) -> np.ndarray:
        """Disparity (matching px, float32) on the aligned left image; NaN where unmatched."""
        pair = self._aligned
        shrink = self.match_size[0] / self.size[0]
        images = []
        for image, camera in ((left, pair.left), (right, pair.right)):
            image = _grey8(image)
            if shrink < 1:  # blur to the matching resolution before sampling it
                sigma = 0.5 / shrink
                image = cv2.GaussianBlur(image, (0, 0), sigma)
            images.append(camera.resample(image))
        # SGBM leaves the first numDisparities columns unmatched; a far point there is seen
        # by both cameras, so the images are widened on the left by that much first
        pad = self._matcher.getNumDisparities()
        wide = [cv2.copyMakeBorder(im, 0, 0, pad, 0, cv2.BORDER_CONSTANT, value=0) for im in images]
        raw = self._matcher.compute(wide[0], wide[1])[:, pad:].astype(np.float32) / _FIXED_POINT
        raw[raw <= 0] = np.nan
        return _drop_edges(self._seen_by_both(raw), self.conf.edge_px, self.conf.edge_ratio)

    @cached_property
    def _covered(self) -> tuple[np.ndarray, np.ndarray]:
        """Where each aligned view holds its original image, a block away from its edge."""
        kernel = np.ones((self.conf.block_px + 2, self.conf.block_px + 2), np.uint8)
        masks = []
        for camera, model in (
            (self._aligned.left, self.rig.left),
            (self._aligned.right, self.rig.right),
        ):
            grid = camera.source_map
            width, height = model.image_size
            inside = (grid[..., 0] >= 0) & (grid[..., 1] >= 0)
            inside &= (grid[..., 0] <= width - 1) & (grid[..., 1] <= height - 1)
            masks.append(cv2.erode(inside.astype(np.uint8), kernel) > 0)
        return masks[0], masks[1]

    def _seen_by_both(self, disparity: np.ndarray) -> np.ndarray:
        """Matches whose blocks lie inside both originals: a block on the edge of the black
        that surrounds an aligned view matches the other view's edge, at a false disparity."""
        left, right = self._covered
        ys, xs = np.nonzero(np.isfinite(disparity) & left)
        at = np.rint(xs - disparity[ys, xs]).astype(np.int64)
        ok = (at >= 0) & (at < disparity.shape[1])
        ok[ok] = right[ys[ok], at[ok]]
        kept = np.full(disparity.shape, np.nan, np.float32)
        kept[ys[ok], xs[ok]] = disparity[ys[ok], xs[ok]]
        return kept

    def range_map(self, left: np.ndarray, right: np.ndarray) -> RangeMap:
        """The left image's range map from the pair (enhanced or raw grey images)."""
        disparity = self.disparity(left, right)
        grid, origins, directions = self._back
        near = _interpolate(disparity, grid, self.conf.max_gap_ratio)
        pair = self._aligned
        flat = near.ravel()
        keep = np.isfinite(flat)
        at = grid.reshape(-1, 2)[keep].astype(np.float64)
        o_left, d_left = pair.left.model.unproject(at)
        o_right, d_right = pair.right.model.unproject(
            at - np.stack([flat[keep], 0 * flat[keep]], 1)
        )
        points, _ = triangulate_rays(o_left, d_left, o_right, d_right)
        ranges = np.full(flat.shape, np.nan)
        along = np.einsum("ij,ij->i", points - origins[keep], directions[keep])
        ranges[keep] = along
        ranges = ranges.reshape(near.shape)
        ranges[(ranges <= 0) | (ranges > self.conf.max_range_m)] = np.nan
        ranges[sky_mask(left)] = np.nan
        sigma_range = ranges**2 * self.conf.sigma_px / (self.focal_px * self.rig.baseline)
        return RangeMap.from_layers(ranges, sigma_range, STEREO)


def _grey8(image: np.ndarray) -> np.ndarray:
    if image.ndim == 3:
        image = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
    if image.dtype == np.uint16:
        image = (image >> 8).astype(np.uint8)
    return image


def _drop_edges(disparity: np.ndarray, window: int, ratio: float) -> np.ndarray:
    """The disparity without the matches near a jump: block matching gives the background
    beside an object the object's disparity, for up to a block's width."""
    measured = np.isfinite(disparity)
    kernel = np.ones((window, window), np.uint8)
    high = cv2.dilate(np.where(measured, disparity, 0).astype(np.float32), kernel)
    low = -cv2.dilate(np.where(measured, -disparity, -np.inf).astype(np.float32), kernel)
    return np.where(high - low > ratio * low, np.nan, disparity).astype(np.float32)


def _interpolate(values: np.ndarray, grid: np.ndarray, max_gap_ratio: float) -> np.ndarray:
    """`values` (NaN: none) sampled at `grid` (x, y per pixel): bilinear where the four
    neighbours are all measured and agree within `max_gap_ratio`, else NaN (no points made up
    between a rock and the ground behind it)."""
    height, width = values.shape
    x, y = grid[..., 0], grid[..., 1]
    x0, y0 = np.floor(x).astype(np.int64), np.floor(y).astype(np.int64)
    inside = (x0 >= 0) & (y0 >= 0) & (x0 < width - 1) & (y0 < height - 1)
    x0, y0 = np.where(inside, x0, 0), np.where(inside, y0, 0)
    fx, fy = (x - x0).astype(np.float32), (y - y0).astype(np.float32)
    corners = np.stack(
        [values[y0, x0], values[y0, x0 + 1], values[y0 + 1, x0], values[y0 + 1, x0 + 1]]
    )
    with np.errstate(invalid="ignore"):
        low, high = corners.min(axis=0), corners.max(axis=0)
        ok = inside & np.isfinite(low) & np.isfinite(high) & (high - low <= max_gap_ratio * low)
    top = corners[0] * (1 - fx) + corners[1] * fx
    bottom = corners[2] * (1 - fx) + corners[3] * fx
    return np.where(ok, top * (1 - fy) + bottom * fy, np.nan).astype(np.float32)
