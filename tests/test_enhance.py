"""Enhance: CLAHE in the core, and the stage on an ingested drop."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from roverpipeline.schemas import MANIFEST, get_spec
from roverpipeline.storage import layout, open_store
from roverpipeline.synth.generate import SynthOptions
from roverpipeline.tasks import enhance, ingest
from roverpipeline.tasks.readers import IMAGE_COLUMNS, decode_image, left_images, pairs_of
from rovervision.enhance import clahe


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
def ingested(synth_drop, tmp_path_factory):
    # the drop tests/test_drop_faults.py renders: once a session for both
    drop = synth_drop(SynthOptions(sites=1, frames=3, seed=2, size=(128, 128)))
    store = open_store(str(tmp_path_factory.mktemp("enhance") / "store"))
    result = ingest.stage.execute(ingest.IngestConfig(), {"drop": str(drop)}, store)
    return store, result.outputs


def test_enhance_stage_writes_both_images_of_every_pair(ingested):
    store, ingest_out = ingested
    pairs = ingest_out["pairs"]
    conf = enhance.EnhanceConfig(chunk_pairs=1)
    result = enhance.stage.execute(conf, {"pairs": pairs}, store)
    ref = result.outputs["enhanced"]
    assert result.counts == {"images_enhanced": ref.rows} and not result.reused
    rows = store.read_table(ref).to_pylist()
    assert ref.rows == 2 * pairs.rows == len(rows)
    assert {r["side"] for r in rows} == {"left", "right"}
    products = {r["product_id"]: r for r in store.read_table(ingest_out["products"]).to_pylist()}
    for row in rows[:2]:
        original = cv2.imread(products[row["product_id"]]["source_uri"], cv2.IMREAD_UNCHANGED)
        stored = decode_image(row)
        np.testing.assert_array_equal(stored, clahe(original, 2.0, (8, 8)))
        assert stored.flags.writeable  # an array of its own, not a view of the table read
        assert (row["clip_limit"], row["tiles_x"], row["tiles_y"]) == (2.0, 8, 8)
        assert row["bit_depth"] == 8 and len(row["pixels"]) == row["width"] * row["height"]
    manifest = store.manifest(ref)
    assert '"clip_limit":2.0' in manifest.params and manifest.inputs == (pairs.key,)
    assert len(manifest.files) >= 2  # written chunk by chunk
    again = enhance.stage.execute(conf, {"pairs": pairs}, store)  # done before: nothing recomputed
    assert again.outputs["enhanced"] == ref and again.reused


def test_other_parameters_are_another_artifact(ingested):
    store, ingest_out = ingested
    inputs = {"pairs": ingest_out["pairs"]}
    a = enhance.stage.execute(enhance.EnhanceConfig(), inputs, store).outputs["enhanced"]
    b = enhance.stage.execute(enhance.EnhanceConfig(clip_limit=3.0), inputs, store).outputs[
        "enhanced"
    ]
    assert a.key != b.key


def test_threads_change_neither_the_key_nor_the_rows(ingested, tmp_path):
    store, ingest_out = ingested
    inputs = {"pairs": ingest_out["pairs"]}
    one = enhance.EnhanceConfig(threads=1, chunk_pairs=2)
    two = enhance.EnhanceConfig(threads=2, chunk_pairs=2)
    assert enhance.key(one, inputs, store) == enhance.key(two, inputs, store)
    a = enhance.stage.execute(one, inputs, store).outputs["enhanced"]
    other = open_store(str(tmp_path / "other"))
    for name in ("products", "pairs"):  # the same ingest artifacts in another store
        for entry in store.manifest(ingest_out[name]).files:
            other.put_file(entry.path, store.read_file(entry.path), get_spec(name))
        manifest = store.manifest(ingest_out[name])
        other.put_file(layout.manifest_path(name, manifest.key), manifest.to_table(), MANIFEST)
    b = enhance.stage.execute(two, inputs, other).outputs["enhanced"]
    assert a == b
    assert store.read_table(a).equals(other.read_table(b))


def test_pairs_of_reads_the_columns_asked_and_views_the_pixels(ingested):
    store, ingest_out = ingested
    ref = enhance.stage.execute(
        enhance.EnhanceConfig(), {"pairs": ingest_out["pairs"]}, store
    ).outputs["enhanced"]
    whole = {(r["pair_id"], r["side"]): r for r in store.read_table(ref).to_pylist()}
    pairs = list(pairs_of(store, ref, columns=["mission"]))
    assert len(pairs) == ingest_out["pairs"].rows
    for pair in pairs:
        assert [r["side"] for r in pair] == ["left", "right"]
        for row in pair:
            assert set(row) == {*IMAGE_COLUMNS, "mission"}
            assert not row["pixels"].flags.writeable  # a view of the chunk read
            full = whole[(row["pair_id"], row["side"])]
            np.testing.assert_array_equal(decode_image(row), decode_image(full))


def test_left_images_reads_no_chunk_after_the_last_pair_asked(ingested, monkeypatch):
    store, ingest_out = ingested
    conf = enhance.EnhanceConfig(chunk_pairs=1)  # a stored chunk a pair
    ref = enhance.stage.execute(conf, {"pairs": ingest_out["pairs"]}, store).outputs["enhanced"]
    pairs = list(pairs_of(store, ref))
    assert len(pairs) == 3 and len(store.manifest(ref).files) == 3
    read, real = [], store.read_file

    def reading(path, *args, **kwargs):
        read.append(path)
        return real(path, *args, **kwargs)

    monkeypatch.setattr(store, "read_file", reading)
    first = pairs[0][0]
    images = left_images(store, ref, {first["pair_id"]})
    assert list(images) == [first["pair_id"]]
    np.testing.assert_array_equal(images[first["pair_id"]], decode_image(first))
    assert len([path for path in read if not path.endswith(layout.MANIFEST_NAME)]) == 1
    read.clear()
    assert set(left_images(store, ref, {pair[0]["pair_id"] for pair in pairs})) == {
        pair[0]["pair_id"] for pair in pairs
    }
    assert len([path for path in read if not path.endswith(layout.MANIFEST_NAME)]) == 3


def test_decode_image_reads_16_bit_pixels_and_refuses_a_short_row():
    image = np.arange(12, dtype=np.uint16).reshape(3, 4) * 5000
    row = {
        "product_id": "p",
        "width": 4,
        "height": 3,
        "bit_depth": 16,
        "pixels": image.astype("<u2").tobytes(),
    }
    decoded = decode_image(row)
    assert decoded.dtype == np.uint16
    np.testing.assert_array_equal(decoded, image)
    with pytest.raises(ValueError, match="does not hold 4x3 samples"):
        decode_image({**row, "pixels": row["pixels"][:-2]})
    with pytest.raises(ValueError, match="bit depth 12"):
        decode_image({**row, "bit_depth": 12})
