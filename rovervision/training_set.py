"""Stage 6's science: labelled keypoints for the distance network, over whole frames.

SIFT over both whole images (so the field of view and the 0.5-20 m range are covered, not
only the objects), mutual-best matched, checked by the camera models, and labelled with
their CAHV least-squares (X, Y, Z). Where a synthetic drop's truth is at hand, each
keypoint also gets its true point: the truth range along the left pixel's ray, taken at the
nearest pixel, with the spread of the range over the 3x3 pixels around it, so evaluation
can leave out keypoints that sit on a depth edge.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass

import cv2
import numpy as np

from rovervision.camera import StereoRig, triangulate
from rovervision.detect import to_grey8
from rovervision.match import MatchConfig, geometric_inliers

SPLITS = (("train", 0.7), ("val", 0.15), ("test", 0.15))


@dataclass(frozen=True)
class LabelConfig:
    """Keypoints per image, the geometric check and the range band kept."""

    grid: int = 16  # keypoints are kept cell by cell of a grid x grid partition of the frame
    per_cell: int = 24
    max_epipolar_px: float = 1.0
    min_range_m: float = 0.5
    max_range_m: float = 20.0


@dataclass(frozen=True)
class LabelledKeypoints:
    """Matched keypoints of one pair with their CAHV labels (rig frame, metres)."""

    px_left: np.ndarray  # (N, 2)
    px_right: np.ndarray  # (N, 2)
    xyz: np.ndarray  # (N, 3) CAHV least squares
    miss_m: np.ndarray  # (N,)


def _spread_keypoints(sift: cv2.SIFT, image: np.ndarray, conf: LabelConfig):
    """SIFT keypoints kept by strength within each grid cell, so the far field (a thin band
    of rows) is not crowded out by the texture of the near field; with descriptors."""
    keypoints = sift.detect(image, None)
    if not keypoints:
        return [], None
    height, width = image.shape[:2]
    cells: dict[tuple[int, int], list] = {}
    for k in keypoints:
        cell = (int(k.pt[1] * conf.grid / height), int(k.pt[0] * conf.grid / width))
        cells.setdefault(cell, []).append(k)
    kept = [
        k
        for cell in sorted(cells)
        for k in sorted(cells[cell], key=lambda k: -k.response)[: conf.per_cell]
    ]
    return sift.compute(image, kept)


def label_pair(
    left: np.ndarray, right: np.ndarray, rig: StereoRig, conf: LabelConfig | None = None
) -> LabelledKeypoints:
    """Whole-frame SIFT matches of a pair that the rig accepts, with their CAHV points."""
    conf = conf or LabelConfig()
    left, right = to_grey8(left), to_grey8(right)  # SIFT takes 8-bit; enhanced 16-bit data
    sift = cv2.SIFT_create()
    (kl, dl), (kr, dr) = (_spread_keypoints(sift, image, conf) for image in (left, right))
    empty = LabelledKeypoints(np.zeros((0, 2)), np.zeros((0, 2)), np.zeros((0, 3)), np.zeros(0))
    if dl is None or dr is None:
        return empty
    found = cv2.BFMatcher(cv2.NORM_L2, crossCheck=True).match(dl, dr)
    if not found:
        return empty
    pl = np.array([kl[m.queryIdx].pt for m in found], np.float64)
    pr = np.array([kr[m.trainIdx].pt for m in found], np.float64)
    check = MatchConfig(
        max_epipolar_px=conf.max_epipolar_px,
        min_range_m=conf.min_range_m,
        max_range_m=conf.max_range_m,
    )
    good = geometric_inliers(rig, pl, pr, check)
    pl, pr = pl[good], pr[good]
    xyz, miss = triangulate(rig.left, rig.right, pl, pr)
    order = np.lexsort((pl[:, 0], pl[:, 1]))  # a stable order: by line, then sample
    return LabelledKeypoints(pl[order], pr[order], xyz[order], miss[order])


def split_of(scene: str) -> str:
    """The split of a scene, from a hash of its id: the pair's left product id without its
    version, so a re-delivered product (version 2) stays in its split and a held-out pair
    never becomes a training pair as the archive grows."""
    fraction = int(hashlib.sha256(scene.encode()).hexdigest()[:8], 16) / 0x1_0000_0000
    edge = 0.0
    for name, share in SPLITS:
        edge += share
        if fraction < edge:
            return name
    return SPLITS[-1][0]


def true_points(
    px_left: np.ndarray, truth_range: np.ndarray, rig: StereoRig
) -> tuple[np.ndarray, np.ndarray]:
    """The true 3D point of each left keypoint and the range spread (max - min) of the four
    pixels around it. The range is interpolated between those pixel centres and laid along
    the keypoint's own ray; a large spread means a depth edge, where no interpolation is
    right. NaN where a neighbour sees the sky."""
    height, width = truth_range.shape
    x = np.clip(px_left[:, 0], 0, width - 1)
    y = np.clip(px_left[:, 1], 0, height - 1)
    x0 = np.minimum(np.floor(x).astype(int), width - 2)
    y0 = np.minimum(np.floor(y).astype(int), height - 2)
    fx, fy = x - x0, y - y0
    r = truth_range.astype(np.float64)
    corners = np.stack([r[y0, x0], r[y0, x0 + 1], r[y0 + 1, x0], r[y0 + 1, x0 + 1]], axis=1)
    weights = np.stack([(1 - fx) * (1 - fy), fx * (1 - fy), (1 - fx) * fy, fx * fy], axis=1)
    with np.errstate(invalid="ignore"):
        ranges = np.sum(corners * weights, axis=1)
        spread = corners.max(axis=1) - corners.min(axis=1)
    origins, directions = rig.left.unproject(px_left)
    points = origins + ranges[:, None] * directions
    sky = ~np.all(np.isfinite(corners) & (corners > 0), axis=1)
    points[sky] = np.nan
    spread[sky] = np.nan
    return points, spread
