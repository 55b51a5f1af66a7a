"""The nightly flow: a new archive drop in; products and pairs, their enhanced images, the
objects detected in them, their matched keypoints and their distances (`objects`) out."""

from __future__ import annotations

from dataclasses import asdict

from prefect import flow
from prefect.artifacts import create_table_artifact

from tasks.detect import DetectConfig, detect
from tasks.enhance import EnhanceConfig, enhance
from tasks.ingest import IngestConfig, ingest
from tasks.match import MatchStageConfig, match
from tasks.triangulate import TriangulateConfig, triangulate


@flow(name="nightly", log_prints=False)
def nightly(
    drop: str, store: str, pair_window_s: float = 120.0, detector: str | None = None
) -> dict:
    """Ingest `drop` (a folder or s3:// prefix holding nav/) into `store`, enhance its pairs,
    detect objects (the shipped detector unless `detector` names a model), match them left
    to right and triangulate their distances."""
    result = ingest(asdict(IngestConfig(pair_window_s=pair_window_s)), drop, store)
    enhanced = enhance(asdict(EnhanceConfig()), result["pairs"], store)
    detect_conf = DetectConfig(model=detector) if detector else DetectConfig()
    detections = detect(asdict(detect_conf), enhanced, store)
    matched = match(asdict(MatchStageConfig()), result["pairs"], enhanced, detections, store)
    objects = triangulate(
        asdict(TriangulateConfig()), result["pairs"], detections, matched["matches"], store
    )
    result = {
        **result,
        "enhanced": enhanced,
        "detections": detections,
        "matches": matched["matches"],
        "match_rejections": matched["rejections"],
        "objects": objects,
        "counts": {
            **result["counts"],
            "images_enhanced": enhanced["rows"],
            "detections": detections["rows"],
            "matched_keypoints": matched["matches"]["rows"],
            "objects": objects["rows"],
        },
    }
    rows = [{"outcome": name, "count": count} for name, count in sorted(result["counts"].items())]
    create_table_artifact(key="nightly-outcomes", table=rows, description=f"nightly run on {drop}")
    return result
