"""SIFT in boxes, matched both ways and checked by the camera models, then per-object
distances, on a synthetic pair whose truth gives the boxes and the distances."""

from __future__ import annotations

import dataclasses

import cv2
import numpy as np
import pyarrow.parquet as pq
import pytest

from roverpipeline.synth.generate import SynthOptions
from rovervision.camera import CAHV, StereoRig, read_model
from rovervision.detect import Detection
from rovervision.distances import CahvLeastSquares, object_distances
from rovervision.enhance import clahe
from rovervision.match import (
    REASONS,
    STEP_GEOMETRY,
    STEP_MUTUAL,
    STEP_PAIRING,
    STEP_REACH,
    STEP_REFINE,
    STEP_SIFT,
    MatchConfig,
    MatchedObject,
    box_crop,
    box_keypoints,
    crop_keypoints,
    geometric_inliers,
    match_objects,
    refine_right,
)


@pytest.fixture(scope="module")
def pair(synth_drop):
    """Left and right CLAHE frames, the rig, and truth boxes of objects seen by both cameras."""
    root = synth_drop(SynthOptions(sites=1, frames=1, seed=4))
    rig = StereoRig(
        read_model(root / "truth" / "rig" / "left.cahv", units="m"),
        read_model(root / "truth" / "rig" / "right.cahv", units="m"),
    )
    frames = {p.stem: p for p in (root / "nav" / "data").rglob("*.png")}
    rows = [
        o
        for o in pq.read_table(root / "truth" / "objects.parquet").to_pylist()
        if (o["left_visible_px"] or 0) > 200 and (o["right_visible_px"] or 0) > 200
    ]
    images = [
        clahe(cv2.imread(str(frames[rows[0][f"{side}_product"]]), cv2.IMREAD_UNCHANGED))
        for side in ("left", "right")
    ]

    def boxes(side):
        return [
            Detection(
                o["class"],
                0.9,
                o[f"{side}_x0"],
                o[f"{side}_y0"],
                o[f"{side}_x1"] + 1,
                o[f"{side}_y1"] + 1,
            )
            for o in rows
        ]

    return images, rig, boxes("left"), boxes("right"), rows


def test_keypoints_come_from_the_box_in_full_image_pixels(pair):
    (left, _), _, boxes, _, _ = pair
    sift = cv2.SIFT_create()
    conf = MatchConfig(margin_px=8, max_crop_px=4096)  # full resolution, as the frame's SIFT
    box = max(boxes, key=lambda d: (d.x1 - d.x0) * (d.y1 - d.y0))
    found = box_keypoints(sift, left, box.box, conf)
    assert len(found.xy) > 4 and found.descriptors.shape == (len(found.xy), 128)
    assert (found.xy[:, 0] >= box.x0 - 8).all() and (found.xy[:, 0] <= box.x1 + 8).all()
    assert (found.xy[:, 1] >= box.y0 - 8).all() and (found.xy[:, 1] <= box.y1 + 8).all()
    whole, _ = sift.detectAndCompute(left, None)  # the same keypoints as SIFT on the frame
    whole_xy = np.array([k.pt for k in whole], np.float32)
    inner = found.xy[
        (found.xy[:, 0] > box.x0 + 4)
        & (found.xy[:, 0] < box.x1 - 4)
        & (found.xy[:, 1] > box.y0 + 4)
        & (found.xy[:, 1] < box.y1 - 4)
    ]
    # each one's nearest frame keypoint by OpenCV: the largest box spans the frame, and numpy's
    # 11,000 x 16,000 distances took 20 s here
    nearest = cv2.BFMatcher(cv2.NORM_L2).match(inner.astype(np.float32), whole_xy)
    assert len(nearest) == len(inner) and np.median([m.distance for m in nearest]) < 0.5


def test_a_long_crop_is_shrunk_and_its_keypoints_mapped_back():
    """Blobs at known sub-pixel centres in a 340 px box: SIFT on the crop shrunk to 64 px
    finds them (fewer) where they are in the full image, as SIFT at full resolution does,
    without the quarter-pixel shift of OpenCV's default upscale (which shrinking magnifies)."""
    yy, xx = np.mgrid[0:420, 0:420].astype(np.float64)
    centres = np.array([[70.3 + 90 * i, 65.8 + 95 * j] for i in range(4) for j in range(4)])
    image = np.full((420, 420), 30.0)
    for cx, cy in centres:
        image += 180 * np.exp(-((xx - cx) ** 2 + (yy - cy) ** 2) / (2 * 9.0**2))
    image = np.clip(image, 0, 255).astype(np.uint8)
    box = (40.0, 40.0, 380.0, 380.0)
    sift = cv2.SIFT_create(enable_precise_upscale=True)
    shrunk = MatchConfig().max_crop_px
    assert shrunk < 340  # the default shrinks this box, about 5.6 times
    # a shifted mapping would be off by >= 0.25 px at full resolution, 1.4 px shrunk
    for longest, blobs, bias in ((shrunk, 4, 0.15), (4096, len(centres), 0.05)):
        found = box_keypoints(sift, image, box, MatchConfig(max_crop_px=longest))
        nearest = np.linalg.norm(found.xy[:, None] - centres[None], axis=2).argmin(axis=1)
        offsets = found.xy - centres[nearest]
        on_blob = np.linalg.norm(offsets, axis=1) < 3.0  # a few large-scale ones lie between
        assert on_blob.mean() > 0.8 and len(set(nearest[on_blob].tolist())) >= blobs
        assert np.all(np.abs(np.median(offsets[on_blob], axis=0)) < bias)
        assert np.max(np.linalg.norm(offsets[on_blob], axis=1)) < 0.5


def test_objects_pair_with_their_own_right_box_and_truthful_distances(pair):
    (left, right), rig, left_boxes, right_boxes, rows = pair
    result = match_objects(left, right, left_boxes, right_boxes, rig)
    assert set(result.rejected) == set(REASONS)
    assert len(result.objects) + sum(result.rejected.values()) == len(left_boxes)
    assert len(result.objects) >= 0.6 * len(left_boxes)
    assert all(o.left == o.right for o in result.objects)  # truth boxes share an order
    assert all(len(o.px_left) >= 4 for o in result.objects)
    found = object_distances(result.objects, left_boxes, right_boxes, rig, CahvLeastSquares(rig))
    errors = [
        abs(d.range_m - rows[d.left]["left_median_range_m"]) / rows[d.left]["left_median_range_m"]
        for d in found
        if 1.0 <= rows[d.left]["left_median_range_m"] <= 10.0
    ]
    assert len(errors) >= 5 and np.median(errors) < 0.02
    for d in found:
        assert d.range_q25_m <= d.range_m <= d.range_q75_m and d.method == "cahv"
        # the rays meet to under a pixel as the left camera sees it (the check allows 1.5)
        assert d.miss_m / d.range_m * rig.left.hs < 1.0 and d.n_keypoints >= 4
        assert np.hypot(np.hypot(d.x_m, d.y_m), d.z_m) == pytest.approx(d.range_m, rel=0.2)


def test_16_bit_frames_and_models_without_a_size_match_alike(pair):
    """Ingest takes 16-bit PNGs and CAHV files with no Dimensions line; both must match."""
    (left, right), rig, left_boxes, right_boxes, _ = pair
    want = match_objects(left, right, left_boxes, right_boxes, rig)
    deep = [image.astype(np.uint16) << 8 for image in (left, right)]
    sizeless = StereoRig(
        dataclasses.replace(rig.left, image_size=None),
        dataclasses.replace(rig.right, image_size=None),
    )
    for images, cameras in (((left, right), sizeless), (deep, rig)):
        got = match_objects(*images, left_boxes, right_boxes, cameras)
        assert got.rejected == want.rejected and len(got.objects) == len(want.objects) > 0
        for a, b in zip(got.objects, want.objects, strict=True):
            assert (a.left, a.right) == (b.left, b.right)
            np.testing.assert_array_equal(a.px_left, b.px_left)


def test_the_geometric_check_refuses_what_the_rig_cannot_see(pair):
    (left, right), rig, left_boxes, right_boxes, _ = pair
    point = np.array([[5.0, 0.3, 0.4]])  # 5 m ahead in the rig frame
    px_left, px_right = rig.left.project(point), rig.right.project(point)
    conf = MatchConfig()
    assert geometric_inliers(rig, px_left, px_right, conf).tolist() == [True]
    assert geometric_inliers(rig, px_left, px_right + [0, 6], conf).tolist() == [
        False
    ]  # off the epipolar line
    behind = np.array([[px_left[0, 0] + 50, px_right[0, 1]]])  # rays diverge: meet behind
    assert geometric_inliers(rig, px_left, behind, conf).tolist() == [False]
    swapped = match_objects(left, right, left_boxes[:5], right_boxes[5:10], rig)
    assert sum(swapped.rejected.values()) + len(swapped.objects) == 5
    assert len(swapped.objects) <= 1  # other objects' boxes hold no consistent matches


def test_a_box_the_right_camera_cannot_see_is_counted_outside_the_overlap(pair):
    (left, right), rig, _, right_boxes, _ = pair
    conf = MatchConfig(
        max_range_m=1.0
    )  # near objects only: the far left edge leaves the right frame
    edge = Detection("rock", 0.9, 0.0, 500.0, 20.0, 520.0)
    result = match_objects(left, right, [edge], right_boxes, rig, conf)
    assert result.rejected["outside_overlap"] == 1 and not result.objects


def test_each_box_keeps_its_strongest_keypoints(pair):
    (left, right), rig, boxes, right_boxes, _ = pair
    box = max(boxes, key=lambda d: (d.x1 - d.x0) * (d.y1 - d.y0))
    every = box_keypoints(cv2.SIFT_create(), left, box.box, MatchConfig())
    capped = box_keypoints(cv2.SIFT_create(nfeatures=8), left, box.box, MatchConfig())
    assert len(every.xy) > 8 and 0 < len(capped.xy) <= 9  # a tie at the cut may add one
    nearest = np.min(np.linalg.norm(capped.xy[:, None] - every.xy[None], axis=2), axis=1)
    assert np.all(nearest < 1e-3)  # a subset of the same keypoints, not others
    found = match_objects(left, right, boxes, right_boxes, rig, MatchConfig(max_keypoints=8))
    assert found.objects and all(len(o.px_left) <= 9 for o in found.objects)


def test_a_crop_maps_back_and_a_sliver_has_no_keypoints(pair):
    """box_keypoints is SIFT on box_crop's pixels mapped back by the crop; a crop with a
    side under 8 px is none, and gives no keypoints."""
    (left, _), _, boxes, _, _ = pair
    box = max(boxes, key=lambda d: (d.x1 - d.x0) * (d.y1 - d.y0))
    conf = MatchConfig()
    crop = box_crop(left, box.box, conf)
    assert crop.shrunk and max(crop.pixels.shape) == conf.max_crop_px
    sift = cv2.SIFT_create(nfeatures=conf.max_keypoints, enable_precise_upscale=True)
    np.testing.assert_array_equal(
        crop_keypoints(sift, crop).xy, box_keypoints(sift, left, box.box, conf).xy
    )
    corner = crop.to_image(np.array([[-0.5, -0.5]]))  # the crop's outer pixel edge
    np.testing.assert_allclose(corner, [[crop.x0 - 0.5, crop.y0 - 0.5]])
    far = crop.to_image(np.array([crop.pixels.shape[::-1]]) - 0.5)
    np.testing.assert_allclose(far, [[crop.x0 + crop.size[0] - 0.5, crop.y0 + crop.size[1] - 0.5]])
    sliver = MatchConfig(margin_px=0)
    assert box_crop(left, (100.0, 100.0, 106.0, 140.0), sliver) is None
    assert len(box_keypoints(sift, left, (100.0, 100.0, 106.0, 140.0), sliver).xy) == 0


def test_match_tells_its_steps_and_they_change_nothing(pair):
    (left, right), rig, left_boxes, right_boxes, _ = pair
    steps = []
    told = match_objects(left, right, left_boxes, right_boxes, rig, lap=steps.append)
    plain = match_objects(left, right, left_boxes, right_boxes, rig)
    assert told.rejected == plain.rejected and len(told.objects) == len(plain.objects)
    for a, b in zip(told.objects, plain.objects, strict=True):
        assert (a.left, a.right) == (b.left, b.right)
        np.testing.assert_array_equal(a.px_right, b.px_right)
    assert steps[0] == STEP_REACH and steps[-3:] == [STEP_GEOMETRY, STEP_PAIRING, STEP_REFINE]
    matched = len(left_boxes) - told.rejected["no_right_box"] - told.rejected["outside_overlap"]
    assert steps.count(STEP_MUTUAL) == matched - told.rejected["no_keypoints"]
    assert matched <= steps.count(STEP_SIFT) <= len(left_boxes) + len(right_boxes)


def _side_by_side(size: int = 200, focal: float = 200.0) -> StereoRig:
    """Two identical cameras 0.24 m apart along x: a shift of d px is a range of 48 / d m."""
    k = np.array([[focal, 0, (size - 1) / 2], [0, focal, (size - 1) / 2], [0, 0, 1]])
    return StereoRig(
        CAHV.from_krt(k, np.eye(3), np.zeros(3), image_size=(size, size)),
        CAHV.from_krt(k, np.eye(3), np.array([-0.24, 0, 0]), image_size=(size, size)),
    )


def _shifted_texture(shift_px: float, size: int = 200) -> tuple[np.ndarray, np.ndarray]:
    """A blurred noise texture and the same texture moved left by `shift_px` (sub-pixel), a
    flat grey band across its top 40 rows in both."""
    noise = np.random.default_rng(3).uniform(0, 255, (size, size)).astype(np.float32)
    left = cv2.GaussianBlur(noise, (0, 0), 2.0)
    left = cv2.normalize(left, None, 0, 255, cv2.NORM_MINMAX)
    move = np.float32([[1, 0, -shift_px], [0, 1, 0]])
    right = cv2.warpAffine(left, move, (size, size), flags=cv2.INTER_CUBIC)
    left[:40], right[:40] = 128, 128
    return left.astype(np.uint8), right.astype(np.uint8)


def test_each_right_keypoint_is_refined_to_its_left_window_and_an_unheld_one_stays():
    shift = 12.3
    left, right = _shifted_texture(shift)
    px_left = np.array([[60.0, 80.0], [120.4, 150.7], [90.2, 110.9], [100.0, 20.0]])
    sift_right = px_left - (shift, 0) + np.array([[0.8, -0.4], [-0.6, 0.5], [0.7, 0.3], [0.9, 0.2]])
    objects = [
        MatchedObject(0, 0, px_left[:2], sift_right[:2]),
        MatchedObject(1, 1, px_left[2:], sift_right[2:]),
    ]
    rig = _side_by_side()
    refined = refine_right(left, right, objects, rig, MatchConfig())
    assert [(o.left, o.right) for o in refined] == [(0, 0), (1, 1)]
    np.testing.assert_array_equal(refined[0].px_left, px_left[:2])
    textured = np.concatenate([refined[0].px_right, refined[1].px_right[:1]])
    # 0.5-1.0 px off to start; within 0.061 px after, measured
    np.testing.assert_allclose(textured, px_left[:3] - (shift, 0), atol=0.1)
    # the flat band holds no window: SIFT's location stands
    np.testing.assert_array_equal(refined[1].px_right[1], sift_right[3])
    # so does one that would have to move farther than max_refine_px
    near = refine_right(left, right, objects, rig, MatchConfig(max_refine_px=0.5))
    np.testing.assert_array_equal(near[0].px_right, sift_right[:2])
    off = refine_right(left, right, objects, rig, MatchConfig(refine_window_px=None))
    assert off is objects
    # where the camera models refuse the refined match (cameras one above the other: a
    # sideways shift is off every epipolar line), SIFT's location stands too
    above = StereoRig(rig.left, rig.left.moved(np.eye(3), [0.0, -0.24, 0.0]))
    refused = refine_right(left, right, objects, above, MatchConfig())
    np.testing.assert_array_equal(refused[0].px_right, sift_right[:2])
    with pytest.raises(ValueError, match="refine_window_px must be 3 or more"):
        MatchConfig(refine_window_px=2)
