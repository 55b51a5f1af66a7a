"""Odometry's features and matching: SIFT on images side by side as one at a time, the
mutual best matches of OpenCV's brute-force matcher, and each pair of images matched once."""

from __future__ import annotations

import cv2
import numpy as np

from rovervision.place import odometry
from rovervision.place.odometry import (
    RATIO,
    MatchMemo,
    image_features,
    images_features,
    mutual_matches,
)


def _opencv_mutual_matches(first: np.ndarray, second: np.ndarray) -> np.ndarray:
    """The matches as OpenCV's BFMatcher gives them: k=2 with the ratio test, then back."""
    matcher = cv2.BFMatcher(cv2.NORM_L2)
    forward = matcher.knnMatch(first, second, k=2)
    passed = [(a.queryIdx, a.trainIdx) for a, b in forward if a.distance < RATIO * b.distance]
    pairs = np.array(passed, int).reshape(-1, 2)
    candidates = np.unique(pairs[:, 1])
    backward = np.full(len(second), -1)
    back = matcher.match(second[candidates], first)
    backward[candidates[[m.queryIdx for m in back]]] = [m.trainIdx for m in back]
    return pairs[backward[pairs[:, 1]] == pairs[:, 0]]


def _grey(image: np.ndarray) -> np.ndarray:
    return cv2.normalize(image, None, 0, 255, cv2.NORM_MINMAX).astype(np.uint8)


def _texture(seed: int, size: int = 400) -> np.ndarray:
    noise = np.random.default_rng(seed).uniform(0, 255, (size, size)).astype(np.float32)
    return cv2.GaussianBlur(noise, (0, 0), 2.0)


def _views() -> tuple[np.ndarray, np.ndarray]:
    """Two overlapping views of one texture: shifted, turned and scaled a little."""
    texture = _texture(5)
    turn = cv2.getRotationMatrix2D((200, 200), 7.0, 1.05)
    turn[:, 2] += (12.0, -8.0)
    return _grey(texture), _grey(cv2.warpAffine(texture, turn, texture.shape[::-1]))


def test_the_matches_are_opencvs_brute_force_matches_both_ways():
    (_, first), (_, second) = (image_features(image, 1500) for image in _views())
    assert len(first) > 500 and len(second) > 500
    for a, b in ((first, second), (second, first)):
        expected = _opencv_mutual_matches(a, b)
        assert len(expected) > 100
        np.testing.assert_array_equal(mutual_matches(a, b), expected)


def test_unrelated_images_keep_few_matches_and_too_few_descriptors_none():
    (_, first), (_, other) = (image_features(_grey(_texture(seed)), 800) for seed in (6, 7))
    found = mutual_matches(first, other)
    np.testing.assert_array_equal(found, _opencv_mutual_matches(first, other))
    assert len(found) < 0.05 * len(first)
    assert mutual_matches(first[:1], other).shape == (0, 2)
    assert mutual_matches(first, other[:1]).shape == (0, 2)


def test_the_memo_matches_each_ordered_pair_once(monkeypatch):
    (_, first), (_, second) = (image_features(image, 800) for image in _views())
    calls = []

    def counted(a, b):
        calls.append((id(a), id(b)))
        return mutual_matches(a, b)

    monkeypatch.setattr(odometry, "mutual_matches", counted)
    memo = MatchMemo()
    once, again, back = memo(first, second), memo(first, second), memo(second, first)
    assert calls == [(id(first), id(second)), (id(second), id(first))] and again is once
    np.testing.assert_array_equal(once, mutual_matches(first, second))
    np.testing.assert_array_equal(back, mutual_matches(second, first))


def test_images_side_by_side_give_each_image_its_own_features():
    images = [*_views(), _grey(_texture(8))]
    alone = [image_features(image, 600) for image in images]
    for together in (images_features(images, 600, threads=2), images_features(images, 600)):
        assert len(together) == len(alone)
        for (px, descriptors), (px_alone, descriptors_alone) in zip(together, alone):
            np.testing.assert_array_equal(px, px_alone)
            np.testing.assert_array_equal(descriptors, descriptors_alone)
