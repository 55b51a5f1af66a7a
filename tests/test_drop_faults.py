"""The drop listing and ingest copiest links, copies and oversized labels (issue 28).

Links never lead ingest out of the drop and loops are not followed; one product id gives one
products row however often the drop holds it; a label over its bound is refused by the size
the listing already has, without reading a byte of it. Every file stays accounted for.
"""

from __future__ import annotations

import multiprocessing
import os
import shutil
import tracemalloc
from pathlib import Path

import pytest

from roverpipeline.schemas import DROP_FILES
from roverpipeline.storage import open_store, read_quarantine
from roverpipeline.storage.drops import open_drop
from roverpipeline.synth.generate import SynthOptions
from roverpipeline.tasks import ingest
from rovervision.archive import m2020, pds3, pds4_ch3, sidecar

PRODUCTS, PAIRS = 6, 3  # what the synthetic drop below holds


@pytest.fixture(scope="module")
def base_drop(synth_drop) -> Path:
    return synth_drop(SynthOptions(sites=1, frames=3, seed=2, size=(128, 128)))


@pytest.fixture
def drop(base_drop, tmp_path) -> Path:
    """A private copy of the drop (its nav/ only) to break."""
    copy = tmp_path / "drop"
    shutil.copytree(base_drop / "nav", copy / "nav")
    return copy


def _data(drop: Path) -> Path:
    return next((drop / "nav" / "data" / "calibrated").iterdir())


def _labels(drop: Path) -> list[Path]:
    return sorted(_data(drop).glob("*.xml"))


def _ingest(uri: str, store):
    return ingest.stage.execute(ingest.IngestConfig(), {"drop": uri}, store)


def _run(drop: Path, tmp_path: Path):
    store = open_store(str(tmp_path / "store"))
    return _ingest(str(drop), store), store


def _accounts(store, result, drop: Path) -> dict[str, tuple[str, str]]:
    """drop_files as relative path -> (outcome, reason)."""
    path = f"drop_files/ingest/{result.outputs['products'].key}.parquet"
    rows = store.read_file(path, DROP_FILES.name).to_pylist()
    return {
        os.path.relpath(r["path"], drop).replace(os.sep, "/"): (r["outcome"], r["reason"])
        for r in rows
    }


def _quarantined(store) -> dict[str, tuple[str, str]]:
    """The file name -> (code, message) of every quarantine row."""
    rows = read_quarantine(store).to_pylist()
    return {r["item"].rsplit("/", 1)[-1]: (r["code"], r["message"]) for r in rows}


def _product_ids(store, result) -> list[str]:
    return store.read_table(result.outputs["products"]).column("product_id").to_pylist()


def _files_of(drop: Path) -> int:
    return sum(1 for p in (drop / "nav").rglob("*") if p.is_file() and not p.is_symlink())


def test_a_folder_link_out_of_the_drop_is_refused_unread(drop, tmp_path):
    host = tmp_path / "host"
    host.mkdir()
    (host / "passwd").write_text("root:x:0:0")
    (host / "hosts.png").write_bytes(b"\x89PNG\r\n\x1a\n")
    (drop / "nav" / "data" / "etc").symlink_to(host, target_is_directory=True)
    result, store = _run(drop, tmp_path)
    assert result.counts["products_new"] == PRODUCTS and result.counts["pairs"] == PAIRS
    quarantined = _quarantined(store)
    assert set(quarantined) == {"etc"}  # nothing of the host's folder is named
    code, message = quarantined["etc"]
    assert code == "link_outside_drop" and "nav/data/etc" in message and "host" in message
    accounts = _accounts(store, result, drop)
    assert accounts["nav/data/etc"] == ("quarantined", "link_outside_drop")
    assert len(accounts) == _files_of(drop) + 1
    assert not any(path.startswith("nav/data/etc/") for path in accounts)


def test_a_drop_of_nothing_but_a_link_out_says_so(tmp_path):
    (tmp_path / "host").mkdir()
    (tmp_path / "host" / "passwd").write_text("root:x:0:0")
    (tmp_path / "drop").mkdir()
    (tmp_path / "drop" / "etc").symlink_to(tmp_path / "host", target_is_directory=True)
    with pytest.raises(FileNotFoundError, match="no files .*; etc: a link to .*outside the drop"):
        open_drop(str(tmp_path / "drop"))


def test_a_link_loop_is_not_followed(drop, tmp_path):
    (drop / "nav" / "data" / "loop").symlink_to("..", target_is_directory=True)
    result, store = _run(drop, tmp_path)
    assert result.counts["products_new"] == PRODUCTS and result.counts["pairs"] == PAIRS
    assert _quarantined(store) == {}
    accounts = _accounts(store, result, drop)
    assert accounts["nav/data/loop"] == ("ignored", "folder_link")
    assert len(accounts) == _files_of(drop) + 1


def test_a_file_link_to_an_image_outside_the_drop_is_refused(drop, tmp_path):
    label = _labels(drop)[0]
    image = label.with_suffix(".png")
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    shutil.move(image, elsewhere / image.name)
    image.symlink_to(elsewhere / image.name)
    result, store = _run(drop, tmp_path)
    assert image.stem not in _product_ids(store, result)
    assert result.counts["products_new"] == PRODUCTS - 1
    quarantined = _quarantined(store)
    assert quarantined[image.name][0] == "link_outside_drop"
    assert quarantined[label.name][0] == "missing_file"  # its image is not in the drop
    assert _accounts(store, result, drop)[os.path.relpath(image, drop)] == (
        "quarantined",
        "link_outside_drop",
    )


@pytest.mark.parametrize("target", ["nowhere.png", "self.png"], ids=["dangling", "to-itself"])
def test_a_link_to_nothing_is_refused(drop, tmp_path, target):
    (drop / "nav" / "data" / "self.png").symlink_to(target)
    result, store = _run(drop, tmp_path)
    assert result.counts["products_new"] == PRODUCTS
    code, message = _quarantined(store)["self.png"]
    assert code == "broken_link" and "nav/data/self.png" in message
    accounts = _accounts(store, result, drop)
    assert accounts["nav/data/self.png"] == ("quarantined", "broken_link")


def _second_folder(drop: Path, put) -> tuple[Path, list[Path]]:
    """One pair's labels and images put (copied or linked) into nav/data/copy/ too, which
    sorts after the originals' folder: the originals are the first copies by path."""
    copy_folder = drop / "nav" / "data" / "copy"
    copy_folder.mkdir()
    labels = _labels(drop)
    pair = [labels[0], next(p for p in labels if "_ncr_" in p.name)]
    copies = []
    for label in pair:
        for source in (label, label.with_suffix(".png")):
            put(source, copy_folder / source.name)
            copies.append(copy_folder / source.name)
    return copy_folder, copies


def _assert_one_row_per_product(store, result, drop: Path, copies: list[Path]) -> None:
    ids = _product_ids(store, result)
    assert len(ids) == len(set(ids)) == PRODUCTS and result.counts["pairs"] == PAIRS
    assert _quarantined(store) == {}
    accounts = _accounts(store, result, drop)
    for copy in copies:
        assert accounts[os.path.relpath(copy, drop)] == ("ignored", "duplicate_product")
    assert result.counts["ignored_duplicate_product"] == len(copies)


@pytest.mark.parametrize("put", [os.link, shutil.copy], ids=["hard-linked", "copied"])
def test_a_product_twice_in_a_drop_gives_one_row(drop, tmp_path, put):
    _, copies = _second_folder(drop, put)
    result, store = _run(drop, tmp_path)
    _assert_one_row_per_product(store, result, drop, copies)
    assert result.counts["products_new"] == PRODUCTS


def test_a_file_link_inside_the_drop_is_followed_once(drop, tmp_path):
    def link(source: Path, target: Path) -> None:
        target.symlink_to(os.path.relpath(source, target.parent))

    _, copies = _second_folder(drop, link)
    result, store = _run(drop, tmp_path)
    _assert_one_row_per_product(store, result, drop, copies)


def test_copies_that_differ_in_bytes_are_both_quarantined(drop, tmp_path):
    copy_folder, _ = _second_folder(drop, shutil.copy)
    first = _labels(drop)[0]
    changed = copy_folder / first.name
    changed.write_text(changed.read_text().replace("<title>", "<title>copied ", 1))
    result, store = _run(drop, tmp_path)
    ids = _product_ids(store, result)
    assert first.stem not in ids and len(ids) == len(set(ids)) == PRODUCTS - 1
    quarantined = read_quarantine(store).to_pylist()
    conflicts = [r for r in quarantined if r["code"] == "conflicting_copies"]
    assert sorted(r["item"].rsplit("/", 2)[-2] for r in conflicts) == ["20230830", "copy"]
    for row in conflicts:  # each names both copies
        assert f"20230830/{first.name}" in row["message"] and f"copy/{first.name}" in row["message"]
    accounts = _accounts(store, result, drop)
    for path in (first, first.with_suffix(".png"), changed, changed.with_suffix(".png")):
        assert accounts[os.path.relpath(path, drop)] == ("quarantined", "conflicting_copies")
    # the other copied product is still one row; its partner, now alone, waits as an orphan
    assert [r["code"] for r in quarantined if r["stage"] == "pair"] == ["orphan"]


def test_a_product_twice_in_a_drop_on_s3(drop, tmp_path, s3_server, monkeypatch):
    _, copies = _second_folder(drop, shutil.copy)
    client = s3_server.client()
    prefix = "drops/twice"
    for path in sorted(p for p in drop.rglob("*") if p.is_file()):
        key = f"{prefix}/{path.relative_to(drop).as_posix()}"
        client.put_object(Bucket=s3_server.bucket, Key=key, Body=path.read_bytes())
    monkeypatch.setenv("AWS_ENDPOINT_URL", s3_server.url)
    monkeypatch.setenv("AWS_ACCESS_KEY_ID", "testing")
    monkeypatch.setenv("AWS_SECRET_ACCESS_KEY", "testing")
    monkeypatch.setenv("AWS_DEFAULT_REGION", "us-east-1")
    store = open_store(s3_server.uri(), **s3_server.options)
    result = _ingest(f"s3://{s3_server.bucket}/{prefix}", store)
    ids = _product_ids(store, result)
    assert len(ids) == len(set(ids)) == PRODUCTS and result.counts["pairs"] == PAIRS
    assert result.counts["ignored_duplicate_product"] == len(copies)


PEAK_BYTES = 16 * 1024 * 1024  # what ingesting a tiny drop allocates, far under any big label


def _peak_of(call):
    """What `call` returns, and the most memory Python held during it."""
    tracemalloc.start()
    try:
        out = call()
        return out, tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()


@pytest.mark.parametrize(
    ("name", "bound", "code"),
    [
        ("big.xml", pds4_ch3.MAX_LABEL_BYTES, "malformed_label"),
        ("BIG.LBL", pds3.MAX_LABEL_BYTES, "malformed_label"),
        ("BIG.IMG", pds3.MAX_ATTACHED_BYTES, "declared_too_large"),
        ("big-metadata.json", m2020.MAX_METADATA_BYTES, "malformed_label"),
        ("big.cahvore", sidecar.MAX_SIDECAR_BYTES, "malformed_label"),
    ],
)
def test_a_label_over_its_bound_is_refused_unread(tmp_path, name, bound, code):
    flat = tmp_path / "drop"
    flat.mkdir()
    size = max(bound + 1, 4 * PEAK_BYTES)
    with open(flat / name, "wb") as sparse:
        sparse.truncate(size)  # no disk used
    (result, store), peak = _peak_of(lambda: _run(flat, tmp_path))
    assert peak < PEAK_BYTES, f"{peak:,} bytes held: the label was read"
    found, message = _quarantined(store)[name]
    assert found == code and name in message and f"{size:,} bytes" in message
    assert result.counts["files_quarantined"] == 1


def test_a_one_gigabyte_label_in_a_bundle_is_never_read(drop, tmp_path):
    label = _labels(drop)[0]
    os.truncate(label, 1 << 30)
    (result, store), peak = _peak_of(lambda: _run(drop, tmp_path))
    assert peak < 2 * PEAK_BYTES, f"{peak:,} bytes held: the label was read"
    assert result.counts["products_new"] == PRODUCTS - 1
    found, message = _quarantined(store)[label.name]
    assert found == "malformed_label" and f"{1 << 30:,} bytes" in message


def _ingest_at_once(uri: str, store_uri: str, barrier) -> None:
    barrier.wait()
    ingest.stage.execute(ingest.IngestConfig(), {"drop": uri}, open_store(store_uri))


def test_overlapping_drops_ingested_at_once_record_each_product_once(drop, tmp_path):
    """Two runs at the same time, one on a drop and one on a drop holding it and more: each
    product is recorded once, by whichever run took the store's ingest lease first."""
    first = tmp_path / "first"
    shutil.copytree(drop, first)
    by_time = sorted(_labels(first), key=lambda label: label.name.split("_")[3])
    for label in by_time[-2:]:  # the last frame's pair: only in the bigger drop
        label.unlink()
        label.with_suffix(".png").unlink()
    store_uri = str(tmp_path / "store")
    context = multiprocessing.get_context("spawn")
    barrier = context.Barrier(2)
    runs = [
        context.Process(target=_ingest_at_once, args=(str(uri), store_uri, barrier))
        for uri in (first, drop)
    ]
    for process in runs:
        process.start()
    for process in runs:
        process.join(120)
        assert process.exitcode == 0
    store = open_store(store_uri)
    ids = [
        row["product_id"]
        for manifest in store.catalog("products").to_pylist()
        for row in store.read_table(store.ref("products", manifest["key"])).to_pylist()
    ]
    assert sorted(ids) == sorted(set(ids)) and len(ids) == PRODUCTS
    pairs = [
        row["pair_id"]
        for manifest in store.catalog("pairs").to_pylist()
        for row in store.read_table(store.ref("pairs", manifest["key"])).to_pylist()
    ]
    assert len(pairs) == len(set(pairs)) == PAIRS


def _bytes_path(folder: Path, name: bytes) -> bytes:
    """The path of `name` in `folder` as bytes: a name that is not UTF-8 has no str."""
    return os.path.join(os.fsencode(str(folder)), name)


def _shown(folder: Path, name: bytes) -> str:
    """How a table names a file of `folder`: the bytes of its name that are not UTF-8 as \\xNN."""
    return f"{folder}/{name.decode(errors='backslashreplace')}"


def test_a_file_name_that_is_not_utf8_is_ignored_and_the_run_goes_on(
    prefect_server, drop, tmp_path
):
    """Issue 37: the drop's digest could not encode the name, so the nightly run failed
    before writing a byte, the file not named."""
    from roverpipeline.flows.nightly import nightly

    with open(_bytes_path(_data(drop), b"notes-\xff.txt"), "wb") as notes:
        notes.write(b"rover notes")
    store_uri = str(tmp_path / "store")
    result = nightly(drop=str(drop), store=store_uri)
    counts = result["counts"]
    assert counts["products_new"] == PRODUCTS and counts["pairs"] == PAIRS
    assert counts["images_enhanced"] == PRODUCTS and counts["files_quarantined"] == 0
    store = open_store(store_uri)
    key = result["products"]["key"]
    rows = store.read_file(f"drop_files/ingest/{key}.parquet", DROP_FILES.name).to_pylist()
    accounts = {r["path"]: (r["outcome"], r["reason"]) for r in rows}
    assert len(accounts) == len(rows) == _files_of(drop)
    assert accounts[_shown(_data(drop), b"notes-\xff.txt")] == ("ignored", "not_a_product")
    assert nightly(drop=str(drop), store=store_uri)["reused"]
    # the digest hashes the name's bytes: another byte is another drop
    os.rename(
        _bytes_path(_data(drop), b"notes-\xff.txt"), _bytes_path(_data(drop), b"notes-\xfe.txt")
    )
    assert ingest.key(ingest.IngestConfig(), {"drop": str(drop)}, store) != key


def test_a_product_whose_label_name_is_not_utf8_is_quarantined(drop, tmp_path):
    """Later stages read a product by the names the products table holds, which are UTF-8:
    a product whose label is named otherwise is refused, its label and image named."""
    label = _labels(drop)[0]
    image = label.with_suffix(".png")
    folder = _data(drop) / "copy"
    folder.mkdir()
    odd = b"\xe9" + os.fsencode(label.name)  # a Latin-1 e-acute
    os.rename(label, _bytes_path(folder, odd))
    image.rename(folder / image.name)
    result, store = _run(drop, tmp_path)
    assert result.counts["products_new"] == PRODUCTS - 1
    assert label.stem not in _product_ids(store, result)
    accounts = _accounts(store, result, drop)
    for name in (odd, os.fsencode(image.name)):
        assert accounts[os.path.relpath(_shown(folder, name), drop)] == (
            "quarantined",
            "undecodable_name",
        )
    code, message = _quarantined(store)[odd.decode(errors="backslashreplace")]
    assert code == "undecodable_name" and f"copy/\\xe9{label.name}" in message
