"""The match and triangulate stages on an ingested synthetic drop, fed the truth's boxes as
its detections artifact, so the distances can be held to the truth."""

from __future__ import annotations

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from roverpipeline.schemas import DETECTIONS, PAIRS
from roverpipeline.storage import IMAGE_PARTITIONS, open_store
from roverpipeline.synth.generate import SynthOptions
from roverpipeline.tasks import enhance, ingest, match, triangulate
from rovervision.distance_net import DistanceNetwork
from rovervision.match import REASONS
from rovervision.shipped import shipped_model


def _match(conf, store, pairs, enhanced, detections):
    """The match stage's (matches, rejections)."""
    inputs = {"pairs": pairs, "enhanced": enhanced, "detections": detections}
    made = match.stage.execute(conf, inputs, store).outputs
    return made["matches"], made["match_rejections"]


def _objects(conf, store, pairs, detections, matches):
    inputs = {"pairs": pairs, "detections": detections, "matches": matches}
    return triangulate.stage.execute(conf, inputs, store).outputs["objects"]


@pytest.fixture(scope="module")
def staged(synth_drop, tmp_path_factory):
    drop = synth_drop(SynthOptions(sites=1, frames=2, seed=4))
    store = open_store(str(tmp_path_factory.mktemp("distance-stages") / "store"))
    ingested = ingest.stage.execute(ingest.IngestConfig(), {"drop": str(drop)}, store).outputs
    inputs = {"pairs": ingested["pairs"]}
    enhanced = enhance.stage.execute(enhance.EnhanceConfig(), inputs, store).outputs["enhanced"]
    truth = pq.read_table(drop / "truth" / "objects.parquet").to_pylist()
    pairs = store.read_table(ingested["pairs"]).to_pylist()
    rows, truth_of = [], {}
    for pair in pairs:
        seen = [
            o
            for o in truth
            if o["left_product"] == pair["left_product_id"]
            and (o["left_visible_px"] or 0) > 200
            and (o["right_visible_px"] or 0) > 200
        ]
        for side in ("left", "right"):
            for index, o in enumerate(seen):
                truth_of[(pair["pair_id"], index)] = o
                rows.append(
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
                        "mission": pair["mission"],
                        "instrument": pair["instrument"],
                        "acquisition_date": pair["acquisition_date"],
                    }
                )
    with store.writer(
        "detect",
        DETECTIONS,
        stage_version=1,
        params={"source": "truth boxes"},
        inputs=[enhanced],
        partition_by=IMAGE_PARTITIONS,
    ) as out:
        out.write(pa.Table.from_pylist(rows, schema=DETECTIONS.schema))
    return store, ingested["pairs"], enhanced, out.ref, truth_of


def test_objects_have_truthful_distances_and_every_drop_is_counted(staged):
    store, pairs, enhanced, detections, truth_of = staged
    conf = match.MatchStageConfig(chunk_pairs=1)
    matches, rejections = _match(conf, store, pairs, enhanced, detections)
    cahv = triangulate.TriangulateConfig(method="cahv")
    objects_ref = _objects(cahv, store, pairs, detections, matches)
    objects = store.read_table(objects_ref).to_pylist()
    refused = store.read_table(rejections).to_pylist()
    assert {r["reason"] for r in refused} <= set(REASONS)
    left_boxes = sum(1 for (pair_id, _) in truth_of)
    assert len(objects) + sum(r["objects"] for r in refused) == left_boxes
    matched = store.read_table(matches).to_pylist()
    assert len(objects) == len({(m["pair_id"], m["object"]) for m in matched})
    errors = []
    for o in objects:
        keypoints = [
            m for m in matched if m["pair_id"] == o["pair_id"] and m["object"] == o["object"]
        ]
        assert o["n_keypoints"] == len(keypoints) >= 4
        assert o["method"] == "cahv" and o["model_sha256"] is None and o["rig_id"]
        assert o["beyond_training"] is False
        assert o["detector_sha256"] == "truth" and o["miss_m"] < 0.01
        true = truth_of[(o["pair_id"], keypoints[0]["left_detection"])]["left_median_range_m"]
        if 1.0 <= true <= 10.0:
            errors.append(abs(o["range_m"] - true) / true)
    assert len(errors) >= 10 and np.median(errors) < 0.02
    again = _match(conf, store, pairs, enhanced, detections)
    assert again == (matches, rejections)  # done before: nothing recomputed
    assert _objects(cahv, store, pairs, detections, matches) == objects_ref


def test_auto_uses_the_network_serving_the_rig(staged):
    store, pairs, enhanced, detections, _ = staged
    matches, _ = _match(match.MatchStageConfig(chunk_pairs=1), store, pairs, enhanced, detections)
    cahv = triangulate.TriangulateConfig(method="cahv")
    by_cahv = store.read_table(_objects(cahv, store, pairs, detections, matches)).to_pylist()
    auto = _objects(triangulate.TriangulateConfig(), store, pairs, detections, matches)
    by_network = store.read_table(auto).to_pylist()
    physics = DistanceNetwork(shipped_model("distance-physics.onnx"))
    assert {o["method"] for o in by_network} == {"network"}  # the shipped network for this rig
    assert {o["model_sha256"] for o in by_network} == {physics.model_sha256}
    assert all(o["miss_m"] is None for o in by_network)
    assert not any(o["beyond_training"] for o in by_network if 1 <= o["range_m"] <= 19)
    for a, b in zip(by_cahv, by_network, strict=True):
        assert b["range_m"] == pytest.approx(a["range_m"], abs=1e-3)
    network = triangulate.TriangulateConfig(method="network")
    explicit = _objects(network, store, pairs, detections, matches)
    assert explicit.key != auto.key  # the method is part of the key, the network too


def test_pairs_without_camera_models_are_counted_not_matched(staged):
    store, pairs, enhanced, detections, truth_of = staged
    rows = store.read_table(pairs).to_pylist()
    for row in rows:
        row["left_model"] = row["right_model"] = None
    with store.writer(
        "pairs", PAIRS, stage_version=1, params={"models": "removed"}, partition_by=IMAGE_PARTITIONS
    ) as out:
        out.write(pa.Table.from_pylist(rows, schema=PAIRS.schema))
    matches, rejections = _match(match.MatchStageConfig(), store, out.ref, enhanced, detections)
    assert matches.rows == 0
    refused = store.read_table(rejections).to_pylist()
    assert {r["reason"] for r in refused} == {"no_camera_model"}
    assert sum(r["objects"] for r in refused) == len(truth_of)


def test_unknown_methods_are_refused():
    with pytest.raises(ValueError, match="unknown triangulation method 'magic'"):
        triangulate.TriangulateConfig(method="magic")


def test_objects_keep_their_match_numbers_when_one_has_no_point():
    """An object whose rays meet behind the cameras gives no point and no row; the objects after
    it keep the numbers the match table gave them, so keypoints join the right objects."""
    from pathlib import Path

    from rovervision.camera import StereoRig, read_model
    from rovervision.detect import Detection
    from rovervision.distances import CahvLeastSquares, object_distances
    from rovervision.match import MatchedObject

    data = Path(__file__).resolve().parent / "data" / "realdata"
    rig = StereoRig(
        read_model(data / "ch3_nav_left_cahv.txt", units="mm"),
        read_model(data / "ch3_nav_right_cahv.txt", units="mm"),
    )
    point = rig.left.center + np.array([0.0, 0.0, 0.0]) + 4.0 * rig.left.unit_axis
    left_px, right_px = rig.left.project(point[None]), rig.right.project(point[None])
    behind = MatchedObject(0, 0, left_px, left_px + 2 * (left_px - right_px))  # rays diverge
    ahead = MatchedObject(1, 1, left_px, right_px)
    boxes = [Detection("rock", 0.9, 0, 0, 10, 10), Detection("rock", 0.8, 0, 0, 10, 10)]
    found = object_distances([behind, ahead], boxes, boxes, rig, CahvLeastSquares(rig))
    assert [o.match for o in found] == [1]
    assert found[0].range_m == pytest.approx(4.0, rel=1e-6)
