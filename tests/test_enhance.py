"""Enhance: CLAHE in the core, and the stage on an ingested drop."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from rovervision.enhance import clahe
from storage import open_store
from synth.generate import SynthOptions, generate
from tasks import enhance, ingest


def test_clahe_spreads_a_dim_low_contrast_image():
    rng = np.random.default_rng(0)
    image = np.clip(60 + 6 * rng.standard_normal((256, 256)), 0, 255).astype(np.uint8)
    image[:, 128:] += 12  # a faint step
    out = clahe(image)
    assert out.shape == image.shape and out.dtype == np.uint8
    assert out.std() > 2 * image.std()
    np.testing.assert_array_equal(out, clahe(image))  # deterministic
    wide = clahe(image.astype(np.uint16) * 200)
    assert wide.dtype == np.uint16


def test_clahe_refuses_what_it_cannot_equalize():
    with pytest.raises(ValueError, match="single-channel"):
        clahe(np.zeros((8, 8, 3), np.uint8))
    with pytest.raises(ValueError, match="clip limit"):
        clahe(np.zeros((8, 8), np.uint8), clip_limit=0)


@pytest.fixture(scope="module")
def ingested(tmp_path_factory):
    root = tmp_path_factory.mktemp("enhance")
    generate(root / "drop", SynthOptions(sites=1, frames=3, seed=6, size=(128, 128)))
    store = open_store(str(root / "store"))
    result = ingest.run(ingest.IngestConfig(), {"drop": str(root / "drop")}, store)
    return store, result.outputs


def test_enhance_stage_writes_both_images_of_every_pair(ingested):
    store, ingest_out = ingested
    pairs = ingest_out["pairs"]
    conf = enhance.EnhanceConfig(chunk_pairs=1)
    result = enhance.run(conf, {"pairs": pairs}, store)
    ref = result.outputs["enhanced"]
    assert result.counts == {"images_enhanced": ref.rows} and not result.reused
    rows = store.read_table(ref).to_pylist()
    assert ref.rows == 2 * pairs.rows == len(rows)
    assert {r["side"] for r in rows} == {"left", "right"}
    products = {r["product_id"]: r for r in store.read_table(ingest_out["products"]).to_pylist()}
    for row in rows[:2]:
        original = cv2.imread(products[row["product_id"]]["source_uri"], cv2.IMREAD_UNCHANGED)
        stored = cv2.imdecode(np.frombuffer(row["png"], np.uint8), cv2.IMREAD_UNCHANGED)
        np.testing.assert_array_equal(stored, clahe(original, 2.0, (8, 8)))
        assert (row["clip_limit"], row["tiles_x"], row["tiles_y"]) == (2.0, 8, 8)
    manifest = store.manifest(ref)
    assert '"clip_limit":2.0' in manifest.params and manifest.inputs == (pairs.key,)
    assert len(manifest.files) >= 2  # written chunk by chunk
    again = enhance.run(conf, {"pairs": pairs}, store)  # done before: nothing recomputed
    assert again.outputs["enhanced"] == ref and again.reused


def test_other_parameters_are_another_artifact(ingested):
    store, ingest_out = ingested
    inputs = {"pairs": ingest_out["pairs"]}
    a = enhance.run(enhance.EnhanceConfig(), inputs, store).outputs["enhanced"]
    b = enhance.run(enhance.EnhanceConfig(clip_limit=3.0), inputs, store).outputs["enhanced"]
    assert a.key != b.key
