"""A scene re-delivered whose new image is lost at enhance (quarantined there) stays in the
training set with its earlier delivery instead of dropping out."""

from __future__ import annotations

import shutil

import cv2
from test_ingest import declare_file, left_labels
from test_training_sets import LABEL, nightly_ingest, pair_ids

from roverpipeline.storage import open_store, read_quarantine
from roverpipeline.synth.generate import SynthOptions
from roverpipeline.tasks import enhance, ingest
from roverpipeline.tasks.training_set import build_sets


def test_a_scene_whose_new_image_is_lost_keeps_its_earlier_pair(synth_drop, tmp_path):
    # drop "a" of tests/test_training_sets.py: once a session for both
    drop = synth_drop(SynthOptions(sites=1, frames=2, seed=21, size=(256, 256)))
    store = open_store(str(tmp_path / "store"))
    nightly_ingest(store, drop)
    before = build_sets(store, LABEL)
    (rig,) = before["rigs"]

    again = tmp_path / "redelivered"
    shutil.copytree(drop, again)
    label = left_labels(again)[0]
    png = label.with_suffix(".png")
    image = cv2.imread(str(png), cv2.IMREAD_UNCHANGED)
    image[10:20, 10:20] = 255 - image[10:20, 10:20]
    data = cv2.imencode(".png", image)[1].tobytes()
    png.write_bytes(data)
    declare_file(label, data)
    pairs = ingest.stage.execute(ingest.IngestConfig(), {"drop": str(again)}, store).outputs[
        "pairs"
    ]
    (new_pair,) = pair_ids(store, pairs)
    png.write_bytes(data[: len(data) // 2])  # the file goes bad after ingest checked it
    enhance.stage.execute(enhance.EnhanceConfig(), {"pairs": pairs}, store)
    quarantined = read_quarantine(store).to_pylist()
    assert [(r["stage"], r["code"]) for r in quarantined] == [("enhance", "unsupported_image")]

    after = build_sets(store, LABEL)
    assert after["skipped"] == {"one_image": 1}
    assert (after["pairs"], after["new_pairs"], after["labelled"]) == (2, 0, 0)
    assert after["rigs"][rig]["training_set"] == before["rigs"][rig]["training_set"]
    ref = store.ref("training_set", after["rigs"][rig]["training_set"]["key"])
    held = {r["pair_id"] for r in store.read_table(ref, columns=["pair_id"]).to_pylist()}
    assert new_pair not in held and any(p.startswith(f"{label.stem}.v1+") for p in held)
