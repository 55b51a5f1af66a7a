"""The stages every flow begins with, as data: each flow runs a prefix of this list, then
its own stages, so the flows find each other's artifacts by the same configs and keys."""

from __future__ import annotations

from typing import Any

from roverpipeline.tasks import detect, enhance, ingest, match, triangulate
from roverpipeline.tasks._stage import Stage
from rovervision.archive.pairing import DEFAULT_WINDOW_S

# how many of the shared stages each flow runs before its own
INTAKE = 2  # ingest, enhance: what a training set labels
MATCHED = 4  # ... detect, match: the keypoints that anchor the range maps
OBJECTS = 5  # ... triangulate: the objects table


def shared_stages(
    count: int, pair_window_s: float = DEFAULT_WINDOW_S, detector: str | None = None
) -> list[tuple[Stage, Any]]:
    """The first `count` shared stages with their configs: the drop ingested (products paired
    within `pair_window_s`), enhanced, its objects detected (by the shipped detector unless
    `detector` names a model), matched and triangulated."""
    stages = [
        (ingest.stage, ingest.IngestConfig(pair_window_s=pair_window_s)),
        (enhance.stage, enhance.EnhanceConfig()),
        (detect.stage, detect.DetectConfig(model=detector) if detector else detect.DetectConfig()),
        (match.stage, match.MatchStageConfig()),
        (triangulate.stage, triangulate.TriangulateConfig()),
    ]
    return stages[:count]
