"""A product that pairs only in a later drop is paired with its own label's camera model and
frame (the quadrant tiles of one Mars 2020 frame pair tile with tile, in one drop or across
drops), and a store whose products were recorded before products kept their models or
frames still ingests."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest
from archive_helpers import REALDATA_COPIES, SHARED_REALDATA, noise, png_bytes

from roverpipeline.schemas import PAIRS, PRODUCTS, SchemaSpec
from roverpipeline.storage import IMAGE_PARTITIONS, open_store, read_quarantine
from roverpipeline.synth.generate import SynthOptions, generate
from roverpipeline.tasks.ingest import STAGE_VERSION, IngestConfig
from roverpipeline.tasks.ingest import stage as ingest_stage

NAME = "_1280_0780577966_409ECM_N0600186NCAM00301_01_295J"
TILES = SHARED_REALDATA / "m2020_navcam_pairs"
TILE_FOLDERS = ("sol1110_0765465872_675_tile01", "sol1110_0765465872_675_tile04")


def ingest(drop: Path, store):
    return ingest_stage.execute(IngestConfig(), {"drop": str(drop)}, store)


def m2020_drop(root: Path, sides: tuple[str, ...]) -> Path:
    """The real sol-1280 NavCam records (the feed's JSON) of `sides`, with generated PNGs."""
    root.mkdir(parents=True)
    png = png_bytes(noise((960, 1280, 3)))
    for side in sides:
        shutil.copy(REALDATA_COPIES / f"{side}{NAME}.json", root)
        (root / f"{side}{NAME}.png").write_bytes(png)
    return root


def tile_drop(root: Path, sides: tuple[str, ...]) -> Path:
    """Two quadrant tiles of one frame made from the sol-1280 records of `sides`: the same
    times, the tile index (01, 04) in the name and the subframe rectangle told apart."""
    root.mkdir(parents=True)
    png = png_bytes(noise((960, 1280, 3)))
    for side in sides:
        meta = json.loads((REALDATA_COPIES / f"{side}{NAME}.json").read_text())
        for tile, rect in (("01", "(1,1,2560,1920)"), ("04", "(2561,1,2560,1920)")):
            name = f"{side}{NAME}".replace("_01_295J", f"_{tile}_295J")
            meta["imageid"], meta["extended"]["subframeRect"] = name, rect
            (root / f"{name}.json").write_text(json.dumps(meta))
            (root / f"{name}.png").write_bytes(png)
    return root


def tile_index(product_id: str) -> str:
    """01 or 04: the tile of its frame a feed product is."""
    return product_id.split("_")[-2]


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


def test_the_real_tiles_of_one_frame_in_one_drop_pair_tile_with_tile(tmp_path):
    """Sol 1110's upper-left and upper-right tiles: the same times per eye, told apart only by
    their subframe rectangle; they had all four been quarantined as ambiguous_pair."""
    if not TILES.is_dir():
        pytest.skip("the shared real-data folder is not on this machine")
    drop = tmp_path / "drop"
    drop.mkdir()
    for folder in TILE_FOLDERS:
        for path in sorted((TILES / folder).iterdir()):
            if path.suffix in (".json", ".png"):
                shutil.copyfile(path, drop / path.name)
    store = open_store(str(tmp_path / "store"))
    result = ingest(drop, store)
    assert result.counts["products_new"] == 4
    assert not [name for name in result.counts if name.startswith("quarantined_")]
    assert read_quarantine(store).num_rows == 0
    pairs = store.read_table(result.outputs["pairs"]).to_pylist()
    assert sorted(tile_index(p["left_product_id"]) for p in pairs) == ["01", "04"]
    for pair in pairs:
        assert tile_index(pair["left_product_id"]) == tile_index(pair["right_product_id"])
        assert pair["left_product_id"][:3] == "NLF" and pair["right_product_id"][:3] == "NRF"
    rects = {
        tile_index(row["product_id"]): row["subframe_rect"]
        for row in store.read_table(result.outputs["products"]).to_pylist()
    }
    assert rects == {"01": [1, 1, 2576, 1936], "04": [2545, 1, 2576, 1936]}


def test_tiles_whose_rights_come_in_a_later_drop_pair_tile_with_tile(tmp_path):
    """The earlier drop's lefts are read back from the store with their frames."""
    store = open_store(str(tmp_path / "store"))
    first = ingest(tile_drop(tmp_path / "lefts", ("NLF",)), store)
    assert first.counts["products_new"] == 2 and first.outputs["pairs"].rows == 0
    assert first.counts["quarantined_orphan"] == 2
    second = ingest(tile_drop(tmp_path / "rights", ("NRF",)), store)
    pairs = store.read_table(second.outputs["pairs"]).to_pylist()
    assert sorted((p["left_product_id"], p["right_product_id"]) for p in pairs) == [
        (f"NLF{NAME}".replace("_01_", f"_{tile}_"), f"NRF{NAME}".replace("_01_", f"_{tile}_"))
        for tile in ("01", "04")
    ]
    assert not [name for name in second.counts if name.startswith("quarantined_")]


@pytest.fixture(scope="module")
def ch3_drop(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("ch3-drop")
    generate(root, SynthOptions(sites=1, frames=3, seed=2, size=(128, 128)))
    return root


def as_previous_version(source, result, store, version: int = 1):
    """Copy an ingest's products (as products schema `version`) and pairs into `store`, keyed
    as an earlier ingest version keyed them; returns the products table as written."""
    manifest = source.manifest(result.outputs["products"])
    old = {"stage_version": STAGE_VERSION - 1, "params": json.loads(manifest.params)}
    spec = SchemaSpec("products", version, PRODUCTS.schema_at(version))
    products = source.read_table(result.outputs["products"]).select(spec.schema.names)
    with store.writer("products", spec, **old, partition_by=IMAGE_PARTITIONS) as out:
        out.write(products)
    with store.writer("pairs", PAIRS, **old, inputs=[], partition_by=IMAGE_PARTITIONS) as out:
        out.write(source.read_table(result.outputs["pairs"]))
    return products


def test_products_recorded_before_they_kept_models_are_read(ch3_drop, tmp_path):
    """Earlier products files (schema v1, no camera_model) read as the current version with
    nulls: ingest's history takes them in, so a later drop adds only its new products."""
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
    for column in ("camera_model", "subframe_rect", "scale_factor", "sample_type"):
        assert upgraded.column(column).null_count == 4, column
    by_id = sorted(products.to_pylist(), key=lambda r: r["product_id"])
    read = sorted(upgraded.select(products.column_names).to_pylist(), key=lambda r: r["product_id"])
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


def test_products_recorded_before_they_kept_frames_are_read(tmp_path):
    """An earlier products file (schema v2, no frame geometry) reads as v3 with nulls, and its
    left pairs by time with a right that has a frame, as it would have before."""
    first_store = open_store(str(tmp_path / "first"))
    first = ingest(m2020_drop(tmp_path / "left", ("NLF",)), first_store)
    store = open_store(str(tmp_path / "store"))
    products = as_previous_version(first_store, first, store, version=2)
    assert "subframe_rect" not in products.column_names
    (manifest,) = store.catalog("products").to_pylist()
    assert manifest["schema_version"] == 2
    (row,) = store.read_table(store.ref("products", manifest["key"])).to_pylist()
    assert row["camera_model"] is not None
    assert row["subframe_rect"] is row["scale_factor"] is row["sample_type"] is None
    late = pair_row(store, ingest(m2020_drop(tmp_path / "right", ("NRF",)), store))
    assert (late["left_product_id"], late["right_product_id"]) == (f"NLF{NAME}", f"NRF{NAME}")
    assert late["left_model"] == row["camera_model"]
