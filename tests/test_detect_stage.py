"""The detect stage on an ingested, enhanced synthetic drop, on a local store and on S3."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from roverpipeline.storage import open_store
from roverpipeline.synth.generate import SynthOptions
from roverpipeline.tasks import detect, enhance, ingest
from roverpipeline.tasks.readers import decode_image
from rovervision.detect import Detector, DetectorConfig
from rovervision.onnx_session import file_sha256


@pytest.fixture(scope="module")
def drop(synth_drop):
    # the drop tests/test_run_report.py renders: once a session for both
    return synth_drop(SynthOptions(sites=1, frames=3, seed=9, size=(256, 256)))


@pytest.fixture()
def enhanced(drop, store):
    pairs = ingest.stage.execute(ingest.IngestConfig(), {"drop": str(drop)}, store).outputs["pairs"]
    result = enhance.stage.execute(enhance.EnhanceConfig(chunk_pairs=2), {"pairs": pairs}, store)
    return result.outputs["enhanced"]


def test_detections_are_the_detectors_on_each_pair(store, enhanced):
    conf = detect.DetectConfig(
        detector=DetectorConfig(score_threshold=0.05, threads=1), chunk_pairs=2
    )
    result = detect.stage.execute(conf, {"enhanced": enhanced}, store)
    ref = result.outputs["detections"]
    assert result.counts == {"detections": ref.rows} and not result.reused
    rows = store.read_table(ref).to_pylist()
    assert ref.stage == "detect" and ref.rows == len(rows) > 0
    sha = file_sha256(conf.model)
    assert {r["model_sha256"] for r in rows} == {sha}
    images = store.read_table(enhanced).to_pylist()
    detector = Detector(conf.model, DetectorConfig(score_threshold=0.05))
    first = [r for r in images if r["pair_id"] == images[0]["pair_id"]]
    pair = sorted(first, key=lambda r: r["side"])
    decoded = [decode_image(r) for r in pair]
    expected = detector.detect(decoded)
    for image, found in zip(pair, expected, strict=True):
        stored = sorted(
            (r for r in rows if r["product_id"] == image["product_id"]),
            key=lambda r: r["detection"],
        )
        assert [r["class"] for r in stored] == [d.cls for d in found]
        np.testing.assert_allclose(
            [[r["x0"], r["y0"], r["x1"], r["y1"]] for r in stored],
            [d.box for d in found],
            atol=1e-3,
        )
        assert {r["side"] for r in stored} <= {image["side"]}
    manifest = store.manifest(ref)
    assert sha in manifest.params and manifest.inputs == (enhanced.key,)
    again = detect.stage.execute(
        conf, {"enhanced": enhanced}, store
    )  # done before: nothing recomputed
    assert again.outputs["detections"] == ref and again.reused


def test_the_key_follows_the_model_and_thresholds_not_the_threads(store, enhanced, tmp_path):
    conf = detect.DetectConfig(detector=DetectorConfig(score_threshold=0.3))
    inputs = {"enhanced": enhanced}

    def key(changed):
        return detect.key(changed, inputs, store)

    assert key(replace(conf, detector=DetectorConfig(score_threshold=0.3, threads=1))) == key(conf)
    assert key(replace(conf, detector=DetectorConfig(score_threshold=0.4))) != key(conf)
    copy = tmp_path / "same-model.onnx"
    copy.write_bytes(Path(conf.model).read_bytes())
    assert key(replace(conf, model=str(copy))) == key(conf)  # the bytes, not the path
    other = tmp_path / "other.onnx"
    other.write_bytes(Path(conf.model).read_bytes() + b"\0")
    assert key(replace(conf, model=str(other))) != key(conf)


def test_pairs_side_by_side_write_what_one_pair_at_a_time_writes(drop, tmp_path):
    """Two pairs at a time, each on its own one-thread session, as the batch runs: the same
    rows, in the same order, as one pair at a time."""
    made = {}
    for threads in (1, 2):
        store = open_store(str(tmp_path / f"threads-{threads}"))
        pairs = ingest.stage.execute(ingest.IngestConfig(), {"drop": str(drop)}, store).outputs[
            "pairs"
        ]
        enhanced = enhance.stage.execute(
            enhance.EnhanceConfig(chunk_pairs=2, threads=threads), {"pairs": pairs}, store
        ).outputs["enhanced"]
        conf = detect.DetectConfig(
            detector=DetectorConfig(score_threshold=0.05, threads=threads), chunk_pairs=2
        )
        ref = detect.stage.execute(conf, {"enhanced": enhanced}, store).outputs["detections"]
        made[threads] = (ref, store.read_table(ref))
    assert made[1][0] == made[2][0] and made[1][0].rows > 0
    assert made[1][1].equals(made[2][1])
