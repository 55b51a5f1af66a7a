"""Dense stereo on real Mars 2020 NavCam quadrant tiles, as the raw-image feed delivers them:
the model's optical axis lies near a corner of the tile. No ground truth: the dense ranges
are checked against the sparse keypoints' triangulation and against a wrong right image."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from roverpipeline.tasks.cross_check import CrossCheckConfig, stereo_coverage_check
from rovervision.camera import StereoRig, parse_component_list, triangulate
from rovervision.depth.stereo import NEARLY_EMPTY_SHARE, StereoConfig, StereoDepth
from rovervision.detect import Detector
from rovervision.enhance import clahe
from rovervision.match import MatchConfig, geometric_inliers, match_objects
from rovervision.shipped import DETECTOR, shipped_model

PAIRS = Path(__file__).resolve().parents[2] / "shared" / "realdata" / "m2020_navcam_pairs"
TILE = "sol0718_0730679543_043"  # a 2x-binned upper-left quadrant, rocks at every range
OTHER = "sol0903_0747115033_395"
TILE_01 = "sol1110_0765465872_675_tile01"  # the upper-left quadrant of a frame looking out
HORIZON = (
    "sol0340_0697121914_417"  # out over a plain to the hills, 0.69 of the frame above the horizon
)


def _load(name: str) -> dict[str, tuple[np.ndarray, object]]:
    folder = PAIRS / name
    if not folder.is_dir():
        pytest.skip("the real Mars 2020 pairs are in the project's shared folder, absent here")
    out = {}
    for label in sorted(folder.glob("*.json")):
        record = json.loads(label.read_text())
        side = "left" if "LEFT" in record["camera"]["instrument"] else "right"
        image = cv2.imread(str(label.with_suffix(".png")), cv2.IMREAD_GRAYSCALE)
        model = parse_component_list(
            record["camera"]["camera_model_component_list"],
            units="m",
            image_size=(image.shape[1], image.shape[0]),
        )
        out[side] = (clahe(image), model)
    return out


@pytest.fixture(scope="module")
def tile():
    pair = _load(TILE)
    rig = StereoRig(pair["left"][1], pair["right"][1])
    depth = StereoDepth(rig)
    return pair, rig, depth, depth.range_map(pair["left"][0], pair["right"][0])


def test_a_quadrant_tile_gets_a_dense_map(tile):
    _, rig, depth, found = tile
    assert rig.left.hc > 0.9 * rig.left.image_size[0]  # the axis near the tile's corner
    below = (depth.rays[1][:, 2] > 0).reshape(found.range_m.shape)  # nav frame: z down
    # measured: 0.77 of the frame, 0.86 of what lies below the horizon
    assert found.valid.mean() > 0.65
    assert found.valid[below].mean() > 0.75


def test_the_tiles_rays_solved_on_a_grid_are_its_exact_rays(tile):
    _, rig, depth, _ = tile
    origins, directions = depth.rays
    width, height = rig.left.image_size
    pick = np.random.default_rng(1).choice(width * height, 20000, replace=False)
    exact_origins, exact = rig.left.unproject(np.stack([pick % width, pick // width], 1) * 1.0)
    angle = np.arccos(np.clip(np.einsum("ij,ij->i", exact, directions[pick]), -1.0, 1.0))
    assert angle.max() * rig.left.hs < 0.002  # measured at most 0.0008 px; bound 2.5x
    np.testing.assert_allclose(origins[pick], exact_origins, rtol=0, atol=1e-8)


def test_the_pair_that_crashed_sgbm_gets_its_map():
    """Sol 903 took the depth stage down with a segmentation fault in SGBM: an aligned view
    around the tile's corner axis asked it for some 120,000 disparities."""
    pair = _load(OTHER)
    depth = StereoDepth(StereoRig(pair["left"][1], pair["right"][1]))
    assert depth.whole.matcher().getNumDisparities() <= depth.whole.pair.left.model.image_size[0]
    found = depth.range_map(pair["left"][0], pair["right"][0])
    assert found.valid.mean() > 0.5  # measured 0.61


def test_dense_ranges_agree_with_the_sparse_keypoints(tile):
    pair, rig, _, found = tile
    sift = cv2.SIFT_create(nfeatures=4000)
    (kl, dl), (kr, dr) = (sift.detectAndCompute(pair[s][0], None) for s in ("left", "right"))
    knn = cv2.BFMatcher(cv2.NORM_L2).knnMatch(dl, dr, k=2)
    good = [m for m, n in knn if m.distance < 0.7 * n.distance]
    left = np.array([kl[m.queryIdx].pt for m in good])
    right = np.array([kr[m.trainIdx].pt for m in good])
    points, miss = triangulate(rig.left, rig.right, left, right)
    sparse = np.linalg.norm(points - rig.left.center, axis=1)
    cols, rows = np.rint(left).astype(int).T
    dense = found.range_m[rows, cols]
    use = np.isfinite(dense) & (miss < 0.01 * sparse) & (sparse > 1.0) & (sparse < 40.0)
    assert use.sum() > 300
    gap = np.abs(dense[use] - sparse[use]) / sparse[use]
    # measured: median 0.0022 and p95 0.0106 of range, over 2041 keypoints (bounds 1.5x)
    assert np.median(gap) < 0.0033
    assert np.percentile(gap, 95) < 0.016


def test_a_right_image_of_another_frame_fails_the_coverage_check(tile):
    pair, _, depth, found = tile
    other = _load(OTHER)["right"][0]
    wrong = depth.range_map(pair["left"][0], other)
    assert wrong.valid.mean() < NEARLY_EMPTY_SHARE  # measured 0.008
    conf = CrossCheckConfig()
    (failed,) = stereo_coverage_check(conf, "site", "pair", wrong.range_m)
    (passed,) = stereo_coverage_check(conf, "site", "pair", found.range_m)
    assert not failed["passed"] and failed["check"] == "stereo_unmeasured"
    assert passed["passed"]


def test_a_bright_sky_gets_no_ranges():
    """Mars's sky is bright and smooth, not black, so the sky mask leaves it; single matches
    of its noise pass every test of a match (about 5,200 px of sol 340's 132,000 ranges lay
    above the horizon) but stand alone, and the stereo drops regions that small."""
    pair = _load(HORIZON)
    depth = StereoDepth(StereoRig(pair["left"][1], pair["right"][1]))
    found = depth.range_map(pair["left"][0], pair["right"][0])
    up = (depth.rays[1][:, 2] < 0).reshape(found.range_m.shape)  # nav frame: z down
    assert found.valid[up].sum() < 0.001 * found.valid.sum()  # measured 0
    assert found.valid[~up].mean() > 0.29  # measured 0.32 of the ground


def test_a_tile_looking_out_is_searched_only_as_near_as_its_scene(tile):
    """Sol 718's nearest ground is about 3 m out: the probe stops the half-size search there,
    a fraction of the one to 0.7 m, and the map is the one the full search gives."""
    pair, rig, depth, found = tile
    left, right = pair["left"][0], pair["right"][0]
    nearest = depth.probe.nearest_m(left, right)
    assert 2.0 < nearest < 4.0  # measured 3.1 m
    searched = depth.whole.matcher(nearest).getNumDisparities()
    assert searched <= 0.4 * depth.whole.matcher().getNumDisparities()  # measured 128 of 448
    full = StereoDepth(rig, StereoConfig(probe_scale=None)).range_map(left, right)
    assert abs(found.valid.mean() - full.valid.mean()) < 0.002
    both = found.valid & full.valid
    same = np.abs(found.range_m[both] - full.range_m[both]) <= 1e-3 * full.range_m[both]
    assert same.mean() > 0.995


def test_the_monocular_network_aligns_on_a_real_frame_within_its_band():
    """Sol 1176, the shared pair whose monocular map is farthest from its stereo: the fit
    explains under a third of the sure stereo pixels at the inliers' 3 %, yet the map it makes
    is within 10 % of them, and the fit's band says how far."""
    from rovervision.depth import MONO
    from rovervision.depth.align import align, anchors_from_ranges
    from rovervision.depth.fuse import sure_stereo
    from rovervision.depth.metrics import depth_scores
    from rovervision.depth.mono_net import MonoNet

    pair = _load("sol1176_0771330642_883")
    rig = StereoRig(pair["left"][1], pair["right"][1])
    left = pair["left"][0]
    stereo = StereoDepth(rig).range_map(left, pair["right"][0])
    sure = sure_stereo(stereo, 0.02)
    anchors = anchors_from_ranges(rig.left, stereo.range_m, sure)
    mono, fit = align(MonoNet().predict(left), rig.left, anchors, MONO, left)
    assert fit.ok, fit.reason
    assert fit.n_inliers / fit.n_points < 0.5  # measured 0.29
    error = depth_scores(mono.range_m, np.where(sure, stereo.range_m, np.nan), (1.0, 20.0))
    assert error["abs_rel"] < 0.1  # measured 0.091
    assert 0.8 * error["abs_rel"] < fit.spread < 1.5 * error["abs_rel"]  # measured 0.096


def test_pycolmap_and_cahv_triangulate_a_real_tiles_keypoints_alike(tile):
    """The tile's CAHVORE models, which pycolmap's cameras approximate, part the two
    triangulations by hundredths of a pixel of disparity, near and far alike: the check
    passes, where a tolerance in share of range failed the far keypoints."""
    from roverpipeline.tasks.cross_check import CrossCheckConfig, triangulation_checks

    pair, rig, _, _ = tile
    sift = cv2.SIFT_create(nfeatures=2000)
    (kl, dl), (kr, dr) = (sift.detectAndCompute(pair[s][0], None) for s in ("left", "right"))
    matches = cv2.BFMatcher(crossCheck=True).match(dl, dr)
    pixels = np.array([[*kl[m.queryIdx].pt, *kr[m.trainIdx].pt] for m in matches])
    points, miss = triangulate(rig.left, rig.right, pixels[:, :2], pixels[:, 2:])
    ranges = np.linalg.norm(points - rig.left.center, axis=1)
    pixels = pixels[(miss < 0.01) & (ranges > 2.0) & (ranges < 60.0)]
    median, p95 = triangulation_checks(CrossCheckConfig(), "s", "p", rig, {0: pixels})
    assert median["passed"] and p95["passed"], (median, p95)
    assert median["value"] < 0.004 and p95["value"] < 0.04  # measured 0.0013, 0.015 px


def _as_enhanced(name: str) -> tuple[StereoRig, np.ndarray, np.ndarray]:
    """The pair's rig and its images grey as the enhance stage makes them (OpenCV's colour
    conversion, not libpng's, which differs by a grey level here and there: enough to change
    SIFT on a shrunk crop)."""
    pair = _load(name)
    left, right = (
        clahe(cv2.cvtColor(cv2.imread(str(path), cv2.IMREAD_UNCHANGED), cv2.COLOR_BGR2GRAY))
        for path in (min((PAIRS / name).glob(f"{side}*.png")) for side in ("NLF", "NRF"))
    )
    return StereoRig(pair["left"][1], pair["right"][1]), left, right


def test_refined_keypoints_keep_to_the_camera_models():
    """On the horizon view a refined window can slide along an edge off the epipolar line;
    such a keypoint keeps SIFT's location, so every match still meets the camera models."""
    rig, left, right = _as_enhanced(HORIZON)
    boxes = Detector(shipped_model(DETECTOR)).detect([left, right])
    refined = match_objects(left, right, *boxes, rig).objects
    sift = match_objects(left, right, *boxes, rig, MatchConfig(refine_window_px=None)).objects
    assert [(o.left, o.right) for o in refined] == [(o.left, o.right) for o in sift]
    px_left = np.concatenate([o.px_left for o in refined])
    px_right = np.concatenate([o.px_right for o in refined])
    assert geometric_inliers(rig, px_left, px_right, MatchConfig()).all()
    moved = np.linalg.norm(px_right - np.concatenate([o.px_right for o in sift]), axis=1)
    assert np.mean(moved > 0) > 0.5  # most keypoints were refined


def test_a_far_rocks_matched_keypoints_range_as_the_dense_map_does():
    """Two tiles of one frame: on tile 01 the detector's one rock, 12-15 m out, has five
    matches whose SIFT locations triangulate 1.7 % nearer than the stereo map (a reconstruct
    check failed on it); refined on the full-size images they agree with it."""
    rig, left, right = _as_enhanced(TILE_01)
    detector = Detector(shipped_model(DETECTOR))
    left_boxes, right_boxes = detector.detect([left, right])
    dense_map = StereoDepth(rig).range_map(left, right).range_m

    def gap(match_conf: MatchConfig) -> np.ndarray:
        objects = match_objects(left, right, left_boxes, right_boxes, rig, match_conf).objects
        px_left = np.concatenate([o.px_left for o in objects])
        px_right = np.concatenate([o.px_right for o in objects])
        cols, rows = np.rint(px_left).astype(int).T
        dense = dense_map[rows, cols]
        points, _ = triangulate(rig.left, rig.right, px_left, px_right)
        sparse = np.linalg.norm(points - rig.left.center, axis=1)
        use = np.isfinite(dense)
        assert use.sum() >= 4
        return np.abs(dense[use] - sparse[use]) / sparse[use]

    refined, sift = gap(MatchConfig()), gap(MatchConfig(refine_window_px=None))
    # measured: median 0.0038 refined, 0.0177 at SIFT's own locations
    assert np.median(refined) < 0.006
    assert np.median(sift) > 2 * np.median(refined)


def test_a_window_of_a_tile_far_from_its_axis_ranges_as_the_tile_does(tile):
    """A 640x480 window of the tile, as a full-resolution corner tile is delivered, with its
    principal point 360 px past its right edge: its own models (the tile's, shifted) range
    its pixels as the whole tile's map does."""
    pair, rig, _, whole = tile
    x0, y0, width, height = 300, 200, 640, 480
    window = StereoRig(
        *(m.shifted(x0, y0, image_size=(width, height)) for m in (rig.left, rig.right))
    )
    assert window.left.hc > 1.5 * width  # the axis well off the window
    crop = [pair[side][0][y0 : y0 + height, x0 : x0 + width] for side in ("left", "right")]
    found = StereoDepth(window).range_map(*crop).range_m
    there = whole.range_m[y0 : y0 + height, x0 : x0 + width]
    # away from the window's own edges: the right window does not see the left one's first
    # 100 or so columns, and a frame's border rows go unmatched in the tile as in the window
    inner = (slice(24, -24), slice(120, -40))
    # measured: 0.987 of the inner window ranged against 0.988 of the tile there
    assert np.isfinite(found[inner]).mean() > np.isfinite(there[inner]).mean() - 0.01
    both = np.isfinite(found) & np.isfinite(there)
    gap = np.abs(found[both] - there[both]) / there[both]
    # measured: median 0.0007, p95 0.0046 of range
    assert np.median(gap) < 0.0015 and np.percentile(gap, 95) < 0.01
