"""Stage 5's science: matched keypoints to 3D points, and per object its distance.

One interface, two methods: CAHV least squares (the closest approach of the two pixel
rays, `rovervision.camera.triangulate`) and the distance network (an ONNX model mapping
(x1, y1, x2, y2) to (X, Y, Z), served by onnxruntime). Per object the table of the paper's
figure 2: the median range from the left camera centre, the median X, Y, Z in the rig
frame, the range IQR, the keypoint count and (CAHV only) the median ray miss distance.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from rovervision.camera import StereoRig, triangulate
from rovervision.detect import Detection
from rovervision.match import MatchedObject

CAHV_METHOD = "cahv"


class PointMethod(Protocol):
    """A way to turn matched pixels into 3D points (rig frame, metres)."""

    name: str
    model_sha256: str | None

    def points(
        self, px_left: np.ndarray, px_right: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray | None]:
        """(N, 3) points, and (N,) ray miss distances where the method has them."""
        ...


@dataclass(frozen=True)
class CahvLeastSquares:
    """The rays of the two camera models, meeting (nearly) at the point."""

    rig: StereoRig
    name: str = CAHV_METHOD
    model_sha256: str | None = None

    def points(
        self, px_left: np.ndarray, px_right: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray | None]:
        return triangulate(self.rig.left, self.rig.right, px_left, px_right)


@dataclass(frozen=True)
class ObjectDistance:
    """One row of the objects table: what, where in each image, and how far."""

    match: int  # the object's index among the pair's matched objects (the match table's id)
    left: int
    right: int
    cls: str
    score: float
    box_left: tuple[float, float, float, float]
    box_right: tuple[float, float, float, float]
    n_keypoints: int
    range_m: float
    range_q25_m: float
    range_q75_m: float
    x_m: float
    y_m: float
    z_m: float
    miss_m: float  # median ray miss distance (NaN for a method without rays)
    method: str
    model_sha256: str | None
    beyond_training: bool = False  # the network was not trained at this distance


def object_distances(
    matches: Sequence[MatchedObject],
    left_boxes: Sequence[Detection],
    right_boxes: Sequence[Detection],
    rig: StereoRig,
    method: PointMethod,
) -> list[ObjectDistance]:
    """Per matched object, the robust (median) distance of its keypoints by `method`.

    All objects' keypoints go through the method in one call: a network pays its
    onnxruntime call once per pair, not once per object."""
    if not matches:
        return []
    bounds = np.cumsum([len(m.px_left) for m in matches])[:-1]
    points_all, miss_all = method.points(
        np.concatenate([m.px_left for m in matches]),
        np.concatenate([m.px_right for m in matches]),
    )
    per_object_miss = np.split(miss_all, bounds) if miss_all is not None else [None] * len(matches)
    found = []  # (index, match, its finite points, their miss distances)
    for index, (match, points, miss) in enumerate(
        zip(matches, np.split(points_all, bounds), per_object_miss, strict=True)
    ):
        finite = np.all(np.isfinite(points), axis=1)
        if finite.any():
            found.append((index, match, points[finite], miss[finite] if miss is not None else None))
    if not found:
        return []
    centres = np.array([np.median(points, axis=0) for _, _, points, _ in found])
    outside = getattr(method, "beyond_training", None)
    flagged = outside(centres, rig.left.center) if outside else np.zeros(len(found), bool)
    rows = []
    for (index, match, points, miss), (x, y, z), beyond in zip(
        found, centres, flagged, strict=True
    ):
        ranges = np.linalg.norm(points - rig.left.center, axis=1)
        q25, median, q75 = np.percentile(ranges, [25, 50, 75])
        left, right = left_boxes[match.left], right_boxes[match.right]
        rows.append(
            ObjectDistance(
                match=index,
                left=match.left,
                right=match.right,
                cls=left.cls,
                score=left.score,
                box_left=left.box,
                box_right=right.box,
                n_keypoints=len(points),
                range_m=float(median),
                range_q25_m=float(q25),
                range_q75_m=float(q75),
                x_m=float(x),
                y_m=float(y),
                z_m=float(z),
                miss_m=float(np.median(miss)) if miss is not None else float("nan"),
                method=method.name,
                model_sha256=method.model_sha256,
                beyond_training=bool(beyond),
            )
        )
    return rows
