"""`triangulate --method network` on a drop whose rigs are not all served by a network: CAHV for
the rigs no network serves, counted in the stage's outcomes; a drop no network serves at
all is refused."""

from __future__ import annotations

import pyarrow as pa
import pytest

from roverpipeline.schemas import DETECTIONS, MATCHES, PAIRS
from roverpipeline.storage import IMAGE_PARTITIONS, open_store
from roverpipeline.synth.generate import SynthOptions
from roverpipeline.tasks import detect, enhance, ingest, match, triangulate
from rovervision.distance_net import DistanceNetwork
from rovervision.shipped import shipped_model

UNSERVED_RIG = "0" * 64  # a rig id no network is registered or shipped for
IDLE_RIG = "1" * 64


def _written(store, like, spec, rows: list[dict], made_by: str):
    """`rows` as an artifact of `like`'s stage, told apart from it by `made_by`."""
    with store.writer(
        like.stage,
        spec,
        stage_version=1,
        params={"made_by": made_by},
        inputs=[like],
        partition_by=IMAGE_PARTITIONS,
    ) as out:
        out.write(pa.Table.from_pylist(rows, schema=spec.schema))
    return out.ref


def _copied(store, ref, spec, copies: dict[str, dict]):
    """`ref`'s rows, and again under each pair id of `copies` with that copy's values."""
    rows = store.read_table(ref).to_pylist()
    again = [
        {**row, "pair_id": new_id, **values} for new_id, values in copies.items() for row in rows
    ]
    return _written(store, ref, spec, rows + again, f"copied to {sorted(copies)}")


@pytest.fixture(scope="module")
def three_rigs(synth_drop, tmp_path_factory):
    """One synthetic pair on the shipped network's rig, a copy of it (keypoints and all)
    on a rig no network serves, and a copy with no matches on another such rig."""
    # seed 4's frame, as tests/test_match.py's: rendered once a session for all of them
    drop = synth_drop(SynthOptions(sites=1, frames=1, seed=4))
    store = open_store(str(tmp_path_factory.mktemp("triangulate-fallback") / "store"))
    made = {"drop": str(drop)}
    for stage, conf in (
        (ingest, ingest.IngestConfig()),
        (enhance, enhance.EnhanceConfig()),
        (detect, detect.DetectConfig()),
        (match, match.MatchStageConfig()),
    ):
        made.update(stage.stage.execute(conf, made, store).outputs)
    (pair_id,) = {r["pair_id"] for r in store.read_table(made["pairs"]).to_pylist()}
    unserved, idle = f"{pair_id}-unserved", f"{pair_id}-idle"
    pairs = {unserved: {"rig_id": UNSERVED_RIG}, idle: {"rig_id": IDLE_RIG}}
    inputs = {
        "pairs": _copied(store, made["pairs"], PAIRS, pairs),
        "detections": _copied(store, made["detections"], DETECTIONS, {unserved: {}}),
        "matches": _copied(store, made["matches"], MATCHES, {unserved: {}}),
    }
    return store, inputs, pair_id, unserved


def test_network_falls_back_to_cahv_where_no_network_serves_the_rig(three_rigs):
    store, inputs, served, unserved = three_rigs
    by_network = triangulate.TriangulateConfig(method="network")
    result = triangulate.stage.execute(by_network, inputs, store)
    objects = store.read_table(result.outputs["objects"]).to_pylist()
    by_cahv = store.read_table(
        triangulate.stage.execute(
            triangulate.TriangulateConfig(method="cahv"), inputs, store
        ).outputs["objects"]
    ).to_pylist()
    physics = DistanceNetwork(shipped_model("distance-physics.onnx"))
    on_network = [o for o in objects if o["pair_id"] == served]
    fallen_back = [o for o in objects if o["pair_id"] == unserved]
    assert on_network and len(fallen_back) == len(on_network)
    assert {(o["method"], o["model_sha256"]) for o in on_network} == {
        ("network", physics.model_sha256)
    }
    assert {(o["method"], o["model_sha256"], o["rig_id"]) for o in fallen_back} == {
        ("cahv", None, UNSERVED_RIG)
    }
    cahv_ranges = {o["object"]: o["range_m"] for o in by_cahv if o["pair_id"] == unserved}
    assert {o["object"]: o["range_m"] for o in fallen_back} == cahv_ranges
    assert result.counts == {
        "objects": len(objects),
        "objects_cahv_fallback": len(fallen_back),
        "rigs_cahv_fallback": 2,  # the idle rig has no matches, and is no reason to refuse
    }
    assert triangulate.key(by_network, inputs, store) == result.outputs["objects"].key
    again = triangulate.stage.execute(by_network, inputs, store)
    assert again.reused and again.counts == result.counts


def test_auto_keeps_its_outcomes(three_rigs):
    store, inputs, _, _ = three_rigs
    result = triangulate.stage.execute(triangulate.TriangulateConfig(), inputs, store)
    assert result.counts == {"objects": result.outputs["objects"].rows}


def test_network_refuses_a_drop_no_network_serves(three_rigs):
    store, inputs, _, _ = three_rigs
    rows = store.read_table(inputs["pairs"]).to_pylist()
    unserved = [{**row, "rig_id": UNSERVED_RIG} for row in rows]
    only_unserved = _written(store, inputs["pairs"], PAIRS, unserved, "every rig unserved")
    by_network = triangulate.TriangulateConfig(method="network")
    with pytest.raises(LookupError, match=f"no distance network serves any rig.*{UNSERVED_RIG}"):
        triangulate.key(by_network, {**inputs, "pairs": only_unserved}, store)
