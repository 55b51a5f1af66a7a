"""The onboard path: one stereo pair in, the objects and their distances out, with nothing
but the core (no Prefect, no storage): CLAHE, detect, match, triangulate.

The per-stage times, and each stage's steps with their calls, are part of the result so that
a flight build (and benchmarks/perceive.py) can see where a frame's budget goes.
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

STAGES = ("enhance", "detect", "match", "triangulate")
STEP_CLAHE = "enhance: CLAHE"
STEP_TRIANGULATE = "triangulate: points and per-object medians"


@dataclass(frozen=True)
class StepTime:
    """One step of the chain in one pair: its milliseconds, and how many calls made them."""

    ms: float
    calls: int


class Stopwatch:
    """Times the steps of a chain: each lap closes the step it names, which ran since the
    lap before, so that interleaved steps (SIFT, then matching, box after box) add up."""

    def __init__(self) -> None:
        self.steps: dict[str, StepTime] = {}
        self._last = time.perf_counter()

    def lap(self, step: str) -> None:
        """Close `step`: a `rovervision.detect.Lap`, which the stages call as they go."""
        now = time.perf_counter()
        before = self.steps.get(step, StepTime(0.0, 0))
        self.steps[step] = StepTime(before.ms + (now - self._last) * 1e3, before.calls + 1)
        self._last = now

    def stage_ms(self) -> dict[str, float]:
        """Milliseconds per stage (the steps named "stage: ...") and for the whole pair."""
        ms = {
            stage: sum(t.ms for s, t in self.steps.items() if s.startswith(f"{stage}:"))
            for stage in STAGES
        }
        return ms | {"pair": sum(ms.values())}


@dataclass(frozen=True)
class Perception:
    """What one pair yielded: the objects table, the detections, the drops, stage times and
    the steps they were spent on."""

    objects: list[ObjectDistance]
    detections: tuple[list[Detection], list[Detection]]
    rejected: dict[str, int]
    milliseconds: dict[str, float] = field(default_factory=dict)
    steps: dict[str, StepTime] = field(default_factory=dict)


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
    watch = Stopwatch()
    enhanced = []
    for image in (left, right):
        enhanced.append(clahe(image))
        watch.lap(STEP_CLAHE)
    left_boxes, right_boxes = detector.detect(enhanced, lap=watch.lap)
    matches = match_objects(*enhanced, left_boxes, right_boxes, rig, match_conf, lap=watch.lap)
    objects = object_distances(matches.objects, left_boxes, right_boxes, rig, method)
    watch.lap(STEP_TRIANGULATE)
    return Perception(
        objects, (left_boxes, right_boxes), matches.rejected, watch.stage_ms(), watch.steps
    )
