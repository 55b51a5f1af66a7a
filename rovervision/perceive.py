"""The onboard path: one stereo pair in, the objects and their distances out, with nothing
but the core (no Prefect, no storage): CLAHE, detect, match, triangulate.

The per-stage times are part of the result so that a flight build (and
benchmarks/perceive.py) can see where a frame's budget goes.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from rovervision.camera import StereoRig
from rovervision.detect import Detection, Detector
from rovervision.distances import CahvLeastSquares, ObjectDistance, PointMethod, object_distances
from rovervision.enhance import clahe
from rovervision.match import MatchConfig, match_objects


@dataclass(frozen=True)
class Perception:
    """What one pair yielded: the objects table, the detections, the drops, stage times."""

    objects: list[ObjectDistance]
    detections: tuple[list[Detection], list[Detection]]
    rejected: dict[str, int]
    milliseconds: dict[str, float] = field(default_factory=dict)


def perceive_pair(
    left: np.ndarray,
    right: np.ndarray,
    rig: StereoRig,
    detector: Detector,
    method: PointMethod | None = None,
    match_conf: MatchConfig | None = None,
) -> Perception:
    """Objects and distances of one raw pair (grey, 8 or 16 bit), the nightly chain's science."""
    method = method or CahvLeastSquares(rig)
    times = {}
    start = time.perf_counter()
    enhanced = [clahe(image) for image in (left, right)]
    times["enhance"] = time.perf_counter()
    left_boxes, right_boxes = detector.detect(enhanced)
    times["detect"] = time.perf_counter()
    matches = match_objects(*enhanced, left_boxes, right_boxes, rig, match_conf)
    times["match"] = time.perf_counter()
    objects = object_distances(matches.objects, left_boxes, right_boxes, rig, method)
    times["triangulate"] = time.perf_counter()
    milliseconds, previous = {}, start
    for stage, stamp in times.items():
        milliseconds[stage] = (stamp - previous) * 1e3
        previous = stamp
    milliseconds["pair"] = (previous - start) * 1e3
    return Perception(objects, (left_boxes, right_boxes), matches.rejected, milliseconds)
