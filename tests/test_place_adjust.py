"""The site's bundle adjustment: the rig-fixed parametrisation on synthetic points, and a
rendered site placed by odometry through the stages, then adjusted, against its truth."""

from __future__ import annotations

import dataclasses
from datetime import datetime

import numpy as np
import pytest
from camera_fixtures import SIZE, pinhole, stereo_cahv

from roverpipeline.tasks import place
from roverpipeline.tasks.readers import read_poses, site_frames
from roverpipeline.training.eval_site import load_truth
from rovervision.camera.rig import StereoRig
from rovervision.place.adjust import (
    AdjustConfig,
    Tracks,
    _cams_from_site,
    _verified_matches,
    acquisitions,
    bundle_adjust,
)
from rovervision.place.compare import compare_poses
from rovervision.place.poses import site_from_rover
from rovervision.place.sfm import SiteFrame, rig_cameras


def _rover_from_site(yaw_deg: float, position) -> np.ndarray:
    site_from_rover_ = np.eye(4)
    site_from_rover_[:3, :3] = site_from_rover(yaw_deg, 0.5, -0.3)
    site_from_rover_[:3, 3] = position
    return np.linalg.inv(site_from_rover_)


@pytest.fixture(scope="module")
def views():
    """One NavCam-like rig (its left model skewed, so COLMAP sees it resampled) and a second
    one turned 35 degrees left (another tile of the same acquisition); the cameras of
    frames of the first, of the second, and of the first again."""
    rig = StereoRig(*stereo_cahv())
    tile = StereoRig(
        pinhole([0.0, 0.12, 1.0], yaw=35.0, pitch=10.0), pinhole([0.02, -0.12, 1.0], yaw=34.0)
    )
    blank = np.zeros(SIZE[::-1], np.uint8)
    rigs = [rig, tile, rig]
    return rigs, rig_cameras([SiteFrame(f"f{i}", blank, blank, r) for i, r in enumerate(rigs)])


def _observed(rigs, views, groups, rover_from_site, points, images) -> Tracks:
    """Tracks of the points that `images` (2 * frame + side) see from more than one of the
    acquisitions `groups` (frame indices) at their poses, through the frames' own models."""
    group_of = {i: g for g, group in enumerate(groups) for i in group}
    point, image, xy, seen = [], [], [], np.zeros((len(points), len(groups)), bool)
    for k in images:
        frame, side = divmod(k, 2)
        pose = rover_from_site[group_of[frame]]
        model = (rigs[frame].left, rigs[frame].right)[side]
        px = model.project(points @ pose[:3, :3].T + pose[:3, 3])
        inside = np.flatnonzero(np.all((px > 0) & (px < np.array(SIZE) - 1), axis=1))
        camera = (views[frame].left, views[frame].right)[side]
        point.append(inside)
        image.append(np.full(len(inside), k))
        xy.append(camera.colmap_pixels(px[inside]))
        seen[inside, group_of[frame]] = True
    point, image, xy = (np.concatenate(values) for values in (point, image, xy))
    keep = (seen.sum(axis=1) >= 2)[point]
    used, index = np.unique(point[keep], return_inverse=True)
    return Tracks(points[used], index, image[keep], xy[keep])


def _scene(count: int = 600, seed: int = 1) -> np.ndarray:
    """Site-frame points 3-9 m from the first frame, from 30 degrees right to 65 left of its
    heading, on and above the ground."""
    rng = np.random.default_rng(seed)
    bearing, distance = np.radians(rng.uniform(-30, 65, count)), rng.uniform(3.0, 9.0, count)
    return np.column_stack(
        [distance * np.cos(bearing), distance * np.sin(bearing), rng.uniform(-0.5, 0.5, count)]
    )


def _pose_error(rover_from_site: np.ndarray, truth: np.ndarray) -> tuple[float, float]:
    """Rover-origin distance (m) and rotation angle (degrees) between two poses."""
    residual = np.linalg.inv(truth) @ rover_from_site
    angle = np.degrees(np.arccos(np.clip((np.trace(residual[:3, :3]) - 1) / 2, -1, 1)))
    shift = np.linalg.inv(rover_from_site)[:3, 3] - np.linalg.inv(truth)[:3, 3]
    return float(np.linalg.norm(shift)), float(angle)


TRUTH = [_rover_from_site(0.0, [0.0, 0.0, 0.02]), _rover_from_site(4.0, [0.8, 0.1, 0.03])]
START = [TRUTH[0], _rover_from_site(3.0, [0.83, 0.08, 0.0])]  # the second 3 cm, 1 degree off


@pytest.mark.parametrize(
    "images",
    [[0, 1, 2, 3], [0, 1, 3]],
    ids=["both-cameras", "second-frame-right-camera-only"],
)
def test_a_perturbed_rig_pose_is_recovered_through_the_fixed_rig(views, images):
    """The second frame's pose comes back, its points moved 2 cm off too; with only its
    right camera seeing them it can only come back through the rig's fixed right-from-left."""
    rigs, cameras = views
    frames = [rigs[0], rigs[2]], [cameras[0], cameras[2]]
    tracks = _observed(*frames, [[0], [1]], TRUTH, _scene(), images)
    assert len(tracks.points) > 100
    rng = np.random.default_rng(2)
    moved = dataclasses.replace(
        tracks, points=tracks.points + rng.normal(0, 0.02, (len(tracks.points), 3))
    )
    assert _pose_error(START[1], TRUTH[1])[0] > 0.03
    refined, errors = bundle_adjust(frames[1], [[0], [1]], START, moved)
    np.testing.assert_array_equal(refined[0], TRUTH[0])  # the site frame is held
    shift, angle = _pose_error(refined[1], TRUTH[1])
    assert shift < 1e-6 and angle < 1e-5, (shift, angle)
    assert np.median(errors) < 1e-4


def test_the_tiles_of_one_acquisition_move_as_one_rig(views):
    """An acquisition of two tiles (frames 1 and 2, the turned rig its reference) comes back
    as one pose, its four cameras posed by their models."""
    rigs, cameras = views
    groups = [[0], [1, 2]]
    tracks = _observed(rigs, cameras, groups, TRUTH, _scene(), list(range(6)))
    assert set(tracks.image) == set(range(6)) and len(tracks.points) > 100
    refined, errors = bundle_adjust(cameras, groups, START, tracks)
    shift, angle = _pose_error(refined[1], TRUTH[1])
    assert shift < 1e-6 and angle < 1e-5, (shift, angle)
    assert np.median(errors) < 1e-4


def test_the_robust_loss_keeps_outlying_observations_from_moving_the_pose(views):
    rigs, cameras = views
    frames = [rigs[0], rigs[2]], [cameras[0], cameras[2]]
    tracks = _observed(*frames, [[0], [1]], TRUTH, _scene(), [0, 1, 2, 3])
    rng = np.random.default_rng(3)
    xy = tracks.xy + rng.normal(0, 0.2, tracks.xy.shape)  # SIFT-like noise
    wrong = rng.random(len(xy)) < 0.05  # and 5% mismatches, 10-30 px off
    xy[wrong] += rng.uniform(10, 30, (wrong.sum(), 1)) * rng.choice([-1, 1], (wrong.sum(), 2))
    noisy = dataclasses.replace(tracks, xy=xy)
    refined, errors = bundle_adjust(frames[1], [[0], [1]], START, noisy)
    shift, angle = _pose_error(refined[1], TRUTH[1])
    assert shift < 1e-3 and angle < 0.01, (shift, angle)
    assert 0.1 < np.median(errors) < 0.4


def test_the_solver_stops_where_further_iterations_move_no_pose(views):
    """The adjustment's stop (a share of the cost an iteration must take off) against
    COLMAP's own (run until the gradient vanishes): the poses agree within a few
    micrometres (1.4 um measured), a small share of what the pixels' noise leaves."""
    rigs, cameras = views
    frames = [rigs[0], rigs[2]], [cameras[0], cameras[2]]
    tracks = _observed(*frames, [[0], [1]], TRUTH, _scene(), [0, 1, 2, 3])
    noise = np.random.default_rng(4).normal(0, 0.3, tracks.xy.shape)
    noisy = dataclasses.replace(tracks, xy=tracks.xy + noise)
    stopped, _ = bundle_adjust(frames[1], [[0], [1]], START, noisy)
    converged, _ = bundle_adjust(
        frames[1], [[0], [1]], START, noisy, AdjustConfig(function_tolerance=0.0)
    )
    shift, angle = _pose_error(stopped[1], converged[1])
    off_truth = _pose_error(converged[1], TRUTH[1])[0]
    assert shift < 3e-6 and angle < 2e-5 and shift < 0.1 * off_truth, (shift, angle, off_truth)


def test_matches_are_kept_by_the_epipolar_lines_of_the_placed_poses(views):
    """Two frames of one rig: of the matches a matcher offers (each point with itself, and as
    many with another point), those within 2 px of the epipolar line of the placed poses
    stay, within each pair (the rig's geometry) and across the frames (the placement's)."""
    rigs, cameras = views
    rigs, cameras = [rigs[0], rigs[2]], [cameras[0], cameras[2]]
    points = _scene(400, seed=5)
    rng = np.random.default_rng(6)
    xy, features, offered = [], [], {}
    for k in range(4):
        frame, side = divmod(k, 2)
        pose = TRUTH[frame]
        model = (rigs[frame].left, rigs[frame].right)[side]
        px = model.project(points @ pose[:3, :3].T + pose[:3, 3])
        camera = (cameras[frame].left, cameras[frame].right)[side]
        xy.append(camera.colmap_pixels(px))
        features.append((px, np.full((len(points), 1), float(k))))  # descriptors name the image
    seen = np.flatnonzero(np.all(np.isfinite(np.concatenate(xy, axis=1)), axis=1))
    assert len(seen) > 100
    wrong = np.column_stack([seen, rng.permutation(seen)])
    wrong = wrong[wrong[:, 0] != wrong[:, 1]]
    offered = np.concatenate([np.column_stack([seen, seen]), wrong])

    def matcher(first, second):
        return offered

    pairs = [(features[0], features[1]), (features[2], features[3])]
    cams = _cams_from_site(cameras, [[0], [1]], TRUTH)
    found = _verified_matches(cameras, pairs, xy, [[0], [1]], cams, AdjustConfig(), matcher)
    assert [(a, b) for a, b, _ in found] == [(0, 1), (2, 3), (0, 2), (1, 3)]
    for _, _, kept in found:
        kept = {tuple(p) for p in kept}
        assert {(i, i) for i in seen} <= kept
        assert len(kept - {(i, i) for i in seen}) < 0.1 * len(wrong), len(kept)


def test_frames_of_one_acquisition_form_one_group():
    blank = np.zeros((4, 4), np.uint8)
    moment = datetime(2024, 4, 4, 1, 39, 4)
    frames = [SiteFrame(f"t{i}", blank, blank, None, taken_at=moment) for i in range(3)]
    frames.append(SiteFrame("later", blank, blank, None, taken_at=moment.replace(second=9)))
    frames.append(SiteFrame("untimed", blank, blank, None))
    assert acquisitions(frames) == [[0, 1, 2], [3], [4]]


@pytest.fixture(scope="module")
def staged(site_before_placement):
    """The stages before placement on the reconstruction tests' site."""
    return site_before_placement


def _placed(staged, conf: place.PlaceStageConfig):
    """(poses rows, check rows by name, camera centre comparison with the truth)."""
    drop, store, made = staged
    result = place.stage.execute(conf, {n: made[n] for n in place.INPUTS if n in made}, store)
    poses = read_poses(store, result.outputs["poses"])
    checks = store.read_table(result.outputs["place_checks"]).to_pylist()
    [order] = site_frames(poses).values()
    products = [poses[p]["left_product_id"] for p in order]
    truth = load_truth(drop / "truth", products)
    estimated = {product: poses[p]["pose"] for p, product in zip(order, products)}
    reference = {product: truth.poses[product] for product in products}
    compared = compare_poses(estimated, reference, camera_offset=truth.left_model.center)
    return [poses[p] for p in order], {c["check"]: c for c in checks}, compared


def test_the_adjusted_site_is_at_least_as_near_the_truth_as_odometry(staged):
    odometry = _placed(staged, place.PlaceStageConfig(adjust=AdjustConfig(enabled=False)))
    adjusted = _placed(staged, place.PlaceStageConfig())
    rows, checks, compared = adjusted
    assert all(r["site_ok"] and r["pose"] is not None for r in rows)
    assert "place_adjust_reprojection" not in odometry[1]
    reprojection = checks["place_adjust_reprojection"]
    assert reprojection["passed"] and reprojection["value"] < 0.3, reprojection
    assert checks["place_attitude"]["passed"], checks
    before = odometry[2]
    assert compared.max_centre_error_mm <= before.max_centre_error_mm
    assert compared.max_centre_error_mm < 1.0, compared.centre_errors_mm
    assert compared.max_rotation_error_deg < 0.05, compared.rotation_errors_deg
    first, unadjusted = rows[0]["pose"], odometry[0][0]["pose"]  # the site frame stays
    np.testing.assert_array_equal(first.position, unadjusted.position)
    np.testing.assert_array_equal(first.rotation, unadjusted.rotation)


def test_the_adjustment_settings_enter_the_key_only_when_it_runs():
    off = place.PlaceStageConfig(adjust=AdjustConfig(enabled=False))
    looser = place.PlaceStageConfig(adjust=AdjustConfig(enabled=False, max_median_px=2.0))
    assert off.key_params(None)["adjust"] == {"enabled": False} == looser.key_params(None)["adjust"]
    on = place.PlaceStageConfig().key_params(None)["adjust"]
    assert on["enabled"] and "threads" not in on
    assert on != place.PlaceStageConfig(adjust=AdjustConfig(reach=3)).key_params(None)["adjust"]
