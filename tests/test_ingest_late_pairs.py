"""A product that pairs only in a later drop is paired with its own label's camera model, and
a store whose products were recorded before products kept their models still ingests."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest
from archive_helpers import REALDATA_COPIES, noise, png_bytes

from schemas import PAIRS, PRODUCTS, SchemaSpec
from storage import IMAGE_PARTITIONS, open_store
from synth.generate import SynthOptions, generate
from tasks.ingest import STAGE_VERSION, IngestConfig
from tasks.ingest import run as run_ingest

NAME = "_1280_0780577966_409ECM_N0600186NCAM00301_01_295J"
PRODUCTS_V1 = SchemaSpec("products", 1, PRODUCTS.schema_at(1))


def ingest(drop: Path, store):
    return run_ingest(IngestConfig(), {"drop": str(drop)}, store)


def m2020_drop(root: Path, sides: tuple[str, ...]) -> Path:
    """The real sol-1280 NavCam records (the feed's JSON) of `sides`, with generated PNGs."""
    root.mkdir(parents=True)
    png = png_bytes(noise((960, 1280, 3)))
    for side in sides:
        shutil.copy(REALDATA_COPIES / f"{side}{NAME}.json", root)
        (root / f"{side}{NAME}.png").write_bytes(png)
    return root


def pair_row(store, result) -> dict:
    (row,) = store.read_table(result.outputs["pairs"]).to_pylist()
    return row


def test_a_late_pair_keeps_both_labels_models(tmp_path):
    together = open_store(str(tmp_path / "together"))
    both = pair_row(together, ingest(m2020_drop(tmp_path / "both", ("NLF", "NRF")), together))
    store = open_store(str(tmp_path / "store"))
    first = ingest(m2020_drop(tmp_path / "left", ("NLF",)), store)
    assert first.counts["products_new"] == 1 and first.outputs["pairs"].rows == 0
    (left,) = store.read_table(first.outputs["products"]).to_pylist()
    assert left["camera_model"] is not None
    late = pair_row(store, ingest(m2020_drop(tmp_path / "right", ("NRF",)), store))
    for column in ("left_model", "right_model", "rig_id", "pair_id"):
        assert late[column] == both[column], column
    assert late["left_model"] == left["camera_model"]


@pytest.fixture(scope="module")
def ch3_drop(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("ch3-drop")
    generate(root, SynthOptions(sites=1, frames=3, seed=2, size=(128, 128)))
    return root


def as_previous_version(source, result, store):
    """Copy an ingest's products (as schema v1) and pairs into `store`, keyed as the previous
    ingest version keyed them; returns the v1 products table."""
    manifest = source.manifest(result.outputs["products"])
    old = {"stage_version": STAGE_VERSION - 1, "params": json.loads(manifest.params)}
    products = source.read_table(result.outputs["products"]).drop_columns(["camera_model"])
    with store.writer("products", PRODUCTS_V1, **old, partition_by=IMAGE_PARTITIONS) as out:
        out.write(products)
    with store.writer("pairs", PAIRS, **old, inputs=[], partition_by=IMAGE_PARTITIONS) as out:
        out.write(source.read_table(result.outputs["pairs"]))
    return products


def test_products_recorded_before_they_kept_models_are_read(ch3_drop, tmp_path):
    """Earlier products files (schema v1, no camera_model) read as v2 with nulls: ingest's
    history takes them in, so a later drop adds only its new products."""
    partial = tmp_path / "partial"
    shutil.copytree(ch3_drop / "nav", partial / "nav")
    labels = sorted((partial / "nav" / "data" / "calibrated").glob("*/*.xml"))
    for label in labels[-2:]:
        label.unlink()
        label.with_suffix(".png").unlink()
    first_store = open_store(str(tmp_path / "first"))
    first = ingest(partial, first_store)
    assert first.counts["products_new"] == 4

    store = open_store(str(tmp_path / "store"))
    products = as_previous_version(first_store, first, store)
    (manifest,) = store.catalog("products").to_pylist()
    assert manifest["schema_version"] == 1
    upgraded = store.read_table(store.ref("products", manifest["key"]))
    assert upgraded.schema.names == PRODUCTS.schema.names
    assert upgraded.column("camera_model").null_count == 4
    by_id = sorted(products.to_pylist(), key=lambda r: r["product_id"])
    read = sorted(
        upgraded.drop_columns(["camera_model"]).to_pylist(), key=lambda r: r["product_id"]
    )
    assert read == by_id

    second = ingest(ch3_drop, store)
    assert second.counts["products_new"] == 2
    assert first.outputs["pairs"].rows + second.outputs["pairs"].rows == 3


def test_a_drop_ingested_by_the_previous_version_adds_nothing(ch3_drop, tmp_path):
    """The previous version's artifacts of the very same drop are history, not this run's own."""
    first_store = open_store(str(tmp_path / "first"))
    first = ingest(ch3_drop, first_store)
    store = open_store(str(tmp_path / "store"))
    as_previous_version(first_store, first, store)
    again = ingest(ch3_drop, store)
    assert not again.reused
    assert again.counts["products_new"] == 0 and again.counts["products_known"] == 6
    assert again.outputs["pairs"].rows == 0
