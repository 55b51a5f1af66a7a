"""Stage 6's science: labelled keypoints for the distance network, over whole frames.

SIFT over both whole images (so the field of view and the 0.5-20 m range are covered, not
only the objects), mutual-best matched, checked by the camera models, and labelled with
their CAHV least-squares (X, Y, Z). Where a synthetic drop's truth is at hand, each
keypoint also gets its true point: the truth range interpolated at the keypoint and laid along
the left pixel's ray, with the jump in that range through the pixel cell it lies in, so that
evaluation can leave out keypoints on a depth edge, where no interpolation is right.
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


EDGE_JUMP = 0.01  # a keypoint whose true range jumps by this share of itself is on an edge


def true_points(
    px_left: np.ndarray, truth_range: np.ndarray, rig: StereoRig
) -> tuple[np.ndarray, np.ndarray]:
    """The true 3D point of each left keypoint, and the jump in true range through its cell.

    The range is interpolated between the 4 pixel centres around the keypoint (its cell) and
    laid along its own ray. The jump (`_jump`) is how far the range step across the cell
    differs from the steps beside it: a rock's outline through the cell shows as the step's
    size; ground seen far off at a grazing angle, whose range grows fast from row to row but
    evenly, as nearly nothing. (The spread of the 4 ranges would call flat ground beyond
    about 7 m an edge, and leave the far band little but rocks.) Point NaN where one of the 4 sees
    the sky; jump NaN where one of the 4x4 around it does."""
    height, width = truth_range.shape
    x = np.clip(px_left[:, 0], 0, width - 1)
    y = np.clip(px_left[:, 1], 0, height - 1)
    x0 = np.minimum(np.floor(x).astype(int), width - 2)
    y0 = np.minimum(np.floor(y).astype(int), height - 2)
    fx, fy = x - x0, y - y0
    r = truth_range.astype(np.float64)
    r[~(r > 0)] = np.nan  # sky: zero or not finite
    corners = np.stack([r[y0, x0], r[y0, x0 + 1], r[y0 + 1, x0], r[y0 + 1, x0 + 1]], axis=1)
    weights = np.stack([(1 - fx) * (1 - fy), fx * (1 - fy), (1 - fx) * fy, fx * fy], axis=1)
    ranges = np.sum(corners * weights, axis=1)
    origins, directions = rig.left.unproject(px_left)
    points = origins + ranges[:, None] * directions
    return points, _jump(r, y0, x0)


def _jump(r: np.ndarray, y0: np.ndarray, x0: np.ndarray) -> np.ndarray:
    """How far the range step across the keypoint's cell (rows y0, y0+1 and columns x0,
    x0+1) differs from the steps beside it, on both sides (one where the image ends): a
    step through the cell differs from both, a step beside it from one only, and even
    ground, however steep its range, from neither. The largest over the cell's two rows
    and two columns; NaN where a pixel of the 4x4 around it is NaN."""
    height, width = r.shape
    step = np.arange(-1, 3)
    rows = np.clip(y0[:, None] + step, 0, height - 1)  # (N, 4)
    cols = np.clip(x0[:, None] + step, 0, width - 1)
    block = r[rows[:, :, None], cols[:, None, :]]  # (N, 4, 4): [keypoint, row, column]

    def unlike_both_sides(steps: np.ndarray, before: np.ndarray, after: np.ndarray):
        """steps: (N, 3, 2), the steps before, across and after the cell, for its 2 lines."""
        ahead = np.abs(steps[:, 1] - steps[:, 0])
        behind = np.abs(steps[:, 1] - steps[:, 2])
        ahead = np.where(before[:, None], ahead, np.inf)  # no step before it: the image ends
        behind = np.where(after[:, None], behind, np.inf)
        both = np.minimum(ahead, behind)
        return np.where(np.isinf(both), np.abs(steps[:, 1]), both).max(axis=1)

    down = np.diff(block[:, :, 1:3], axis=1)  # (N, 3, 2): steps down the cell's 2 columns
    across = np.diff(block[:, 1:3, :], axis=2).transpose(0, 2, 1)  # along its 2 rows
    jump = np.maximum(
        unlike_both_sides(down, y0 >= 1, y0 + 2 <= height - 1),
        unlike_both_sides(across, x0 >= 1, x0 + 2 <= width - 1),
    )
    jump[np.isnan(block).any(axis=(1, 2))] = np.nan
    return jump


def off_edges(truth_xyz: np.ndarray, jump: np.ndarray, origin: np.ndarray) -> np.ndarray:
    """`truth_xyz` with NaN rows for the keypoints on a depth edge (or with no known jump):
    the true points evaluation may score against."""
    kept = truth_xyz.copy()
    true_range = np.linalg.norm(truth_xyz - origin, axis=1)
    with np.errstate(invalid="ignore"):
        kept[~(jump < EDGE_JUMP * true_range)] = np.nan
    return kept
