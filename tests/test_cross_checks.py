"""Each cross-check passes on consistent inputs and fails on the fault it exists to catch: a
right image of another frame, a rig whose baseline is wrong, a monocular map off by a scale, a
stereo map as good as empty, SfM points off the fused cloud. The geometry is the real
Pragyan rig's, the points seen through it."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from camera_fixtures import isro_rig

from roverpipeline.tasks.cross_check import (
    CrossCheckConfig,
    cloud_check,
    object_checks,
    sfm_cloud_check,
    stereo_coverage_check,
    stereo_mono_check,
    triangulation_checks,
)
from rovervision.camera import StereoRig
from rovervision.camera.triangulate import triangulate
from rovervision.fuse import SiteCloud

CONF = CrossCheckConfig()
SIZE = (1024, 1024)  # the Pragyan NavCam's image (width, height)


@pytest.fixture(scope="module")
def rig() -> StereoRig:
    return StereoRig(*isro_rig())


@pytest.fixture(scope="module")
def seen(rig):
    """Points 2-8 m out in the left camera's view, and their pixels in both images."""
    generator = np.random.default_rng(7)
    left = rig.left
    rays = left.unproject(generator.uniform([200, 500], [800, 950], (300, 2)))[1]
    points = left.center + rays * generator.uniform(2.0, 8.0, (300, 1))
    pixels = np.hstack([left.project(points), rig.right.project(points)])
    keep = np.all(np.isfinite(pixels), axis=1)
    keep &= np.all((pixels >= 0) & (pixels < SIZE[0] - 1), axis=1)
    return points[keep], pixels[keep]


def _passed(rows: list[dict]) -> bool:
    assert rows
    return all(row["passed"] for row in rows)


def test_triangulation_fails_on_a_right_image_of_another_frame(rig, seen):
    _, pixels = seen
    assert _passed(triangulation_checks(CONF, "s", "p", rig, {0: pixels}))
    other = pixels.copy()
    other[:, 3] += np.random.default_rng(8).uniform(-40, 40, len(other))  # rays that never meet
    assert not _passed(triangulation_checks(CONF, "s", "p", rig, {0: other}))
    [median, _] = triangulation_checks(CONF, "s", "p", rig, {0: other})
    assert median["unit"] == "px" and median["value"] > 1.0  # measured 4.6 px


def _fused_map(rig, points, pixels) -> np.ndarray:
    """A range map holding each point's true range at its left pixel."""
    fused = np.full(SIZE[::-1], np.nan, np.float32)
    cols, rows = np.rint(pixels[:, 0]).astype(int), np.rint(pixels[:, 1]).astype(int)
    fused[rows, cols] = np.linalg.norm(points - rig.left.center, axis=1)
    return fused


def _object_range(rig: StereoRig, pixels: np.ndarray) -> dict:
    xyz, _ = triangulate(rig.left, rig.right, pixels[:, :2], pixels[:, 2:])
    return {"object": 0, "range_m": float(np.median(np.linalg.norm(xyz - rig.left.center, axis=1)))}


def test_objects_against_depth_fail_on_a_wrong_baseline(rig, seen):
    """Objects triangulated on a right camera 2 cm off its place, against a map made on the
    true rig: the range scales with the baseline and the check fails."""
    points, pixels = seen
    fused = _fused_map(rig, points, pixels)
    good = object_checks(CONF, "s", "p", [_object_range(rig, pixels)], {0: pixels}, fused)
    assert _passed(good)
    right = rig.right
    baseline = right.center - rig.left.center
    moved = dataclasses.replace(right, c=right.c + 0.02 * baseline / np.linalg.norm(baseline))
    shifted = StereoRig(rig.left, moved)
    bad = object_checks(CONF, "s", "p", [_object_range(shifted, pixels)], {0: pixels}, fused)
    assert not _passed(bad)


def test_mono_against_stereo_fails_off_by_a_scale():
    stereo = np.random.default_rng(9).uniform(2.0, 8.0, (64, 64)).astype(np.float32)
    assert _passed(stereo_mono_check(CONF, "s", "p", stereo, stereo * 1.01))
    assert not _passed(stereo_mono_check(CONF, "s", "p", stereo, stereo * 1.3))


def test_mono_against_stereo_holds_a_map_to_its_own_band():
    """A real frame's map, 7 % off, whose alignment says 9 %, passes; off by 30 % with that
    band, or 7 % off with a band of 2 %, it fails."""
    stereo = np.random.default_rng(9).uniform(2.0, 8.0, (64, 64)).astype(np.float32)
    off = np.where(np.random.default_rng(10).uniform(size=stereo.shape) < 0.5, 1.07, 0.93)
    wide, narrow = 0.09, 0.02
    [row] = stereo_mono_check(CONF, "s", "p", stereo, stereo * off, wide)
    assert row["passed"] and row["tolerance"] == pytest.approx(0.09) and "band" in row["detail"]
    assert not _passed(stereo_mono_check(CONF, "s", "p", stereo, stereo * 1.3, wide))
    [row] = stereo_mono_check(CONF, "s", "p", stereo, stereo * off, narrow)
    assert not row["passed"] and row["tolerance"] == CONF.stereo_mono_relative


def test_stereo_coverage_fails_on_a_map_as_good_as_empty():
    stereo = np.full((100, 100), np.nan, np.float32)
    stereo[:50] = 5.0
    assert _passed(stereo_coverage_check(CONF, "s", "p", stereo))
    stereo[2:] = np.nan  # 2 %: what a right image of another frame measures
    assert not _passed(stereo_coverage_check(CONF, "s", "p", stereo))


def test_sfm_points_off_the_cloud_fail(seen):
    points, _ = seen
    n = len(points)
    cloud = SiteCloud(
        points,
        np.zeros(n, np.float32),
        np.zeros(n, np.int32),
        np.zeros(n, np.uint8),
        np.zeros(n, np.float32),
    )
    assert _passed(sfm_cloud_check(CONF, "s", points + 0.005, cloud))
    assert not _passed(sfm_cloud_check(CONF, "s", points + 0.05, cloud))


def test_a_placed_site_with_an_empty_cloud_fails_and_says_why():
    (empty,) = cloud_check("s", 0, 1)
    assert not empty["passed"] and empty["check"] == "cloud_empty"
    assert (
        empty["detail"]
        == "no range of its 1 placed frame is sure enough to be a point of the cloud"
    )
    (full,) = cloud_check("s", 1200, 3)
    assert full["passed"] and full["detail"] == "1200 points fused from 3 placed frames"
