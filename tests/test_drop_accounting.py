"""A drop is whatever folder the user points at, and every file of it is accounted for:
ingested, known from before, quarantined or ignored, each with a reason."""

from __future__ import annotations

import shutil

import pytest

from roverpipeline.schemas import DROP_FILES
from roverpipeline.storage import open_store
from roverpipeline.storage.drops import open_drop
from roverpipeline.synth.generate import SynthOptions
from roverpipeline.tasks import ingest
from rovervision.archive import accounting


@pytest.fixture(scope="module")
def bundle(synth_drop):
    # the drop tests/test_nightly_flow.py renders: once a session for both
    return synth_drop(SynthOptions(sites=1, frames=2, seed=9, size=(128, 128)))


def _ingest(uri, store):
    return ingest.stage.execute(ingest.IngestConfig(), {"drop": str(uri)}, store)


def _files(store, result):
    path = f"drop_files/ingest/{result.outputs['products'].key}.parquet"
    return store.read_file(path, DROP_FILES.name).to_pylist()


def test_every_file_of_a_bundle_is_accounted_for(bundle, tmp_path):
    store = open_store(str(tmp_path / "store"))
    (bundle / "nav" / "README.txt").write_text("notes")
    (bundle / "nav" / "data" / "checksums.md5").write_text("abc  x.png\n")
    result = _ingest(bundle, store)
    files = _files(store, result)
    listed = open_drop(str(bundle)).listing
    assert len(files) == len(listed)  # the truth beside nav/ is not part of the drop
    by_reason = {}
    for row in files:
        by_reason.setdefault((row["outcome"], row["reason"]), []).append(row["path"])
    assert len(by_reason[("ingested", "")]) == 8  # 4 images and their labels
    calibration = by_reason[("ignored", "calibration")]
    assert sum(p.endswith("_cahv.txt") for p in calibration) == 2 and len(calibration) >= 4
    assert any(p.endswith("checksums.md5") for p in by_reason[("ignored", "not_a_product")])
    assert any(p.endswith("nav/README.txt") for p in by_reason[("ignored", "bundle_file")])
    counts = result.counts
    assert counts["files_ingested"] == 8 and counts["files_quarantined"] == 0
    assert sum(counts[f"files_{o}"] for o in accounting.OUTCOMES) == len(listed)
    again = _ingest(bundle, store)  # the same drop: its counts again, nothing written
    assert again.reused and again.counts == counts


def test_a_flat_folder_of_products_ingests_and_pairs(bundle, tmp_path):
    flat = tmp_path / "flat"
    flat.mkdir()
    for path in (bundle / "nav").rglob("*"):
        if path.is_file() and path.suffix in (".png", ".xml", ".txt") and path.name != "bundle.xml":
            shutil.copy(path, flat / path.name)
    (flat / "sub").mkdir()
    shutil.move(str(next(flat.glob("*_ncr_*.png"))), flat / "sub")  # any depth of folders
    store = open_store(str(tmp_path / "store"))
    result = _ingest(flat, store)
    assert result.counts["products_new"] == 3 and result.counts["pairs"] == 1
    outcomes = {
        r["path"].rsplit("/", 1)[-1]: (r["outcome"], r["reason"]) for r in _files(store, result)
    }
    moved = [name for name, o in outcomes.items() if o == ("quarantined", "missing_file")]
    assert len(moved) == 2  # the moved image has no label beside it; its label lost its image
    assert outcomes["ch3_nav_left_cahv.txt"] == ("ignored", "calibration")


def test_a_later_drop_with_known_products_counts_them_as_known(bundle, tmp_path):
    store = open_store(str(tmp_path / "store"))
    _ingest(bundle, store)
    copy = tmp_path / "again"
    shutil.copytree(bundle / "nav", copy / "nav")
    (copy / "nav" / "extra.json").write_text('{"not": "a product"}')
    result = _ingest(copy, store)
    assert result.counts["products_new"] == 0 and result.counts["products_known"] == 4
    assert result.counts["files_known"] == 8
    assert result.counts["ignored_bundle_file"] >= 2  # bundle.xml, extra.json


def test_json_that_no_reader_knows_is_not_a_product(tmp_path):
    flat = tmp_path / "drop"
    flat.mkdir()
    (flat / "README.json").write_text('{"title": "notes"}')
    (flat / "notes.md").write_text("# notes")
    store = open_store(str(tmp_path / "store"))
    result = _ingest(flat, store)
    assert result.counts["products_new"] == 0 and result.counts["files_ignored"] == 2
    assert result.counts["ignored_not_a_product"] == 2 and result.counts["files_quarantined"] == 0


def test_an_empty_or_missing_folder_says_what_a_drop_is(tmp_path):
    (tmp_path / "empty").mkdir()
    for where in (tmp_path / "empty", tmp_path / "missing"):
        with pytest.raises(FileNotFoundError, match="no files .a drop is a folder"):
            open_drop(str(where))


def test_accounting_counts_each_file_once():
    accounts = accounting.account(
        ["a.png", "a.xml", "b.png", "nav/calibration/c.txt", "nav/bundle.xml", "r.txt"],
        ingested={"a.png", "a.xml"},
        known=set(),
        quarantined={"b.png": "missing_file", "a.png": "bad_image"},
    )
    assert accounts["a.png"] == ("quarantined", "bad_image")  # a refusal wins
    assert accounts["nav/calibration/c.txt"] == ("ignored", "calibration")
    assert accounts["nav/bundle.xml"] == ("ignored", "bundle_file")
    assert accounts["r.txt"] == ("ignored", "not_a_product")
    counts = accounting.counts(accounts)
    assert counts["files_quarantined"] == 2 and counts["files_ingested"] == 1
    assert counts["files_ignored"] == 3 and counts["ignored_calibration"] == 1


@pytest.mark.slow
def test_a_drop_with_nothing_usable_warns_and_exits_3(prefect_server, tmp_path):
    from typer.testing import CliRunner

    from roverpipeline.cli.main import app

    drop = tmp_path / "drop"
    drop.mkdir()
    (drop / "README.txt").write_text("notes")
    (drop / "lost.png").write_bytes(b"\x89PNG\r\n\x1a\n")
    result = CliRunner().invoke(
        app, ["nightly", str(drop), "--store", str(tmp_path / "store")], terminal_width=200
    )
    assert result.exit_code == 3, result.output
    assert (
        "warning: nothing in" in result.output and "1 files quarantined, 1 ignored" in result.output
    )
    assert "files ignored" in result.output and "ignored: not_a_product" in result.output
