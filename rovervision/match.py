"""Stage 4's science: SIFT keypoints inside the detected boxes, matched left to right.

SIFT runs on a crop of each box (with a margin), not on a masked whole frame: a mask gives
the same keypoints but still builds the whole image pyramid. Each box keeps its strongest
keypoints (`max_keypoints`), chosen before descriptors are computed: a descriptor costs more
than the pyramid of a small crop. A crop longer than `max_crop_px` is shrunk to that first:
the pyramid grows with the crop's area (SIFT doubles it first), and a large box is mostly a
near object, whose range error per pixel of disparity is small (benchmarks/README.md has
what it saves and what it costs in accuracy).
Descriptors are brute-force matched both ways (a match stands only if each keypoint is the
other's best), each pair of pixels kept once (SIFT can give one location twice, with two
orientations), then checked against the camera models: the two rays must nearly meet
(their miss distance, seen from the left camera, under `max_epipolar_px`) in front of both
cameras within the range bracket. A left box is paired with the right box that holds most
of its surviving matches, each right box once. Objects left with fewer than `min_matches`
are dropped and counted by reason, as VICAR's marsxyz prints its rejection table.
Last, each kept match's right keypoint is moved to where the left keypoint's window lies in
the full-size right image (Lucas-Kanade, from SIFT's location): SIFT locates each keypoint
on its own, at its blob's scale and on a shrunk crop, so the two ends of a match miss the same
point by a fraction of a pixel that the far field's few pixels of disparity cannot afford.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass, field

import cv2
import numpy as np

from rovervision.camera import CameraModel, StereoRig, triangulate
from rovervision.detect import Detection, Lap, no_lap, to_grey8

# why an object was dropped
NO_KEYPOINTS = "no_keypoints"  # SIFT found too few keypoints in the left box
OUTSIDE_OVERLAP = "outside_overlap"  # the box cannot be seen by the right camera
NO_RIGHT_BOX = "no_right_box"  # no right detection where the box can appear
FEW_MATCHES = "few_matches"  # fewer than min_matches survived the checks
REASONS = (NO_KEYPOINTS, OUTSIDE_OVERLAP, NO_RIGHT_BOX, FEW_MATCHES)

# the steps match_objects tells its `lap` (perceive's profile)
STEP_REACH = "match: where each box can appear"
STEP_CROPS = "match: box crops"
STEP_SIFT = "match: SIFT keypoints + descriptors"
STEP_MUTUAL = "match: mutual best"
STEP_GEOMETRY = "match: geometric check"
STEP_PAIRING = "match: box pairing"
STEP_REFINE = "match: keypoint refinement"


@dataclass(frozen=True)
class MatchConfig:
    """Crop margin, the geometric check and the minimum support of an object."""

    margin_px: int = 8
    max_epipolar_px: float = 1.5
    min_range_m: float = 0.3
    max_range_m: float = 200.0
    min_matches: int = 4
    max_keypoints: int = 32  # per box, the strongest: descriptors are most of SIFT's time
    max_crop_px: int = 64  # a longer crop is shrunk to this before SIFT
    # the window (full-size px) a right keypoint is refined on (None: SIFT's location)...
    refine_window_px: int | None = 7
    # ...and the farthest a refinement may move it: a window that slid farther has no texture
    # to hold it, and SIFT's location stands
    max_refine_px: float = 3.0

    def __post_init__(self) -> None:
        if self.refine_window_px is not None and self.refine_window_px < 3:
            raise ValueError(f"refine_window_px must be 3 or more, got {self.refine_window_px}")


@dataclass(frozen=True)
class MatchedObject:
    """One object seen in both images: its boxes and its matched keypoints (pixels)."""

    left: int  # index into the left detections
    right: int  # index into the right detections
    px_left: np.ndarray  # (N, 2) x, y in the left image
    px_right: np.ndarray  # (N, 2) in the right image


@dataclass(frozen=True)
class PairMatches:
    """The objects of a pair that were matched, and how many were dropped, by reason."""

    objects: list[MatchedObject]
    rejected: dict[str, int] = field(default_factory=dict)


@dataclass(frozen=True)
class _Keypoints:
    xy: np.ndarray  # (N, 2)
    descriptors: np.ndarray  # (N, 128) float32


_NO_KEYPOINTS = _Keypoints(np.zeros((0, 2)), np.zeros((0, 128), np.float32))


@dataclass(frozen=True)
class BoxCrop:
    """The pixels SIFT sees for a box, and how their pixels map back to the image's."""

    pixels: np.ndarray  # the crop, shrunk to `max_crop_px` where longer
    x0: int  # the crop's corner in the image
    y0: int
    size: tuple[int, int]  # (width, height) of the crop before shrinking

    @property
    def shrunk(self) -> bool:
        return self.pixels.shape[1] != self.size[0] or self.pixels.shape[0] != self.size[1]

    def to_image(self, xy: np.ndarray) -> np.ndarray:
        """Crop pixels (JPL: pixel centres) in full-image pixels."""
        if self.shrunk:  # pixel centres: x = (x' + 0.5) * width / width' - 0.5
            width, height = self.size
            xy = (xy + 0.5) * (width / self.pixels.shape[1], height / self.pixels.shape[0]) - 0.5
        return xy + (self.x0, self.y0)


def box_crop(image: np.ndarray, box: tuple[float, ...], conf: MatchConfig) -> BoxCrop | None:
    """The crop around `box` (with the margin) that SIFT runs on, or None where a side is
    under 8 px: no keypoints are looked for there."""
    height, width = image.shape[:2]
    x0 = max(0, int(np.floor(box[0])) - conf.margin_px)
    y0 = max(0, int(np.floor(box[1])) - conf.margin_px)
    x1 = min(width, int(np.ceil(box[2])) + conf.margin_px)
    y1 = min(height, int(np.ceil(box[3])) + conf.margin_px)
    crop = image[y0:y1, x0:x1]
    if crop.shape[0] < 8 or crop.shape[1] < 8:
        return None
    height, width = crop.shape[:2]
    scale = min(1.0, conf.max_crop_px / max(height, width))
    if scale < 1.0:
        size = (max(1, round(width * scale)), max(1, round(height * scale)))
        crop = cv2.resize(crop, size, interpolation=cv2.INTER_AREA)
    return BoxCrop(crop, x0, y0, (width, height))


def crop_keypoints(sift: cv2.SIFT, crop: BoxCrop | None) -> _Keypoints:
    """SIFT keypoints of a box crop, in full-image pixels."""
    if crop is None:
        return _NO_KEYPOINTS
    keypoints, descriptors = sift.detectAndCompute(crop.pixels, None)
    if descriptors is None or not keypoints:
        return _NO_KEYPOINTS
    return _Keypoints(
        crop.to_image(cv2.KeyPoint_convert(keypoints).astype(np.float64)), descriptors
    )


def box_keypoints(
    sift: cv2.SIFT, image: np.ndarray, box: tuple[float, ...], conf: MatchConfig
) -> _Keypoints:
    """SIFT keypoints of the crop around `box`, in full-image pixels (JPL: pixel centres)."""
    return crop_keypoints(sift, box_crop(image, box, conf))


def _reaches(
    left: CameraModel,
    right: CameraModel,
    boxes: Sequence[Detection],
    right_size: tuple[int, int],
    conf: MatchConfig,
) -> list[np.ndarray | None]:
    """Per left box, the right-image rectangle (x0, y0, x1, y1) where it can appear (its
    corners and centre seen between the range bracket's ends) in a right image of
    `right_size` (width, height), or None: one projection for all boxes."""
    if not boxes:
        return []
    x0, y0, x1, y1 = np.array([d.box for d in boxes]).T
    corners = np.stack(
        [
            np.stack([x0, y0], 1),
            np.stack([x1, y0], 1),
            np.stack([x0, y1], 1),
            np.stack([x1, y1], 1),
            np.stack([(x0 + x1) / 2, (y0 + y1) / 2], 1),
        ],
        axis=1,
    ).reshape(-1, 2)
    origins, directions = left.unproject(corners)
    ranges = np.array([conf.min_range_m, conf.max_range_m])
    points = origins[:, None, :] + ranges[None, :, None] * directions[:, None, :]
    projected = right.project(points.reshape(-1, 3)).reshape(len(boxes), -1, 2)
    width, height = right_size
    regions: list[np.ndarray | None] = []
    for seen in projected:
        seen = seen[np.all(np.isfinite(seen), axis=1)]
        if seen.size == 0:
            regions.append(None)
            continue
        lo, hi = seen.min(axis=0), seen.max(axis=0)
        outside = hi[0] < -0.5 or hi[1] < -0.5 or lo[0] > width - 0.5 or lo[1] > height - 0.5
        regions.append(None if outside else np.array([lo[0], lo[1], hi[0], hi[1]]))
    return regions


def _overlapping(region: np.ndarray, boxes: np.ndarray, slack: float) -> np.ndarray:
    """Indices of the (x0, y0, x1, y1) `boxes` that come within `slack` of `region`."""
    return np.flatnonzero(
        ~(
            (boxes[:, 2] < region[0] - slack)
            | (boxes[:, 0] > region[2] + slack)
            | (boxes[:, 3] < region[1] - slack)
            | (boxes[:, 1] > region[3] + slack)
        )
    )


def _mutual(
    matcher: cv2.BFMatcher, left: _Keypoints, right: _Keypoints
) -> tuple[np.ndarray, np.ndarray]:
    """Indices of mutual-best descriptor pairs (each is the other's nearest), each pair of
    pixels once: SIFT gives a location one keypoint per dominant orientation, and copies on
    both sides match each other, which would count the same pixels twice."""
    if len(left.xy) == 0 or len(right.xy) == 0:
        return np.zeros(0, int), np.zeros(0, int)
    found = matcher.match(left.descriptors, right.descriptors)
    li = np.fromiter((m.queryIdx for m in found), int, len(found))
    ri = np.fromiter((m.trainIdx for m in found), int, len(found))
    pixels = np.hstack([left.xy[li], right.xy[ri]])
    first: dict[tuple[float, ...], int] = {}  # each pair of pixels -> where it first comes
    for index, row in enumerate(map(tuple, pixels.tolist())):
        first.setdefault(row, index)
    keep = np.fromiter(first.values(), int, len(first))
    return li[keep], ri[keep]


def geometric_inliers(
    rig: StereoRig, px_left: np.ndarray, px_right: np.ndarray, conf: MatchConfig
) -> np.ndarray:
    """Which matches the camera models accept: rays meeting in front, within the bracket,
    with a miss distance under `max_epipolar_px` as seen from the left camera."""
    if len(px_left) == 0:
        return np.zeros(0, bool)
    points, miss = triangulate(rig.left, rig.right, px_left, px_right)
    ranges = np.linalg.norm(points - rig.left.center, axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        miss_px = miss / ranges * rig.left.hs
        return (
            np.isfinite(ranges)
            & (ranges >= conf.min_range_m)
            & (ranges <= conf.max_range_m)
            & (miss_px <= conf.max_epipolar_px)
        )


@dataclass(frozen=True)
class _BoxMatches:
    """A left box's keypoints, the pooled keypoints of the right boxes it may be, which
    right box owns each, and the mutual-best pairs (indices into both)."""

    left: int
    mine: _Keypoints
    pool: _Keypoints
    owner: np.ndarray
    li: np.ndarray
    ri: np.ndarray


def _accepted_by_geometry(
    rig: StereoRig, boxes: list[_BoxMatches], conf: MatchConfig
) -> list[np.ndarray]:
    """Per left box, which of its mutual matches the camera models accept: one
    triangulation for all boxes of the pair."""
    if not boxes:
        return []
    px_left = np.concatenate([b.mine.xy[b.li] for b in boxes])
    px_right = np.concatenate([b.pool.xy[b.ri] for b in boxes])
    good = geometric_inliers(rig, px_left, px_right, conf)
    return np.split(good, np.cumsum([len(b.li) for b in boxes])[:-1])


def match_objects(
    left_image: np.ndarray,
    right_image: np.ndarray,
    left_boxes: Sequence[Detection],
    right_boxes: Sequence[Detection],
    rig: StereoRig,
    conf: MatchConfig | None = None,
    *,
    lap: Lap = no_lap,
) -> PairMatches:
    """The detected objects of a pair matched left to right, with their keypoint matches;
    `lap` is told each step as it ends (perceive's profile)."""
    conf = conf or MatchConfig()
    left_image, right_image = to_grey8(left_image), to_grey8(right_image)  # SIFT takes 8-bit
    # a model file need not say its image size (older CAHV files do not): the image does
    right_size = rig.right.image_size or (right_image.shape[1], right_image.shape[0])
    # the strongest keypoints, before descriptors; the precise upscale maps pixel x to 2x
    # (the default is off by a quarter pixel, which a shrunk crop would magnify)
    sift = cv2.SIFT_create(nfeatures=conf.max_keypoints, enable_precise_upscale=True)
    matcher = cv2.BFMatcher(cv2.NORM_L2, crossCheck=True)

    def keypoints_of(image: np.ndarray, box: Detection) -> _Keypoints:
        crop = box_crop(image, box.box, conf)
        lap(STEP_CROPS)
        found = crop_keypoints(sift, crop)
        lap(STEP_SIFT)
        return found

    right_points: dict[int, _Keypoints] = {}  # SIFT of a right box, once it is a candidate

    def keypoints_of_right(j: int) -> _Keypoints:
        if j not in right_points:
            right_points[j] = keypoints_of(right_image, right_boxes[j])
        return right_points[j]

    rejected: Counter[str] = Counter()
    mutual: list[_BoxMatches] = []
    right_xyxy = np.array([d.box for d in right_boxes], np.float64).reshape(-1, 4)
    regions = _reaches(rig.left, rig.right, left_boxes, right_size, conf)
    lap(STEP_REACH)
    for i, region in enumerate(regions):
        if region is None:
            rejected[OUTSIDE_OVERLAP] += 1
            continue
        near = [
            j
            for j in _overlapping(region, right_xyxy, conf.margin_px).tolist()
            if len(keypoints_of_right(j).xy)
        ]
        if not near:
            rejected[NO_RIGHT_BOX] += 1
            continue
        mine = keypoints_of(left_image, left_boxes[i])
        if len(mine.xy) < conf.min_matches:
            rejected[NO_KEYPOINTS] += 1
            continue
        pool = _pool([right_points[j] for j in near])
        owner = np.repeat(near, [len(right_points[j].xy) for j in near])
        mutual.append(_BoxMatches(i, mine, pool, owner, *_mutual(matcher, mine, pool)))
        lap(STEP_MUTUAL)
    accepted = _accepted_by_geometry(rig, mutual, conf)
    lap(STEP_GEOMETRY)
    objects = _pair_boxes(mutual, accepted, conf, rejected)
    lap(STEP_PAIRING)
    objects = refine_right(left_image, right_image, objects, rig, conf)
    lap(STEP_REFINE)
    return PairMatches(objects, {reason: rejected.get(reason, 0) for reason in REASONS})


def refine_right(
    left_image: np.ndarray,
    right_image: np.ndarray,
    objects: list[MatchedObject],
    rig: StereoRig,
    conf: MatchConfig,
) -> list[MatchedObject]:
    """The objects with each right keypoint where the left keypoint's window best fits the
    right image (pyramid-free Lucas-Kanade from SIFT's location, both images full size); a
    keypoint keeps SIFT's location where the fit fails, moves it more than `max_refine_px`, or
    leaves a match the camera models refuse (a window can slide along an edge)."""
    if conf.refine_window_px is None or not objects:
        return objects
    px_left = np.concatenate([o.px_left for o in objects])
    px_right = np.concatenate([o.px_right for o in objects])
    side = conf.refine_window_px
    found, status, _ = cv2.calcOpticalFlowPyrLK(
        left_image,
        right_image,
        px_left.astype(np.float32),
        px_right.astype(np.float32),
        winSize=(side, side),
        maxLevel=0,
        criteria=(cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 30, 0.01),
        flags=cv2.OPTFLOW_USE_INITIAL_FLOW,
    )
    found = found.astype(np.float64)
    trusted = status.ravel().astype(bool) & np.all(np.isfinite(found), axis=1)
    trusted &= np.linalg.norm(found - px_right, axis=1) <= conf.max_refine_px
    refined = np.where(trusted[:, None], found, px_right)
    refused = ~geometric_inliers(rig, px_left, refined, conf)
    refined[refused] = px_right[refused]
    parts = np.split(refined, np.cumsum([len(o.px_right) for o in objects])[:-1])
    return [
        MatchedObject(o.left, o.right, o.px_left, part)
        for o, part in zip(objects, parts, strict=True)
    ]


def _pool(points: list[_Keypoints]) -> _Keypoints:
    """The keypoints of several right boxes as one set (one match call for a left box)."""
    if len(points) == 1:
        return points[0]
    return _Keypoints(
        np.concatenate([p.xy for p in points]), np.concatenate([p.descriptors for p in points])
    )


def _pair_boxes(
    mutual: list[_BoxMatches],
    accepted: list[np.ndarray],
    conf: MatchConfig,
    rejected: Counter[str],
) -> list[MatchedObject]:
    """Each left box with the right box holding most of its accepted matches, strongest
    support first, each box once; what is left short of support is counted in `rejected`."""
    candidates = []  # (support, left index, right index, px_left, px_right)
    for box, good in zip(mutual, accepted, strict=True):
        li, ri = box.li[good], box.ri[good]
        if len(li) < conf.min_matches:
            rejected[FEW_MATCHES] += 1
            continue
        owners = box.owner[ri]
        for j, support in Counter(owners.tolist()).most_common():
            chosen = owners == j
            candidates.append(
                (support, box.left, j, box.mine.xy[li[chosen]], box.pool.xy[ri[chosen]])
            )
    objects, used_left, used_right = [], set(), set()
    for support, i, j, px_left, px_right in sorted(candidates, key=lambda c: (-c[0], c[1], c[2])):
        if i in used_left or j in used_right:
            continue
        if support < conf.min_matches:
            continue
        used_left.add(i)
        used_right.add(j)
        objects.append(MatchedObject(i, j, px_left, px_right))
    rejected[FEW_MATCHES] += len({c[1] for c in candidates} - used_left)  # lost its right box
    objects.sort(key=lambda o: o.left)
    return objects
