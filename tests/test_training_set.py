"""Whole-frame keypoints labelled by CAHV, split by scene, checked against the truth."""

from __future__ import annotations

from collections import Counter

import cv2
import numpy as np
import pytest

from roverpipeline.synth.generate import SynthOptions
from rovervision.camera import StereoRig, read_model
from rovervision.enhance import clahe
from rovervision.training_set import EDGE_JUMP, label_pair, off_edges, split_of, true_points


@pytest.fixture(scope="module")
def pair(synth_drop):
    # seed 4's frame, as tests/test_match.py's: rendered once a session for all of them
    root = synth_drop(SynthOptions(sites=1, frames=1, seed=4))
    rig = StereoRig(
        read_model(root / "truth" / "rig" / "left.cahv", units="m"),
        read_model(root / "truth" / "rig" / "right.cahv", units="m"),
    )
    left, right = sorted((root / "nav" / "data" / "calibrated").rglob("*.png"))
    images = [clahe(cv2.imread(str(p), cv2.IMREAD_UNCHANGED)) for p in (left, right)]
    truth = np.load(root / "truth" / "frames" / f"{left.stem}.npz")["range"]
    return images, rig, truth


def test_cahv_labels_agree_with_the_truth(pair):
    (left, right), rig, truth = pair
    labelled = label_pair(left, right, rig)
    assert len(labelled.xyz) > 200
    ranges = np.linalg.norm(labelled.xyz - rig.left.center, axis=1)
    assert ranges.min() >= 0.5 and ranges.max() <= 20.0
    assert np.all(np.diff(labelled.px_left[:, 1]) >= 0)  # ordered by line
    points = off_edges(*true_points(labelled.px_left, truth, rig), rig.left.center)
    true_ranges = np.linalg.norm(points - rig.left.center, axis=1)
    smooth = np.isfinite(true_ranges)
    error = np.abs(ranges - true_ranges)[smooth] / true_ranges[smooth]
    assert smooth.sum() > 100 and np.median(error) < 0.01  # the 1 % of range


def test_16_bit_frames_are_labelled_as_their_8_bit_view(pair):
    (left, right), rig, _ = pair
    want = label_pair(left, right, rig)
    got = label_pair(left.astype(np.uint16) << 8, right.astype(np.uint16) << 8, rig)
    assert len(got.xyz) == len(want.xyz) > 0
    np.testing.assert_array_equal(got.px_left, want.px_left)


def test_true_points_interpolate_along_the_keypoints_ray(pair):
    _, rig, truth = pair
    pixel = np.array([[500.0, 700.0]])
    point, jump = true_points(pixel, truth, rig)
    assert jump[0] >= 0
    assert np.linalg.norm(point - rig.left.center) == pytest.approx(truth[700, 500], rel=1e-6)
    np.testing.assert_allclose(rig.left.project(point), pixel, atol=1e-6)
    halfway = true_points(np.array([[500.5, 700.0]]), truth, rig)[0]
    expected = (truth[700, 500] + truth[700, 501]) / 2
    assert np.linalg.norm(halfway - rig.left.center) == pytest.approx(expected, rel=1e-6)
    sky = true_points(np.array([[500.0, 2.0]]), truth, rig)  # the top rows see black sky
    assert np.isnan(sky[0]).all() and np.isnan(sky[1]).all()


def test_far_flat_ground_is_no_edge_but_a_rocks_outline_is(pair):
    """Ground seen at a grazing angle far off: its range changes fast from row to row (more
    than 1 % a pixel beyond about 7 m) but evenly, and a keypoint there has a true range; a
    keypoint whose cell a step in range crosses (a rock's outline) has none, and one beside
    the step keeps its own."""
    _, rig, _ = pair
    rows, cols = 600, 800
    row_angle = np.arange(rows)[:, None] * 1e-3 + 0.02  # depression of each row, rad
    ground = np.broadcast_to(0.7 / np.sin(row_angle), (rows, cols)).copy()  # camera 0.7 m up
    far = np.array([[400.3, 10.6]])  # row 10: 23 m off, 3 % nearer a row down
    assert abs(ground[11, 400] - ground[10, 400]) / ground[10, 400] > 0.01
    point, jump = true_points(far, ground, rig)
    true_range = np.linalg.norm(point - rig.left.center, axis=1)
    assert jump[0] < 0.3 * EDGE_JUMP * true_range[0]
    assert np.isfinite(off_edges(point, jump, rig.left.center)).all()
    outlined = ground.copy()
    outlined[:, 402:] -= 0.5  # a rock's face 0.5 m nearer than the ground, from column 402
    point, jump = true_points(np.array([[401.5, 10.6]]), outlined, rig)  # its cell: 401-402
    assert jump[0] == pytest.approx(0.5, rel=0.05)
    assert np.isnan(off_edges(point, jump, rig.left.center)).all()
    for column in (400.5, 402.5):  # cells beside the step, on the ground and on the rock
        point, jump = true_points(np.array([[column, 10.6]]), outlined, rig)
        assert np.isfinite(off_edges(point, jump, rig.left.center)).all()
        expected = outlined[10:12, int(column) : int(column) + 2].mean()
        assert np.linalg.norm(point - rig.left.center) == pytest.approx(expected, rel=0.01)


def test_splits_are_by_pair_stable_and_near_their_shares():
    ids = [f"pair-{k}" for k in range(2000)]
    splits = [split_of(i) for i in ids]
    assert splits == [split_of(i) for i in ids]
    shares = Counter(splits)
    assert abs(shares["train"] / 2000 - 0.7) < 0.04 and abs(shares["test"] / 2000 - 0.15) < 0.03
