"""Placing a rendered traverse with pycolmap, against the renderer's truth."""

from __future__ import annotations

import dataclasses
import xml.etree.ElementTree as ET
from pathlib import Path

import cv2
import numpy as np
import pyarrow.parquet as pq
import pytest

from roverpipeline.synth.generate import SynthOptions, generate
from rovervision.camera.io import read_model
from rovervision.camera.rig import StereoRig
from rovervision.place.compare import compare_poses
from rovervision.place.poses import FramePose, attitude_deg, site_from_rover
from rovervision.place.sfm import (
    PlaceConfig,
    SiteFrame,
    first_failure,
    place_site,
    placement_checks,
)

# Supersampled: one ray a pixel aliases the regolith texture differently in every view,
# which leaves SIFT too few matches between frames (real optics band-limit the image).
OPTIONS = SynthOptions(sites=1, frames=4, seed=3, size=(512, 512), supersample=True)


@dataclasses.dataclass(frozen=True)
class Traverse:
    frames: list[SiteFrame]
    truth: dict[str, FramePose]
    rig: StereoRig
    root: Path


def _inclinometer(label: Path) -> tuple[float, float]:
    values = {
        element.tag.rsplit("}", 1)[-1]: float(element.text)
        for element in ET.parse(label).getroot().iter()
        if element.tag.rsplit("}", 1)[-1] in ("roll", "pitch")
    }
    return values["roll"], values["pitch"]


def load_traverse(root: Path) -> Traverse:
    models = [
        read_model(root / "truth" / "rig" / f"{s}.cahv", units="m") for s in ("left", "right")
    ]
    rig = StereoRig(*models)
    pngs = {p.stem: p for p in (root / "nav").rglob("*.png")}
    frames, truth = [], {}
    for row in pq.read_table(root / "truth" / "poses.parquet").to_pylist():
        left, right = (pngs[row[f"{side}_product"]] for side in ("left", "right"))
        roll, pitch = _inclinometer(left.with_suffix(".xml"))
        pair_id = row["left_product"]
        frames.append(
            SiteFrame(
                pair_id, cv2.imread(str(left), 0), cv2.imread(str(right), 0), rig, roll, pitch
            )
        )
        rotation = np.array(row["site_from_rover"]).reshape(3, 3)
        truth[pair_id] = FramePose(pair_id, rotation, np.array([row["x"], row["y"], row["z"]]))
    return Traverse(frames, truth, rig, root)


@pytest.fixture(scope="module")
def traverse(tmp_path_factory) -> Traverse:
    root = tmp_path_factory.mktemp("traverse")
    generate(root, OPTIONS)
    return load_traverse(root)


@pytest.fixture(scope="module")
def placement(traverse):
    return place_site(traverse.frames)


def test_every_frame_registers_and_every_check_passes(traverse, placement):
    assert placement.ok, placement.reason
    assert placement.reason == ""
    assert set(placement.poses) == {f.pair_id for f in traverse.frames}
    assert [c.name for c in placement.checks] == [
        "registered",
        "tie_points",
        "baseline",
        "attitude",
    ]
    assert all(c.passed for c in placement.checks)
    assert set(placement.seconds) == {"features", "matching", "mapping"}


def test_camera_centres_and_rotations_match_the_truth(traverse, placement):
    # Measured: centres within 0.6 mm, rotations within 0.05 degrees, Sim3 scale 1 +- 2e-5.
    result = compare_poses(placement.poses, traverse.truth, camera_offset=traverse.rig.left.center)
    assert result.missing == ()
    assert result.max_centre_error_mm < 5.0
    assert result.max_rotation_error_deg < 0.1
    assert abs(result.scale - 1.0) < 0.005
    assert result.path_length_m > 1.5
    assert result.max_centre_error_share < 0.005 / 1.5


def test_the_mapped_baseline_is_the_rigs(placement):
    baseline = next(c for c in placement.checks if c.name == "baseline")
    assert abs(baseline.value) < 0.005 and baseline.unit == "relative"


def test_the_site_frame_is_level_at_the_first_frame(traverse, placement):
    first = traverse.frames[0]
    pose = placement.poses[first.pair_id]
    np.testing.assert_allclose(pose.position, 0.0, atol=1e-12)
    yaw, pitch, roll = attitude_deg(pose.rotation)
    assert yaw == pytest.approx(0.0, abs=1e-9)
    assert pitch == pytest.approx(first.pitch_deg, abs=1e-9)
    assert roll == pytest.approx(first.roll_deg, abs=1e-9)


def test_the_points_lie_on_the_terrain_the_first_camera_saw(traverse, placement):
    first = traverse.frames[0]
    camera = placement.poses[first.pair_id].camera(traverse.rig.left)
    pixels = camera.project(placement.points)
    width, height = camera.image_size
    inside = np.all((pixels >= 0) & (pixels <= [width - 1, height - 1]), axis=1)
    ranges = np.load(traverse.root / "truth" / "frames" / f"{first.pair_id}.npz")["range"]
    cols, rows = np.round(pixels[inside]).astype(int).T
    truth = ranges[rows, cols]
    mapped = np.linalg.norm(placement.points[inside] - camera.center, axis=1)
    seen = np.isfinite(truth) & (np.abs(mapped - truth) < 0.5)  # not hidden behind a rock
    assert seen.sum() > 100
    assert np.median(np.abs(mapped[seen] - truth[seen]) / truth[seen]) < 0.01
    assert np.median(placement.point_errors) < 1.0


def test_a_frame_of_pure_noise_leaves_the_site_not_ok(traverse):
    rng = np.random.default_rng(0)
    noise = [rng.integers(0, 256, f.left.shape, dtype=np.uint8) for f in traverse.frames[:2]]
    frames = list(traverse.frames[:3])
    frames[2] = dataclasses.replace(frames[2], left=noise[0], right=noise[1])
    result = place_site(frames)
    assert not result.ok
    assert result.reason.startswith("registered check failed")
    assert frames[2].pair_id not in result.poses


def test_a_site_of_one_frame_is_not_placed(traverse):
    result = place_site(traverse.frames[:1])
    assert not result.ok and result.poses == {} and result.points.shape == (0, 3)
    assert result.reason == "a site needs at least 2 frames, got 1"


def test_images_that_do_not_fit_their_models_are_not_placed(traverse):
    frames = list(traverse.frames[:2])
    frames[1] = dataclasses.replace(frames[1], right=frames[1].right[:, :500])
    result = place_site(frames)
    assert not result.ok and "right image is 500x512" in result.reason


def test_repeated_pair_ids_are_not_placed(traverse):
    result = place_site([traverse.frames[0], traverse.frames[0]])
    assert not result.ok and result.reason.startswith("pair ids repeat")


def _synthetic_site(traverse, mapped_scale: float = 1.0, roll_error_deg: float = 0.0):
    """Frames, truth-like poses, tie points and mapped baselines for the checks alone."""
    frames = traverse.frames
    poses = {}
    for i, f in enumerate(frames):
        roll = f.roll_deg + (roll_error_deg if i == 2 else 0.0)
        rotation = site_from_rover(10.0 * i, f.pitch_deg, roll)
        poses[f.pair_id] = FramePose(f.pair_id, rotation, np.array([0.8 * i, 0.0, 0.0]))
    ties = {f.pair_id: 120 for f in frames}
    baselines = {f.pair_id: mapped_scale * f.rig.baseline for f in frames}
    return frames, poses, ties, baselines


def test_checks_pass_a_consistent_placement(traverse):
    checks = placement_checks(*_synthetic_site(traverse))
    assert all(c.passed for c in checks) and first_failure(checks) == ""


def test_a_wrong_scale_fails_the_baseline_check(traverse):
    checks = placement_checks(*_synthetic_site(traverse, mapped_scale=1.35))
    baseline = next(c for c in checks if c.name == "baseline")
    assert not baseline.passed and baseline.value == pytest.approx(0.35)
    assert first_failure(checks) == (
        "baseline check failed: 0.35 relative, tolerance 0.005 relative"
    )


def test_a_tilted_frame_fails_the_attitude_check(traverse):
    checks = placement_checks(*_synthetic_site(traverse, roll_error_deg=1.5))
    attitude = next(c for c in checks if c.name == "attitude")
    assert not attitude.passed and attitude.value == pytest.approx(1.5)


def test_a_weakly_tied_or_missing_frame_fails(traverse):
    frames, poses, ties, baselines = _synthetic_site(traverse)
    ties[frames[1].pair_id] = 12
    checks = placement_checks(frames, poses, ties, baselines)
    assert first_failure(checks).startswith("tie_points check failed: 12 points")
    del poses[frames[3].pair_id]
    checks = placement_checks(frames, poses, ties, baselines, PlaceConfig(min_tie_points=10))
    assert first_failure(checks) == "registered check failed: 0.75 share, tolerance 1 share"


def test_frames_without_inclinometer_values_skip_the_attitude_check(traverse):
    frames, poses, ties, baselines = _synthetic_site(traverse)
    frames = [dataclasses.replace(f, roll_deg=None, pitch_deg=None) for f in frames]
    assert [c.name for c in placement_checks(frames, poses, ties, baselines)] == [
        "registered",
        "tie_points",
        "baseline",
    ]


def _moved(poses: dict[str, FramePose], rotation, translation, scale=1.0) -> dict[str, FramePose]:
    return {
        k: FramePose(k, rotation @ p.rotation, scale * (rotation @ p.position) + translation)
        for k, p in poses.items()
    }


def test_compare_poses_sees_through_a_rigid_motion(traverse):
    moved = _moved(traverse.truth, site_from_rover(73.0, 2.0, -1.0), np.array([5.0, -2.0, 0.3]))
    result = compare_poses(moved, traverse.truth, camera_offset=traverse.rig.left.center)
    assert result.pair_ids == tuple(traverse.truth) and result.missing == ()
    np.testing.assert_allclose(result.centre_errors_mm, 0.0, atol=1e-9)
    np.testing.assert_allclose(result.rotation_errors_deg, 0.0, atol=1e-5)
    assert result.scale == pytest.approx(1.0)
    centres = np.array(
        [p.to_site(traverse.rig.left.center[None])[0] for p in traverse.truth.values()]
    )
    assert result.path_length_m == pytest.approx(
        np.linalg.norm(np.diff(centres, axis=0), axis=1).sum()
    )


def test_compare_poses_reports_errors_scale_and_missing_frames(traverse):
    ids = list(traverse.truth)
    scaled = _moved(traverse.truth, np.eye(3), np.zeros(3), scale=1.01)
    assert compare_poses(scaled, traverse.truth).scale == pytest.approx(1 / 1.01)
    shifted = dict(traverse.truth)
    off = shifted[ids[1]]
    shifted[ids[1]] = FramePose(off.pair_id, off.rotation, off.position + [0.0, 0.0, 0.02])
    del shifted[ids[3]]
    result = compare_poses(shifted, traverse.truth)
    assert result.missing == (ids[3],) and len(result.centre_errors_mm) == 3
    assert 10.0 < result.max_centre_error_mm < 20.0  # 20 mm, shared out by the best fit
    with pytest.raises(ValueError, match="share no frame"):
        compare_poses({}, traverse.truth)
