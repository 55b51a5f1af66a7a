"""OpenCV SIFT can return one location twice with different orientations; matched both ways,
the two copies give the same pixel pair twice. Each pixel pair of an object counts once."""

from __future__ import annotations

from collections import Counter

import cv2
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from roverpipeline.schemas import DETECTIONS
from roverpipeline.storage import IMAGE_PARTITIONS, open_store
from roverpipeline.synth.generate import SynthOptions
from roverpipeline.tasks import enhance, ingest, match, triangulate
from rovervision.camera import CAHV, StereoRig
from rovervision.detect import Detection
from rovervision.match import MatchConfig, box_keypoints, match_objects

DISPARITY_PX = 40


def _parallel_rig(size: int) -> StereoRig:
    """Two identical cameras 0.24 m apart along x: a plane 3 m ahead shifts 40 px."""
    focal = DISPARITY_PX * 3.0 / 0.24
    k = np.array([[focal, 0, (size - 1) / 2], [0, focal, (size - 1) / 2], [0, 0, 1]])
    return StereoRig(
        CAHV.from_krt(k, np.eye(3), np.zeros(3), image_size=(size, size)),
        CAHV.from_krt(k, np.eye(3), np.array([-0.24, 0, 0]), image_size=(size, size)),
    )


def _textured_plane(size: int) -> tuple[np.ndarray, np.ndarray]:
    """Left and right views of a textured plane facing the rig: right = left moved 40 px."""
    noise = np.random.default_rng(0).uniform(0, 255, (size, size + DISPARITY_PX))
    texture = cv2.GaussianBlur(noise.astype(np.float32), (0, 0), 3)
    texture = cv2.normalize(texture, None, 0, 255, cv2.NORM_MINMAX).astype(np.uint8)
    return texture[:, :size].copy(), texture[:, DISPARITY_PX:].copy()


def _pixel_pairs(px_left: np.ndarray, px_right: np.ndarray) -> list[tuple[float, ...]]:
    return [tuple(row) for row in np.hstack([px_left, px_right]).tolist()]


def test_a_location_sift_finds_twice_is_matched_once():
    size = 256
    left, right = _textured_plane(size)
    rig = _parallel_rig(size)
    left_box = Detection("rock", 0.9, 100, 100, 148, 148)
    right_box = Detection("rock", 0.9, 100 - DISPARITY_PX, 100, 148 - DISPARITY_PX, 148)
    conf = MatchConfig()
    sift = cv2.SIFT_create(nfeatures=conf.max_keypoints, enable_precise_upscale=True)
    found = box_keypoints(sift, left, left_box.box, conf)
    locations = Counter(map(tuple, found.xy.tolist()))
    assert max(locations.values()) > 1  # the case: SIFT gives some locations twice
    result = match_objects(left, right, [left_box], [right_box], rig, conf)
    (matched,) = result.objects
    pairs = _pixel_pairs(matched.px_left, matched.px_right)
    assert len(pairs) == len(set(pairs)) >= conf.min_matches
    assert np.allclose(matched.px_left - matched.px_right, (DISPARITY_PX, 0), atol=1e-3)


def _truth_detections(store, pairs_ref, enhanced_ref, truth: list[dict]):
    """The truth's boxes of objects both cameras see well, as a detections artifact."""
    rows = []
    for pair in store.read_table(pairs_ref).to_pylist():
        seen = [
            o
            for o in truth
            if o["left_product"] == pair["left_product_id"]
            and (o["left_visible_px"] or 0) > 200
            and (o["right_visible_px"] or 0) > 200
        ]
        for side in ("left", "right"):
            rows += [
                {
                    "pair_id": pair["pair_id"],
                    "side": side,
                    "product_id": pair[f"{side}_product_id"],
                    "version": 1,
                    "detection": index,
                    "class": o["class"],
                    "score": 0.9,
                    "x0": o[f"{side}_x0"],
                    "y0": o[f"{side}_y0"],
                    "x1": o[f"{side}_x1"] + 1,
                    "y1": o[f"{side}_y1"] + 1,
                    "model_sha256": "truth",
                    **{name: pair[name] for name in IMAGE_PARTITIONS},
                }
                for index, o in enumerate(seen)
            ]
    with store.writer(
        "detect",
        DETECTIONS,
        stage_version=1,
        params={"source": "truth boxes"},
        inputs=[enhanced_ref],
        partition_by=IMAGE_PARTITIONS,
    ) as out:
        out.write(pa.Table.from_pylist(rows, schema=DETECTIONS.schema))
    return out.ref


@pytest.mark.slow
def test_the_match_table_holds_each_pixel_pair_once_and_objects_count_them(synth_drop, tmp_path):
    """Seed 4's frame, whose boxes give 11 of their 188 mutual-best pixel pairs twice (the
    drop tests/test_match.py renders)."""
    drop = synth_drop(SynthOptions(sites=1, frames=1, seed=4))
    store = open_store(str(tmp_path / "store"))
    pairs = ingest.stage.execute(ingest.IngestConfig(), {"drop": str(drop)}, store).outputs["pairs"]
    enhanced = enhance.stage.execute(enhance.EnhanceConfig(), {"pairs": pairs}, store).outputs[
        "enhanced"
    ]
    truth = pq.read_table(drop / "truth" / "objects.parquet").to_pylist()
    detections = _truth_detections(store, pairs, enhanced, truth)
    inputs = {"pairs": pairs, "enhanced": enhanced, "detections": detections}
    matches = match.stage.execute(match.MatchStageConfig(), inputs, store).outputs["matches"]
    inputs = {"pairs": pairs, "detections": detections, "matches": matches}
    cahv = triangulate.TriangulateConfig(method="cahv")
    objects = store.read_table(triangulate.stage.execute(cahv, inputs, store).outputs["objects"])
    columns = ["pair_id", "object", "x_left", "y_left", "x_right", "y_right"]
    table = store.read_table(matches, columns).to_pylist()
    rows = Counter(tuple(row[c] for c in columns) for row in table)
    assert sum(rows.values()) > 100 and max(rows.values()) == 1
    per_object = Counter(key[:2] for key in rows)
    assert {(o["pair_id"], o["object"]): o["n_keypoints"] for o in objects.to_pylist()} == dict(
        per_object
    )
