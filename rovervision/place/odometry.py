"""Placing a site's frames by stereo visual odometry: each frame's pose from the one before,
through the earlier frame's own metric range map.

Keypoints of frame i's left image take their 3D position from frame i's fused range map
(metric, from the rig), and the same keypoints found in frame i+1's left image give a 2D-3D
problem that pycolmap's absolute pose estimator (LO-RANSAC, then refinement) solves for frame
i+1's camera. This is how rovers place themselves along a drive (MER's visual odometry); it
needs only the overlap of consecutive frames, where incremental SfM also needs a good
starting pair, which a rover driving along its cameras' axes often does not give. Poses
chain, so their errors add up along the traverse.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field

import cv2
import numpy as np
import pycolmap

from rovervision.place.colmap import OPENCV_SIFT_OFFSET_PX, ColmapCamera, colmap_camera
from rovervision.place.poses import FramePose, level_rotation
from rovervision.place.sfm import (
    PlaceConfig,
    Placement,
    SiteFrame,
    first_failure,
    placement_checks,
)

RATIO = 0.8  # Lowe's ratio test on the two nearest descriptors
Matcher = Callable[[np.ndarray, np.ndarray], np.ndarray]  # descriptors, descriptors -> (M, 2)


@dataclass(frozen=True)
class OdometryConfig:
    """How frames are matched and chained (tolerances and features as `PlaceConfig`'s)."""

    place: PlaceConfig = field(default_factory=PlaceConfig)
    max_error_m: float = 0.05  # keypoints whose range band is wider give no 3D point
    min_inliers: int = 30  # fewer 2D-3D inliers leave a frame unplaced
    max_reprojection_px: float = 2.0  # RANSAC's inlier threshold


def image_features(image: np.ndarray, max_features: int):
    """SIFT keypoints (N, 2) in JPL pixels of `image` and their descriptors (N, 128)."""
    found, descriptors = cv2.SIFT_create(nfeatures=max_features).detectAndCompute(image, None)
    if not found:
        return np.zeros((0, 2)), np.zeros((0, 128), np.float32)
    return np.array([k.pt for k in found], float) - OPENCV_SIFT_OFFSET_PX, descriptors


def images_features(images: Sequence[np.ndarray], max_features: int, threads: int = 1) -> list:
    """`image_features` of each image, `threads` images at a time: OpenCV's SIFT parallelizes
    only parts of its pyramid, and images side by side keep both cores busy (the features
    are the same either way)."""
    if threads <= 1 or len(images) < 2:
        return [image_features(image, max_features) for image in images]
    with ThreadPoolExecutor(threads) as pool:
        return list(pool.map(lambda image: image_features(image, max_features), images))


def _squared_distances(first: np.ndarray, second: np.ndarray) -> np.ndarray:
    """(len(first), len(second)) squared L2 distances from one float32 matrix product.

    SIFT descriptors are integers of norm about 512, so every sum here is an integer below
    2^24 and exact in float32: the distances are OpenCV BFMatcher's to the bit."""
    a, b = np.asarray(first, np.float32), np.asarray(second, np.float32)
    squared = a @ (-2.0 * b).T
    squared += np.einsum("ij,ij->i", a, a)[:, None]
    squared += np.einsum("ij,ij->i", b, b)[None, :]
    return np.maximum(squared, 0.0, out=squared)


def _ratio_passed(squared: np.ndarray) -> np.ndarray:
    """(K, 2) (row, nearest column) of the rows whose nearest column passes Lowe's ratio
    test against the second nearest, on the distances as BFMatcher rounds them (float32);
    `squared` is left as it was."""
    rows = np.arange(len(squared))
    nearest = np.argmin(squared, axis=1)
    best = squared[rows, nearest]
    squared[rows, nearest] = np.inf
    second = squared.min(axis=1)
    squared[rows, nearest] = best
    distance = np.sqrt(np.stack([best, second])).astype(np.float64)
    passed = np.flatnonzero(distance[0] < RATIO * distance[1])
    return np.column_stack([passed, nearest[passed]])


def mutual_matches(first: np.ndarray, second: np.ndarray) -> np.ndarray:
    """(M, 2) indices of mutual best matches that pass the ratio test: the matches of
    OpenCV's brute-force matcher (k=2, then back from the second's matched descriptors),
    where the way back takes only the matched descriptors' distances."""
    if len(first) < 2 or len(second) < 2:
        return np.zeros((0, 2), int)
    squared = _squared_distances(first, second)
    pairs = _ratio_passed(squared)
    backward = np.full(len(second), -1)
    candidates = np.unique(pairs[:, 1])
    # back from the matched columns only, as rows of their own (exact, so the same nearest
    # rows): numpy's argmin down the columns of the full matrix costs more than the product
    backward[candidates] = np.argmin(_squared_distances(second[candidates], first), axis=1)
    return pairs[backward[pairs[:, 1]] == pairs[:, 0]]


class MatchMemo:
    """`mutual_matches` that matches each (first, second) pair of descriptor arrays once, by
    identity: the adjustment matches again the consecutive left images odometry matched."""

    def __init__(self) -> None:
        self._found: dict[tuple[int, int], tuple[np.ndarray, np.ndarray, np.ndarray]] = {}

    def __call__(self, first: np.ndarray, second: np.ndarray) -> np.ndarray:
        key = (id(first), id(second))
        if key not in self._found:  # the arrays are held too, so no other array takes an id
            self._found[key] = (first, second, mutual_matches(first, second))
        return self._found[key][2]


def _points(frame: SiteFrame, ranges, errors, pixels: np.ndarray, max_error_m: float):
    """Rover-frame points of a frame's left pixels from its range map (NaN where none)."""
    cols, rows = np.rint(pixels[:, 0]).astype(int), np.rint(pixels[:, 1]).astype(int)
    height, width = ranges.shape
    inside = (cols >= 0) & (rows >= 0) & (cols < width) & (rows < height)
    r = np.full(len(pixels), np.nan)
    band = np.full(len(pixels), np.inf)
    r[inside], band[inside] = ranges[rows[inside], cols[inside]], errors[rows[inside], cols[inside]]
    r[~(band <= max_error_m)] = np.nan
    origins, directions = frame.rig.left.unproject(pixels)
    return origins + r[:, None] * directions


def _next_from(frame, following, camera, ranges, errors, features, conf: OdometryConfig, match):
    """rover_next_from_rover (4x4) and the inlier count, or (None, inliers) when unsure;
    `camera` is the COLMAP camera of the following frame's left model."""
    (px_a, desc_a), (px_b, desc_b) = features
    pairs = match(desc_a, desc_b)
    points = _points(frame, ranges, errors, px_a[pairs[:, 0]], conf.max_error_m)
    known = np.isfinite(points).all(axis=1)
    if known.sum() < conf.min_inliers:
        return None, int(known.sum())
    pixels = camera.colmap_pixels(px_b[pairs[known, 1]])
    options = pycolmap.AbsolutePoseEstimationOptions()
    options.ransac.max_error = conf.max_reprojection_px
    found = pycolmap.estimate_and_refine_absolute_pose(
        pixels, points[known], camera.camera, options
    )
    inliers = int(found["num_inliers"]) if found else 0
    if not found or inliers < conf.min_inliers:
        return None, inliers
    cam_from_rover_a = np.vstack([found["cam_from_world"].matrix(), [0, 0, 0, 1]])
    cam_from_rover_b = np.vstack([camera.cam_from_rig.matrix(), [0, 0, 0, 1]])
    return np.linalg.inv(cam_from_rover_b) @ cam_from_rover_a, inliers


def one_acquisition(before: SiteFrame, frame: SiteFrame) -> bool:
    """Both frames taken at the same moment (Mars 2020's tiles of one frame share their
    time to the millisecond), so at one rover pose."""
    return before.taken_at is not None and before.taken_at == frame.taken_at


def place_by_odometry(
    frames: Sequence[SiteFrame],
    range_maps: Sequence[tuple[np.ndarray, np.ndarray]],
    conf: OdometryConfig = OdometryConfig(),
    left_features: Sequence[tuple[np.ndarray, np.ndarray]] | None = None,
    match: Matcher = mutual_matches,
    left_cameras: Sequence[ColmapCamera] | None = None,
) -> Placement:
    """Poses of `frames` (in traverse order) chained from the first, whose frame is the
    site's (level by its inclinometer, yaw 0); `range_maps` are each frame's fused (range,
    band) maps of its left image; `left_features`, each left image's `image_features` where
    the caller has them (the adjustment uses them again), and `match` its matcher (a
    `MatchMemo` shared with the adjustment finds each pair of them once), and
    `left_cameras` each left model's `colmap_camera` where the caller made them. The chain
    stops at the first frame it cannot place: the registered check then fails with the
    share placed."""
    seconds = {"features": 0.0, "odometry": 0.0}
    if not frames:
        return Placement({}, np.empty((0, 3)), np.empty(0), (), False, "no frame to place", seconds)
    start = time.perf_counter()
    features = left_features or [image_features(f.left, conf.place.max_features) for f in frames]
    seconds["features"] = time.perf_counter() - start
    start = time.perf_counter()
    first = frames[0]
    site_from_rover = np.eye(4)
    site_from_rover[:3, :3] = level_rotation(first.pitch_deg or 0.0, first.roll_deg or 0.0)
    poses = {first.pair_id: FramePose(first.pair_id, site_from_rover[:3, :3], np.zeros(3))}
    tie_points = {}
    # linearizing a model takes up to half a second: once per rig
    cameras = dict(zip((f.rig for f in frames), left_cameras or ()))

    def camera_of(frame: SiteFrame):
        if frame.rig not in cameras:
            cameras[frame.rig] = colmap_camera(frame.rig.left)
        return cameras[frame.rig]

    for index in range(1, len(frames)):
        before, frame = frames[index - 1], frames[index]
        if one_acquisition(before, frame):
            # the tiles of one frame: their models are in the rover frame of one moment
            poses[frame.pair_id] = dataclasses.replace(poses[before.pair_id], pair_id=frame.pair_id)
            tie_points[frame.pair_id] = conf.place.min_tie_points
            tie_points.setdefault(before.pair_id, conf.place.min_tie_points)
            continue
        pair = (features[index - 1], features[index])
        step, inliers = _next_from(
            before, frame, camera_of(frame), *range_maps[index - 1], pair, conf, match
        )
        if step is None:  # the other way round: the later frame's ranges, the earlier's pixels
            back, back_inliers = _next_from(
                frame, before, camera_of(before), *range_maps[index], pair[::-1], conf, match
            )
            if back is not None:
                step, inliers = np.linalg.inv(back), back_inliers
        tie_points[frame.pair_id] = inliers
        tie_points.setdefault(before.pair_id, inliers)
        if step is None:
            break
        site_from_rover = site_from_rover @ np.linalg.inv(step)
        poses[frame.pair_id] = FramePose(
            frame.pair_id, site_from_rover[:3, :3].copy(), site_from_rover[:3, 3].copy()
        )
    seconds["odometry"] = time.perf_counter() - start
    if len(frames) == 1:
        tie_points[first.pair_id] = conf.place.min_tie_points
    limits = dataclasses.replace(conf.place, min_tie_points=conf.min_inliers)
    checks = tuple(
        dataclasses.replace(c, name="inliers") if c.name == "tie_points" else c
        for c in placement_checks(frames, poses, tie_points, {}, limits)
    )
    reason = first_failure(checks)
    return Placement(poses, np.empty((0, 3)), np.empty(0), checks, not reason, reason, seconds)
