"""The ground check: the plane under a pair's keypoints, and what it says of the rig."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from roverpipeline.synth.generate import SynthOptions, generate
from rovervision.camera import StereoRig, read_model
from rovervision.enhance import clahe
from rovervision.ground import GroundConfig, check_ground, fit_ground


def test_the_plane_of_most_points_is_found_among_rocks():
    rng = np.random.default_rng(2)
    camera = np.array([0.0, 0.0, -1.5])  # z down, as a rover frame
    ground = np.column_stack([rng.uniform(1, 8, 400), rng.uniform(-3, 3, 400), np.zeros(400)])
    ground[:, 2] = 0.05 * ground[:, 0] + rng.normal(0, 0.01, 400)  # a 2.9 degree slope
    rocks = ground[:80] + np.array([0, 0, -0.4])  # points 0.4 m above it
    centre, normal, inliers = fit_ground(np.vstack([ground, rocks]), camera, GroundConfig())
    assert inliers[:400].mean() > 0.95 and inliers[400:].mean() < 0.05
    assert np.degrees(np.arccos(abs(normal[2]))) == pytest.approx(
        np.degrees(np.arctan(0.05)), abs=0.3
    )
    assert abs((camera - centre) @ normal) == pytest.approx(1.5 / np.sqrt(1 + 0.05**2), abs=0.01)


def test_too_few_points_make_no_plane():
    assert fit_ground(np.zeros((5, 3)), np.array([0, 0, -1.0]), GroundConfig()) is None


def test_on_a_rendered_pair_the_check_agrees_with_the_true_ground(tmp_path):
    generate(tmp_path, SynthOptions(sites=1, frames=1, seed=41, size=(512, 512)))
    calibration = tmp_path / "nav" / "calibration"
    rig = StereoRig(
        read_model(calibration / "ch3_nav_left_cahv.txt", units="mm"),
        read_model(calibration / "ch3_nav_right_cahv.txt", units="mm"),
    )
    left = next(tmp_path.glob("nav/data/calibrated/*/*_ncl_*.png"))
    right = next(tmp_path.glob("nav/data/calibrated/*/*_ncr_*.png"))
    images = [clahe(cv2.imread(str(p), cv2.IMREAD_UNCHANGED), 2.0, (8, 8)) for p in (left, right)]
    found = check_ground(images[0], images[1], rig)
    assert found.ok and found.n_inliers > 100 and found.baseline_m == pytest.approx(0.24, abs=0.01)
    with np.load(tmp_path / "truth" / "frames" / f"{left.stem}.npz") as truth:
        ranges = truth["range"]
    rows, cols = np.nonzero(np.isfinite(ranges))
    pick = np.random.default_rng(0).choice(len(rows), 5000, replace=False)
    origins, rays = rig.left.unproject(np.column_stack([cols[pick], rows[pick]]).astype(float))
    true_points = origins + ranges[rows[pick], cols[pick]][:, None] * rays
    centre, normal, _ = fit_ground(true_points, rig.left.center, GroundConfig())
    assert found.camera_height_m == pytest.approx(
        abs((rig.left.center - centre) @ normal), abs=0.03
    )
    assert abs(found.normal @ normal) > np.cos(np.radians(1.5))
