"""Stereo range: OpenCV's semi-global matching on the epipolar-aligned pair, refined to
sub-pixel by least squares, back on the left image's own pixels.

The aligned views (`linearize_pair`) hold every pixel of both images wherever the model's
optical axis lies, so a subframe or a quadrant tile of a larger sensor is matched whole.
SGBM's cost grows with width x height x disparities, and the near field needs a wide search
(about 280 px at 0.7 m on Pragyan's 0.24 m baseline at 1024 px) that the far field, a few
tens of pixels, does not. So the pair is matched twice: at half size over the whole range,
and at full size over the far range only, whose finer pixels the far field's small
disparities need; a row of the frame takes the full-size ranges where the half-size ones show
it holds nothing nearer, and the full-size matching covers only the bands of aligned rows
that those rows of ground need (a view looking down has its far field in its top rows). Both
searches stop at the scene's own nearest range, which a quarter-size matching over the whole
range finds first: a frame whose nearest ground is 5 m away (a NavCam tile looking out) is
not searched to 0.7 m. SGBM's own left-right check
(disp12MaxDiff), uniqueness test and speckle filter drop unsure matches; matches beside a
disparity jump go too, and so do specks: a few matches of noise in a smooth bright sky
(Mars's, or glare) pass every test of a match one by one but stand alone, while the small
regions of the far field lie among others (a monocular map is still aligned and corrected
on every range: `matched_map`). Each disparity is then refined by least squares over a window
(`subpixel.refine`), which removes SGBM's pull towards whole pixels and gives the disparity's
own error: the band is that error, never below `sigma_px`. Each disparity map, affine in the
image for a plane, is interpolated onto the original left pixels, and each pixel's point is
where the two aligned rays meet (in closed form: the aligned views differ only in their
centres), so its range is along its own ray.
"""

from __future__ import annotations

import math
import weakref
from dataclasses import dataclass, field
from functools import cached_property

import cv2
import numpy as np

from rovervision.camera import StereoRig, linearize_pair
from rovervision.camera.linearize import EpipolarPair, pixel_rays
from rovervision.depth.maps import NONE, STEREO, RangeMap
from rovervision.depth.sky import sky_mask
from rovervision.depth.subpixel import SubpixelConfig, refine

_FIXED_POINT = 16  # OpenCV's disparities are integers in 1/16 px
# A stereo map measuring less of its frame than this is as good as empty: a wrong rig, or a
# right image of another frame (the cross-check fails it, the depth command warns)
NEARLY_EMPTY_SHARE = 0.05


@dataclass(frozen=True)
class StereoConfig:
    """Matching parameters (all enter the depth stage's key)."""

    scale: float = 0.5  # the whole range is matched at this share of the frame's size
    min_range_m: float = 0.7  # the nearest range searched: sets that search's width
    fine_min_range_m: float | None = 6.0  # the far range matched at full size (None: not)
    # the scene's nearest range is first found by a matching at this share of the frame's
    # size over the whole range (None: not, each search goes to its own nearest range)...
    probe_scale: float | None = 0.25
    probe_margin: float = 0.8  # ...and the searches go to this share of it
    block_px: int = 5  # SGBM block at the matching resolution
    uniqueness: int = 10  # percent by which the best cost must beat the second
    lr_max_diff_px: int = 1  # left-right consistency, px at the matching resolution
    speckle_px: int = 100  # connected regions smaller than this are dropped...
    speckle_range_px: int = 2  # ...when their disparities vary by at most this
    max_gap_ratio: float = 0.03  # interpolation across larger relative range jumps is refused...
    max_gap_px: float = 0.5  # ...and across jumps of more than this (matching px)
    edge_px: int = 7  # matches within this window of a disparity jump...
    edge_ratio: float = 0.1  # ...of more than this share are dropped (SGBM fattens edges)...
    edge_min_px: float = 1.0  # ...and of more than this (a far field's few px would drop all)
    sigma_px: float = 0.25  # the least disparity error (one sigma, matching px) of the band
    # a speck is dropped: a connected region of ranges (8-neighbours) smaller than this share
    # of the frame (250 px of a 1288 x 968 tile, 210 of a 1024 x 1024 frame)...
    speck_share: float = 2e-4
    # ...with under this share of ranges in the window of this side around each of its pixels
    speck_window_px: int = 65
    speck_density: float = 0.1
    # the full-size matching's band of rows reaches this far past the rows it is used on:
    # SGBM's paths down the image, the sub-pixel window and the jump filter start afresh at
    # a band's edge, as they do at the image's
    band_margin_px: int = 32
    subpixel: SubpixelConfig = field(default_factory=SubpixelConfig)
    max_range_m: float = 80.0  # beyond this a disparity of a few px says little


class _Matching:
    """One matching of the pair: the aligned views at one size, over one range of disparity."""

    def __init__(self, stereo: StereoDepth, scale: float, min_range_m: float) -> None:
        # weak: a cycle between the two would keep a frame's grids (hundreds of MB for a real
        # frame with its own models) alive until the garbage collector's next full pass
        self.stereo = weakref.proxy(stereo)
        self.conf, self.rig = stereo.conf, stereo.rig
        self.shrink = scale
        self.min_range_m = min_range_m

    @cached_property
    def pair(self) -> EpipolarPair:
        return linearize_pair(self.rig.left, self.rig.right, scale=self.shrink)

    @property
    def focal_px(self) -> float:
        """The aligned models' horizontal focal length in matching pixels."""
        return self.pair.left.model.hs

    @cached_property
    def back(self) -> np.ndarray:
        """For each original left pixel, where it lies in the aligned left image."""
        model = self.pair.left.model
        tangents = self.stereo.aligned_tangents
        at = np.stack(
            [model.hs * tangents[:, 0] + model.hc, model.vs * tangents[:, 1] + model.vc], axis=1
        )
        width, height = self.stereo.size
        return np.nan_to_num(at, nan=-1.0).reshape(height, width, 2).astype(np.float32)

    def matcher(self, scene_nearest_m: float | None = None) -> cv2.StereoSGBM:
        """SGBM searching to this matching's nearest range, or to the scene's (a probe's)
        where that is farther: SGBM's time and buffers grow with the search."""
        nearest = self.min_range_m
        if scene_nearest_m is not None:
            nearest = max(nearest, self.conf.probe_margin * scene_nearest_m)
        # no disparity is wider than the aligned view
        width = self.pair.left.model.image_size[0]
        widest = min(self.focal_px * self.rig.baseline / nearest, width)
        block = self.conf.block_px
        return cv2.StereoSGBM.create(
            minDisparity=0,
            numDisparities=_FIXED_POINT * math.ceil(widest / _FIXED_POINT),
            blockSize=block,
            P1=8 * block * block,
            P2=32 * block * block,
            disp12MaxDiff=self.conf.lr_max_diff_px,
            uniquenessRatio=self.conf.uniqueness,
            speckleWindowSize=self.conf.speckle_px,
            speckleRange=self.conf.speckle_range_px,
            mode=cv2.STEREO_SGBM_MODE_SGBM_3WAY,
        )

    @cached_property
    def covered(self) -> tuple[np.ndarray, np.ndarray]:
        """Where each aligned view holds its original image, a block away from its edge."""
        kernel = np.ones((self.conf.block_px + 2, self.conf.block_px + 2), np.uint8)
        masks = []
        for camera, model in ((self.pair.left, self.rig.left), (self.pair.right, self.rig.right)):
            grid = camera.source_map
            width, height = model.image_size
            inside = (grid[..., 0] >= 0) & (grid[..., 1] >= 0)
            inside &= (grid[..., 0] <= width - 1) & (grid[..., 1] <= height - 1)
            masks.append(cv2.erode(inside.astype(np.uint8), kernel) > 0)
        return masks[0], masks[1]

    def rows_for(self, pixels: np.ndarray) -> slice | None:
        """The band of aligned rows that holds these original left pixels (a boolean map),
        `band_margin_px` wider each way; None where none of them is in the aligned view."""
        ys = self.back[..., 1][pixels]
        ys = ys[ys >= 0]
        if ys.size == 0:
            return None
        margin = self.conf.band_margin_px
        height = self.pair.left.model.image_size[1]
        top = max(int(np.floor(ys.min())) - margin, 0)
        # a pixel's bilinear lookup reads the row below its own
        return slice(top, min(int(np.floor(ys.max())) + 2 + margin, height))

    def _matched(
        self,
        left: np.ndarray,
        right: np.ndarray,
        scene_nearest_m: float | None,
        rows: slice = slice(None),
    ) -> tuple[list[np.ndarray], np.ndarray]:
        """The aligned images' `rows` and SGBM's disparity on the left one (matching px, NaN
        where unmatched or not seen by both cameras)."""
        matcher = self.matcher(scene_nearest_m)
        images = []
        for image, camera in ((left, self.pair.left), (right, self.pair.right)):
            image = _grey8(image)
            if self.shrink < 1:  # blur to the matching resolution before sampling it
                image = cv2.GaussianBlur(image, (0, 0), 0.5 / self.shrink)
            images.append(camera.resample(image, rows=rows))
        # SGBM leaves the first numDisparities columns unmatched; a far point there is seen
        # by both cameras, so the images are widened on the left by that much first
        pad = matcher.getNumDisparities()
        wide = [cv2.copyMakeBorder(im, 0, 0, pad, 0, cv2.BORDER_CONSTANT, value=0) for im in images]
        raw = matcher.compute(wide[0], wide[1])[:, pad:].astype(np.float32) / _FIXED_POINT
        raw[raw <= 0] = np.nan
        return images, self._seen_by_both(raw, rows)

    def nearest_m(self, left: np.ndarray, right: np.ndarray) -> float | None:
        """The nearest range matched anywhere in the pair (None: nothing matched); a false
        match errs near, which only widens the searches that use it."""
        _, raw = self._matched(left, right, None)
        if not np.isfinite(raw).any():
            return None
        return self.focal_px * self.rig.baseline / float(np.nanmax(raw))

    def disparity(
        self,
        left: np.ndarray,
        right: np.ndarray,
        scene_nearest_m: float | None = None,
        rows: slice = slice(None),
    ) -> tuple[np.ndarray, np.ndarray]:
        """Disparity and its standard error (matching px, float32) on the aligned left
        image's `rows`; NaN where unmatched."""
        images, raw = self._matched(left, right, scene_nearest_m, rows)
        kept = _drop_edges(raw, self.conf.edge_px, self.conf.edge_ratio, self.conf.edge_min_px)
        return refine(images[0], images[1], kept, self.conf.subpixel)

    def _seen_by_both(self, disparity: np.ndarray, rows: slice) -> np.ndarray:
        """Matches whose blocks lie inside both originals: a block on the edge of the black
        that surrounds an aligned view matches the other view's edge, at a false disparity."""
        left, right = (covered[rows] for covered in self.covered)
        width = disparity.shape[1]
        with np.errstate(invalid="ignore"):
            at = np.rint(np.arange(width, dtype=np.float32) - disparity)
            ok = left & (at >= 0) & (at < width)  # NaN compares false: unmatched stay out
        column = np.where(ok, at, 0).astype(np.intp)
        ok &= np.take_along_axis(right, column, axis=1)
        return np.where(ok, disparity, np.float32(np.nan)).astype(np.float32)

    def ranges(
        self,
        left: np.ndarray,
        right: np.ndarray,
        scene_nearest_m: float | None = None,
        wanted: np.ndarray | None = None,
    ) -> tuple[np.ndarray, np.ndarray]:
        """Range along each original left pixel's ray (NaN: none), and its error band; with
        `wanted` (a boolean map of the left image) only those pixels' ranges are made, from
        the band of aligned rows that holds them."""
        width, height = self.stereo.size
        lines, rows = slice(0, height), slice(None)
        ranges, band = np.full((height, width), np.nan), np.full((height, width), np.nan)
        if wanted is not None:
            rows = self.rows_for(wanted)
            if rows is None:
                return ranges, band
            held = np.flatnonzero(wanted.any(axis=1))
            lines = slice(int(held[0]), int(held[-1]) + 1)
        disparity, sigma = self.disparity(left, right, scene_nearest_m, rows)
        back = self.back[lines]
        grid = back if not rows.start else back - np.float32([0, rows.start])
        near = _interpolate(disparity, grid, self.conf.max_gap_ratio, self.conf.max_gap_px)
        if wanted is not None:
            near[~wanted[lines]] = np.nan
        sigma = cv2.remap(sigma, grid, None, cv2.INTER_NEAREST, borderValue=np.nan)
        flat = near.ravel()
        keep = np.isfinite(flat)
        at = back.reshape(-1, 2)[keep].astype(np.float64)
        points = self.pair.points(at, flat[keep].astype(np.float64))
        first = lines.start * width
        origins, directions = (rays[first : first + flat.size][keep] for rays in self.stereo.rays)
        found = np.full(flat.shape, np.nan)
        found[keep] = np.einsum("ij,ij->i", points - origins, directions)
        found = found.reshape(near.shape)
        found[(found <= 0) | (found > self.conf.max_range_m)] = np.nan
        ranges[lines] = found
        # the fit's own error, or sigma_px where that is smaller (calibration, rectification)
        sigma_px = np.fmax(sigma, self.conf.sigma_px)
        band[lines] = found**2 * sigma_px / (self.focal_px * self.rig.baseline)
        return ranges, band


class StereoDepth:
    """Range maps of the left images of one rig's pairs (the rig's grids are made once)."""

    def __init__(self, rig: StereoRig, conf: StereoConfig | None = None) -> None:
        self.rig = rig
        self.conf = conf or StereoConfig()
        if rig.left.image_size is None:
            raise ValueError("stereo depth needs the left model's image size")
        self.size = rig.left.image_size
        conf = self.conf
        self.whole = _Matching(self, conf.scale, conf.min_range_m)
        fine = conf.fine_min_range_m
        self.far = None if fine is None or conf.scale >= 1 else _Matching(self, 1.0, fine)
        probe = conf.probe_scale
        self.probe = (
            None
            if probe is None or probe >= conf.scale
            else _Matching(self, probe, conf.min_range_m)
        )

    @cached_property
    def rays(self) -> tuple[np.ndarray, np.ndarray]:
        """Each original left pixel's own ray: origins and unit directions (row-major), a
        distorted model's solved on a grid (`pixel_rays`): a real tile's own models make them
        anew for every pair."""
        return pixel_rays(self.rig.left)

    @cached_property
    def aligned_tangents(self) -> np.ndarray:
        """Each original left pixel's ray 10 m out as tangents (x / z, y / z) in the aligned
        views' frame, NaN behind it: the aligned left models of every size share that frame
        and the left centre, so a pixel's place in each is its focal lengths times these plus
        its principal point, and the rays are projected once, not once a matching."""
        model = self.whole.pair.left.model
        origins, directions = self.rays
        relative = origins + 10.0 * directions - model.center
        # one dot product a row each: an (N, 3) x (3, 2) product is split across BLAS threads
        x, y, z = (
            np.einsum("ij,j->i", relative, axis)
            for axis in (model.h_prime, model.v_prime, model.unit_axis)
        )
        with np.errstate(divide="ignore", invalid="ignore"):
            tangents = np.stack([x / z, y / z], axis=1)
        tangents[~(z > 0)] = np.nan
        return tangents

    def far_field(
        self,
        left: np.ndarray,
        right: np.ndarray,
        scene_nearest_m: float | None,
        near_ranges: np.ndarray,
        sky: np.ndarray,
    ) -> tuple[np.ndarray, np.ndarray, list[slice]]:
        """The full-size ranges (and bands) of the rows of ground in which `near_ranges`, the
        half-size matching's, hold nothing nearer than the far range's start, NaN elsewhere;
        and the bands of aligned rows matched for them (their rows, `band_margin_px` wider
        each way, runs of rows that nearly meet or whose bands overlap in one band)."""
        far = self.far
        split = far.min_range_m
        row_nearest = np.min(np.where(np.isfinite(near_ranges), near_ranges, np.inf), axis=1)
        wanted = (row_nearest >= split)[:, None] & ~sky
        bands: list[tuple[slice, np.ndarray]] = []  # (aligned rows, original rows of them)
        for lines in _row_groups(wanted.any(axis=1), 2 * self.conf.band_margin_px):
            group = np.zeros_like(wanted)
            group[lines] = wanted[lines]
            rows = far.rows_for(group)
            if rows is None:
                continue
            if bands and rows.start < bands[-1][0].stop and rows.stop > bands[-1][0].start:
                held, joined = bands.pop()
                group |= joined
                rows = slice(min(held.start, rows.start), max(held.stop, rows.stop))
            bands.append((rows, group))
        ranges = np.full(wanted.shape, np.nan)
        band = np.full(wanted.shape, np.nan)
        for _, group in bands:
            found, found_band = far.ranges(left, right, scene_nearest_m, group)
            with np.errstate(invalid="ignore"):
                take = found >= split  # NaN (outside the group too) compares false
            ranges[take], band[take] = found[take], found_band[take]
        return ranges, band, [rows for rows, _ in bands]

    def matched_map(self, left: np.ndarray, right: np.ndarray) -> RangeMap:
        """Every range the matchings keep, specks included (`range_map` is this map less its
        specks). A monocular map is aligned and corrected on these: the far field breaks into
        small regions, so where stereo is sparse they are most of its anchors, and a speck on
        textured ground is a fair one (benchmarks/README.md measures what dropping them costs)."""
        nearest = None if self.probe is None else self.probe.nearest_m(left, right)
        ranges, band = self.whole.ranges(left, right, nearest)
        sky = sky_mask(left)
        if self.far is not None:
            far, far_band, _ = self.far_field(left, right, nearest, ranges, sky)
            take = np.isfinite(far)
            ranges[take], band[take] = far[take], far_band[take]
        ranges[sky] = np.nan
        return RangeMap.from_layers(ranges, band, STEREO)

    def without_specks(self, found: RangeMap) -> RangeMap:
        """`found` less its specks: regions smaller than `speck_share` of the frame with under
        `speck_density` ranges in the `speck_window_px` window around each of their pixels."""
        conf = self.conf
        least = math.ceil(conf.speck_share * found.range_m.size)
        specks = _specks(found.valid, least, conf.speck_window_px, conf.speck_density)
        return RangeMap(
            np.where(specks, np.float32(np.nan), found.range_m),
            np.where(specks, np.float32(np.nan), found.error_m),
            np.where(specks, np.uint8(NONE), found.source),
        )

    def range_map(self, left: np.ndarray, right: np.ndarray) -> RangeMap:
        """The left image's range map from the pair (enhanced or raw grey images)."""
        return self.without_specks(self.matched_map(left, right))


def _grey8(image: np.ndarray) -> np.ndarray:
    if image.ndim == 3:
        image = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
    if image.dtype == np.uint16:
        image = (image >> 8).astype(np.uint8)
    return image


def _specks(valid: np.ndarray, least_px: int, window_px: int, density: float) -> np.ndarray:
    """The pixels of `valid`'s 8-connected regions of fewer than `least_px` pixels that stand
    alone: under `density` of the window of side `window_px` around each of their pixels is
    valid (outside the frame counts as not)."""
    _, labels, stats, _ = cv2.connectedComponentsWithStats(valid.astype(np.uint8), connectivity=8)
    small = stats[:, cv2.CC_STAT_AREA] < least_px
    small[0] = False  # the background: the pixels without a range
    candidates = small[labels]
    if not candidates.any():
        return candidates
    around = cv2.boxFilter(
        valid.astype(np.float32), -1, (window_px, window_px), borderType=cv2.BORDER_CONSTANT
    )
    densest = np.zeros(len(small), np.float32)
    np.maximum.at(densest, labels[candidates], around[candidates])
    return (small & (densest < density))[labels]


def _row_groups(rows: np.ndarray, gap: int) -> list[slice]:
    """The runs of True in `rows`, a run joined to the next where fewer than `gap` rows lie
    between them (one band of rows costs less than two that nearly meet)."""
    edges = np.flatnonzero(np.diff(np.concatenate([[0], rows.astype(np.int8), [0]])))
    groups: list[slice] = []
    for start, stop in zip(edges[::2], edges[1::2], strict=True):
        if groups and start - groups[-1].stop < gap:
            groups[-1] = slice(groups[-1].start, int(stop))
        else:
            groups.append(slice(int(start), int(stop)))
    return groups


def _drop_edges(disparity: np.ndarray, window: int, ratio: float, min_jump_px: float) -> np.ndarray:
    """The disparity without the matches near a jump: block matching gives the background
    beside an object the object's disparity, for up to a block's width."""
    measured = np.isfinite(disparity)
    kernel = np.ones((window, window), np.uint8)
    high = cv2.dilate(np.where(measured, disparity, 0).astype(np.float32), kernel)
    low = -cv2.dilate(np.where(measured, -disparity, -np.inf).astype(np.float32), kernel)
    jump = np.maximum(ratio * low, min_jump_px)
    return np.where(high - low > jump, np.nan, disparity).astype(np.float32)


def _interpolate(
    values: np.ndarray, grid: np.ndarray, max_gap_ratio: float, max_gap_px: float
) -> np.ndarray:
    """`values` (NaN: none) sampled at `grid` (x, y per pixel): bilinear where the four
    neighbours are all measured and agree within `max_gap_ratio` of the smallest or within
    `max_gap_px` (the disparity's noise, where a far field's disparities are small), else NaN
    (no points made up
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
        gap = np.maximum(max_gap_ratio * low, max_gap_px)
        ok = inside & np.isfinite(low) & np.isfinite(high) & (high - low <= gap)
    top = corners[0] * (1 - fx) + corners[1] * fx
    bottom = corners[2] * (1 - fx) + corners[3] * fx
    return np.where(ok, top * (1 - fy) + bottom * fy, np.nan).astype(np.float32)
