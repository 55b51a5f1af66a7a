"""Dense depth: stereo range against the renderer's truth, the sky, the metric alignment of a
monocular map, fusion and the scores."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest
from camera_fixtures import distorted_models, isro_rig

from roverpipeline.synth.generate import SynthOptions, generate
from rovervision.camera import StereoRig, linearize_pair, read_model
from rovervision.camera.linearize import pixel_rays
from rovervision.camera.triangulate import triangulate_rays
from rovervision.depth import MONO, NONE, STEREO, RangeMap
from rovervision.depth.align import (
    AlignConfig,
    align,
    anchors_from_points,
    anchors_from_ranges,
    fit_inverse_depth,
)
from rovervision.depth.fuse import RangeFusionConfig, fuse
from rovervision.depth.metrics import depth_scores, scale_shift_invariant
from rovervision.depth.sky import sky_mask
from rovervision.depth.stereo import StereoConfig, StereoDepth, _row_groups, _specks
from rovervision.enhance import clahe


@pytest.fixture(scope="module")
def frames(tmp_path_factory):
    """Two rendered 512x512 pairs of the Pragyan rig, enhanced, with their true ranges."""
    root = tmp_path_factory.mktemp("depth")
    generate(root, SynthOptions(sites=1, frames=2, seed=21, size=(512, 512)))
    calibration = root / "nav" / "calibration"
    rig = StereoRig(
        read_model(calibration / "ch3_nav_left_cahv.txt", units="mm"),
        read_model(calibration / "ch3_nav_right_cahv.txt", units="mm"),
    )
    out = []
    lefts = sorted(root.glob("nav/data/calibrated/*/*_ncl_*.png"))
    rights = sorted(root.glob("nav/data/calibrated/*/*_ncr_*.png"))  # each after its left
    for left, right in zip(lefts, rights, strict=True):
        images = [
            clahe(cv2.imread(str(p), cv2.IMREAD_UNCHANGED), 2.0, (8, 8)) for p in (left, right)
        ]
        with np.load(root / "truth" / "frames" / f"{left.stem}.npz") as truth:
            out.append((images[0], images[1], truth["range"]))
    return rig, out


def test_stereo_ranges_are_true_within_a_percent_where_given(frames):
    rig, pairs = frames
    stereo = StereoDepth(rig)
    for left, right, truth in pairs:
        found = stereo.range_map(left, right)
        assert found.range_m.shape == truth.shape and found.range_m.dtype == np.float32
        scores = depth_scores(found.range_m, truth, (1.0, 10.0))
        assert scores["abs_rel"] < 0.015, scores
        assert scores["completeness"] > 0.4, scores
        assert set(np.unique(found.source)) <= {NONE, STEREO}
        assert np.array_equal(found.source == STEREO, found.valid)
        near, far = (found.valid & (truth < 2)), (found.valid & (truth > 5))
        assert np.median(found.error_m[far]) > 4 * np.median(found.error_m[near])


def test_the_sky_gets_no_range(frames):
    rig, pairs = frames
    left, right, truth = pairs[0]
    sky = sky_mask(left)
    assert sky.mean() > 0.05 and np.isfinite(truth[sky]).mean() < 0.002, np.isfinite(
        truth[sky]
    ).mean()
    assert not StereoDepth(rig).range_map(left, right).valid[sky].any()


def test_dark_shadows_below_the_horizon_are_not_sky():
    image = np.full((100, 100), 120, np.uint8)
    image[:20] = 0  # sky
    image[50:70, 30:60] = 0  # a hard shadow on the ground
    sky = sky_mask(image)
    assert sky[:18].all() and not sky[50:70, 30:60].any()


def test_a_finer_matching_scale_is_no_worse(frames):
    rig, pairs = frames
    left, right, truth = pairs[0]
    coarse = depth_scores(StereoDepth(rig).range_map(left, right).range_m, truth, (1.0, 10.0))
    fine = StereoDepth(rig, StereoConfig(scale=1.0)).range_map(left, right).range_m
    assert depth_scores(fine, truth, (1.0, 10.0))["abs_rel"] <= coarse["abs_rel"] * 1.2


def test_the_aligned_pair_gives_each_disparity_its_point_in_closed_form():
    """The closed form the stereo ranges take is the two aligned rays' intersection."""
    pair = linearize_pair(*isro_rig(), scale=0.5)
    width, height = pair.left.model.image_size
    rng = np.random.default_rng(5)
    pixels = rng.uniform([0.0, 0.0], [width - 1.0, height - 1.0], (2000, 2))
    disparity = rng.uniform(0.5, 250.0, 2000)
    right = pixels - np.stack([disparity, np.zeros_like(disparity)], axis=1)
    rays = (*pair.left.model.unproject(pixels), *pair.right.model.unproject(right))
    expected, miss = triangulate_rays(*rays)
    assert np.nanmax(miss) < 1e-9  # aligned rays of one row meet
    np.testing.assert_allclose(pair.points(pixels, disparity), expected, rtol=1e-8, atol=1e-9)
    behind = pair.points(pixels[:5], -disparity[:5]) - pair.left.model.center
    assert (behind @ pair.left.model.unit_axis < 0).all()  # no point for a negative disparity


@pytest.mark.parametrize("kind", sorted(distorted_models()))
def test_rays_solved_on_a_grid_are_the_exact_rays(kind):
    model = distorted_models()[kind]
    origins, directions = pixel_rays(model)
    width, height = model.image_size
    assert directions.shape == (width * height, 3)
    pick = np.append(np.random.default_rng(0).choice(width * height, 20000, replace=False), -1)
    pixels = np.stack([pick % (width * height) % width, pick % (width * height) // width], 1)
    exact_origins, exact = model.unproject(pixels.astype(float))
    angle = np.arccos(np.clip(np.einsum("ij,ij->i", exact, directions[pick]), -1.0, 1.0))
    # measured: at most 0.0008 px (angle times the focal length) on these models; bound 2.5x
    assert angle.max() * model.hs < 0.002
    np.testing.assert_allclose(origins[pick], exact_origins, rtol=0, atol=1e-8)


def _relative_of(truth: np.ndarray, rig: StereoRig) -> np.ndarray:
    """A monocular-like map of the truth: an affine function of its inverse axial depth."""
    width, height = rig.left.image_size
    xs, ys = np.meshgrid(np.arange(width, dtype=float), np.arange(height, dtype=float))
    _, rays = rig.left.unproject(np.stack([xs.ravel(), ys.ravel()], 1))
    axial = truth * (rays @ rig.left.unit_axis).reshape(height, width)
    return (3.0 / axial + 0.2).astype(np.float32)


def test_alignment_recovers_metric_range_from_few_noisy_anchors(frames):
    rig, pairs = frames
    left, _, truth = pairs[0]
    relative = _relative_of(truth, rig)
    rng = np.random.default_rng(0)
    valid = np.flatnonzero(np.isfinite(truth) & (truth < 10))
    picked = rng.choice(valid, 400, replace=False)
    width = truth.shape[1]
    pixels = np.stack([picked % width, picked // width], 1).astype(float)
    ranges = truth.ravel()[picked] * (1 + rng.normal(0, 0.003, 400))
    ranges[:80] *= rng.uniform(1.5, 3.0, 80)  # a fifth of the anchors are wrong
    aligned, fit = align(
        relative, rig.left, anchors_from_points(rig.left, pixels, ranges), MONO, left
    )
    assert fit.ok and fit.n_points == 400 and 300 <= fit.n_inliers <= 330
    assert depth_scores(aligned.range_m, truth, (1.0, 10.0))["abs_rel"] < 0.01
    assert not aligned.valid[sky_mask(left)].any()
    assert set(np.unique(aligned.source)) <= {NONE, MONO}


def test_a_fit_without_support_is_flagged_not_used(frames):
    rig, pairs = frames
    left, _, truth = pairs[0]
    relative = _relative_of(truth, rig)
    rng = np.random.default_rng(1)
    flat = np.flatnonzero(np.isfinite(truth))[:5000]
    noise = (flat, rng.uniform(0.05, 1.0, len(flat)))  # anchors that agree with nothing
    aligned, fit = align(relative, rig.left, noise, MONO, left)
    assert not fit.ok and fit.reason and not aligned.valid.any()
    few = anchors_from_ranges(rig.left, np.where(np.isfinite(truth), truth, np.nan)[:1, :10])
    assert not fit_inverse_depth(relative.ravel()[few[0]], few[1], AlignConfig()).ok


def test_a_fit_is_kept_by_its_band_over_every_anchor_not_by_its_inliers_share():
    """A map 6 % off (one sigma) around a true line explains under 40 % of its anchors at the
    inliers' 3 %: it is kept, its band the whole spread. A map that holds for a third of its
    anchors and is 30 % off on the rest is flagged by that spread."""
    rng = np.random.default_rng(3)
    relative = rng.uniform(0.1, 1.0, 5000)
    truth = 0.8 * relative + 0.05
    fit = fit_inverse_depth(relative, truth * (1 + rng.normal(0, 0.06, 5000)), AlignConfig())
    assert fit.ok, fit.reason
    assert fit.n_inliers / fit.n_points < 0.4  # measured 0.38
    assert fit.spread == pytest.approx(0.06, rel=0.1)  # the inliers' own: 0.02
    assert fit.scale == pytest.approx(0.8, rel=0.02)
    off = np.where(rng.uniform(size=5000) < 0.35, 1.0, rng.choice([0.7, 1.3], 5000))
    fit = fit_inverse_depth(relative, truth * off, AlignConfig())
    assert not fit.ok and "spread" in fit.reason


def test_fusion_keeps_sure_stereo_and_fills_the_rest_from_mono():
    shape = (4, 4)
    stereo_range = np.full(shape, np.nan, np.float32)
    stereo_range[0] = 5.0
    stereo_error = np.full(shape, 0.01, np.float32)
    stereo_error[0, 0] = 1.0  # unsure: the mono value wins there
    stereo = RangeMap.from_layers(stereo_range, stereo_error, STEREO)
    mono_range = np.full(shape, 5.0, np.float32)
    mono_range[3, 3] = np.nan
    mono = RangeMap.from_layers(mono_range, np.full(shape, 0.3), MONO)
    fused = fuse(stereo, mono, RangeFusionConfig(shrink=1))
    assert fused.source[0, 1] == STEREO and fused.range_m[0, 1] == 5.0
    assert fused.source[0, 0] == MONO and fused.range_m[0, 0] == pytest.approx(5.0)
    assert fused.source[2, 2] == MONO and fused.source[3, 3] == NONE
    assert not np.isfinite(fused.range_m[3, 3])
    assert fuse(stereo, None) is stereo


def test_fusion_corrects_on_its_anchors_and_takes_only_the_stereo_it_is_given():
    """The stereo map without its specks is the one the fused map takes from; the map with
    them (`anchors`) is the one the monocular map is corrected on."""
    shape = (64, 64)
    mono = RangeMap.from_layers(np.full(shape, 4.4, np.float32), np.full(shape, 0.44), MONO)
    speck = np.zeros(shape, bool)
    speck[26:38, 26:38] = True
    matched = RangeMap.from_layers(np.where(speck, 4.0, np.nan), np.full(shape, 0.004), STEREO)
    stereo = RangeMap.from_layers(np.full(shape, np.nan), np.full(shape, np.nan), STEREO)
    conf = RangeFusionConfig(scales_px=(4.0,), shrink=1)
    fused = fuse(stereo, mono, conf, anchors=matched)
    assert (fused.source == MONO).all()  # not one pixel of the speck taken as stereo
    assert fused.range_m[32, 32] == pytest.approx(4.0, rel=0.01)  # corrected on it, from 10 %
    alone = fuse(stereo, mono, conf)
    assert alone.range_m[32, 32] == pytest.approx(4.4, rel=0.001)
    with pytest.raises(ValueError, match="anchors"):
        fuse(stereo, mono, conf, anchors=RangeMap.from_layers(np.ones((8, 8)), np.ones((8, 8)), 1))


def _tilted(shape: tuple[int, int], truth: float, factor: np.ndarray) -> RangeMap:
    """A monocular map wrong by `factor` (per column), with a 10 % global band."""
    ranges = np.broadcast_to(truth * factor, shape).astype(np.float32)
    return RangeMap.from_layers(ranges, 0.1 * ranges, MONO)


def test_fusion_corrects_the_monocular_map_by_the_stereo_around_it():
    """A mono map 0-20 % long from left to right; stereo on every other block of columns:
    the mono pixels between them come out near the truth, with a band that says so."""
    shape = (96, 256)
    factor = np.linspace(1.0, 1.2, shape[1])
    mono = _tilted(shape, 4.0, factor)
    columns = (np.arange(shape[1]) // 16) % 2 == 0
    stereo_range = np.where(columns, 4.0, np.nan) * np.ones(shape)
    stereo = RangeMap.from_layers(stereo_range, np.full(shape, 0.004), STEREO)
    fused = fuse(stereo, mono, RangeFusionConfig(scales_px=(8.0, 32.0), shrink=2))
    filled = fused.source == MONO
    assert filled.sum() == (~columns).sum() * shape[0]
    error = np.abs(fused.range_m[filled] - 4.0) / 4.0
    assert np.median(error) < 0.005 and error.max() < 0.025  # from up to 20 %
    assert np.median(fused.error_m[filled] / fused.range_m[filled]) < 0.01  # the fit's: 10 %


def test_fusion_corrects_near_and_far_each_by_its_own_share():
    """Rocks at 2 m (mono 10 % long) and the ground at 8 m behind them (mono 10 % short) in
    stripes finer than any window; stereo on every other block of columns. One factor a
    window would leave both about 10 % off; the line from mono to stereo corrects each."""
    shape = (96, 256)
    near = (np.arange(shape[0]) // 3) % 2 == 0
    truth = np.where(near[:, None], 2.0, 8.0) * np.ones(shape)
    mono_range = truth * np.where(near[:, None], 1.1, 0.9)
    mono = RangeMap.from_layers(mono_range, 0.1 * mono_range, MONO)
    columns = (np.arange(shape[1]) // 16) % 2 == 0
    stereo = RangeMap.from_layers(np.where(columns, truth, np.nan), 0.004 * truth, STEREO)
    fused = fuse(stereo, mono, RangeFusionConfig(scales_px=(8.0, 32.0), shrink=2))
    filled = fused.source == MONO
    error = np.abs(fused.range_m[filled] - truth[filled]) / truth[filled]
    assert error.max() < 0.002  # from 10 % (measured: 0.09 %; the slope's pull costs that)


def test_far_from_any_stereo_the_correction_fades_and_the_fit_band_stays():
    shape = (64, 1024)
    mono = _tilted(shape, 4.0, np.full(shape[1], 1.1))
    stereo_range = np.full(shape, np.nan)
    stereo_range[:, :32] = 4.0  # stereo only at the left edge
    stereo = RangeMap.from_layers(stereo_range, np.full(shape, 0.004), STEREO)
    fused = fuse(stereo, mono, RangeFusionConfig(scales_px=(8.0, 32.0), shrink=2))
    near, far = fused.range_m[:, 40], fused.range_m[:, -1]
    assert np.allclose(near, 4.0, rtol=0.02)  # corrected beside the stereo pixels
    assert np.allclose(far, 4.4, rtol=1e-4)  # left as aligned, with the fit's 10 % band
    assert np.allclose(fused.error_m[:, -1], 0.44, rtol=1e-3)


def test_scores():
    truth = np.array([[1.0, 2.0, 4.0, np.nan]], np.float32)
    predicted = np.array([[1.1, 2.0, np.nan, 3.0]], np.float32)
    scores = depth_scores(predicted, truth, (1.0, 10.0))
    assert scores["abs_rel"] == pytest.approx(0.05)
    assert scores["completeness"] == pytest.approx(2 / 3) and scores["n"] == 2
    assert scores["delta1"] == 1.0 and scores["rmse_m"] == pytest.approx(np.sqrt(0.005))
    relative = 2.0 / truth + 1.0
    best = scale_shift_invariant(relative, truth, (1.0, 10.0))
    np.testing.assert_allclose(best[0, :3], truth[0, :3], rtol=1e-5)


def test_the_probe_finds_the_scenes_nearest_range_and_the_searches_stop_there(frames):
    """The quarter-size probe's nearest range lies at or inside the true nearest one (a false
    match errs near, which only widens a search), so no pixel that was matched is lost; and
    the half-size search it sets is narrower than the one to 0.7 m."""
    rig, pairs = frames
    stereo = StereoDepth(rig)
    unprobed = StereoDepth(rig, StereoConfig(probe_scale=None))
    for left, right, truth in pairs:
        nearest = stereo.probe.nearest_m(left, right)
        true_nearest = float(np.nanmin(np.where(truth > 0, truth, np.nan)))
        assert nearest <= true_nearest
        assert nearest > 0.6 * true_nearest  # measured 0.95 on both frames
        searched = stereo.whole.matcher(nearest).getNumDisparities()
        assert searched < unprobed.whole.matcher().getNumDisparities()
        found, full = stereo.range_map(left, right), unprobed.range_map(left, right)
        both = found.valid & full.valid
        assert abs(found.valid.mean() - full.valid.mean()) < 0.002
        same = np.abs(found.range_m[both] - full.range_m[both]) <= 1e-3 * full.range_m[both]
        assert same.mean() > 0.995


def test_the_full_size_matching_covers_only_the_rows_of_far_ground(frames):
    """The far field lies in a view's upper rows: the full-size matching of those pixels on
    their bands of aligned rows ranges as many of them as a matching of the whole view does,
    as truly, on far fewer rows, and the range map takes them. Also with the top 96 rows
    taken as sky, so that the main band starts inside the view. (SGBM's paths start afresh
    at a band's edges, so single disparities differ; at this frame size the far field's few
    pixels of disparity also hold false matches, in both.)"""
    rig, pairs = frames
    stereo = StereoDepth(rig)
    far = stereo.far
    split = far.min_range_m
    for left, right, truth in pairs:
        nearest = stereo.probe.nearest_m(left, right)
        whole, whole_band = stereo.whole.ranges(left, right, nearest)
        full, _ = far.ranges(left, right, nearest)
        top = np.zeros(left.shape, bool)
        top[:96] = True
        for sky in (sky_mask(left), sky_mask(left) | top):
            banded, banded_band, bands = stereo.far_field(left, right, nearest, whole, sky)
            # measured 0.63 and 0.65 of the view's rows (at 512 px the margins weigh double)
            assert sum(rows.stop - rows.start for rows in bands) < 0.7 * len(far.back)
            row_nearest = np.min(np.where(np.isfinite(whole), whole, np.inf), axis=1)
            wanted = (row_nearest >= split)[:, None] & ~sky
            assert not np.isfinite(banded[~wanted]).any()
            expected = np.where(wanted & (full >= split), full, np.nan)
            counts, errors = [], []
            for found in (banded, expected):
                kept = np.isfinite(found) & (truth > 0)
                counts.append(kept.sum())
                errors.append(np.median(np.abs(found[kept] - truth[kept]) / truth[kept]))
            # measured: 3286 against 3223 pixels, median error 0.025 against 0.027; 3505
            # against 3427, 0.0247 against 0.0245
            assert counts[0] > 0.97 * counts[1]
            assert errors[0] < 1.05 * errors[1]
            both = np.isfinite(banded) & np.isfinite(expected)
            gap = np.abs(banded[both] - expected[both]) / expected[both]
            # measured 1.1e-4 to 3.2e-4; with the grid one row off, 3.8e-3
            assert np.median(gap) < 1e-3
        found = stereo.range_map(left, right)
        sky = sky_mask(left)
        banded, banded_band, _ = stereo.far_field(left, right, nearest, whole, sky)
        taken = np.isfinite(banded)
        ranges = np.where(taken, banded, whole)
        ranges[sky] = np.nan
        conf = stereo.conf
        least = math.ceil(conf.speck_share * ranges.size)
        specks = _specks(np.isfinite(ranges), least, conf.speck_window_px, conf.speck_density)
        ranges[specks] = np.nan
        np.testing.assert_array_equal(found.range_m, ranges.astype(np.float32))
        bands = np.where(taken, banded_band, whole_band)[np.isfinite(ranges)]
        np.testing.assert_array_equal(found.error_m[np.isfinite(ranges)], bands.astype(np.float32))


def test_a_frame_without_far_ground_is_not_matched_at_full_size(frames):
    rig, pairs = frames
    stereo = StereoDepth(rig)
    left, right, _ = pairs[0]
    near = np.full(left.shape, 2.0)  # every row holds ground 2 m out
    ranges, band, bands = stereo.far_field(left, right, None, near, np.zeros(left.shape, bool))
    assert bands == [] and not np.isfinite(ranges).any() and not np.isfinite(band).any()
    assert stereo.far.rows_for(np.zeros(left.shape, bool)) is None


def test_rows_of_far_ground_are_matched_in_bands_that_join_across_small_gaps():
    rows = np.zeros(100, bool)
    rows[[2, 3, 4, 10, 11, 60, 99]] = True
    assert _row_groups(rows, 8) == [slice(2, 12), slice(60, 61), slice(99, 100)]
    assert _row_groups(rows, 40) == [slice(2, 12), slice(60, 100)]
    assert _row_groups(rows, 50) == [slice(2, 100)]
    assert _row_groups(np.zeros(5, bool), 8) == []


def test_specks_of_ranges_are_dropped_and_small_regions_among_others_kept():
    valid = np.zeros((80, 120), bool)
    valid[5:25, 5:25] = True  # a surface: 400 px
    valid[25, 25] = True  # a pixel touching the surface at a corner belongs to it
    valid[27:30, 27:30] = True  # 9 px beside the surface, not touching it
    valid[60:63, 100:103] = True  # 9 px alone
    valid[2, 100:108] = True  # 8 px alone
    # (64 + 1 + 9) / 21^2 = 0.17 of the 21 px window around the speck beside the surface is
    # valid at its densest pixel, 9 / 21^2 = 0.02 around the one alone, 8 / 21^2 around the row
    alone = np.zeros_like(valid)
    alone[60:63, 100:103] = True
    alone[2, 100:108] = True
    np.testing.assert_array_equal(_specks(valid, 10, 21, 0.1), alone)
    row = np.zeros_like(valid)
    row[2, 100:108] = True
    np.testing.assert_array_equal(_specks(valid, 9, 21, 0.1), row)  # fewer than 9 px: the row
    assert not _specks(valid, 10, 21, 0.015).any()
    assert not _specks(valid, 8, 21, 0.1).any()
    assert not _specks(np.zeros_like(valid), 10, 21, 0.1).any()


def test_a_speck_is_one_region_of_eight_neighbours_judged_at_its_densest_pixel():
    valid = np.zeros((60, 200), bool)
    chain = (np.arange(12), np.arange(12) + 100)
    valid[chain] = True  # 12 px alone, touching at corners only: one region of 12
    assert not _specks(valid, 12, 21, 0.1).any()  # 4-neighbours would make 12 specks of 1
    assert (_specks(valid, 13, 21, 0.1) == valid).all()
    valid = np.zeros((60, 200), bool)
    valid[20:60, 0:40] = True  # a surface in a corner
    valid[40, 42:54] = True  # 12 px in a row from 2 px beside it out into the void
    row = np.zeros_like(valid)
    row[40, 42:54] = True
    # the 21 px windows around the row hold 0.41 of ranges at its end by the surface, 0.17 on
    # average over its pixels, 0.025 at its far end: judged by its densest, it stays
    assert not _specks(valid, 13, 21, 0.3).any()
    np.testing.assert_array_equal(_specks(valid, 13, 21, 0.45), row)
