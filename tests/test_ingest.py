"""Ingest: every fault kind quarantined with its code, good products all kept, idempotent,
incremental, versioned, and the same from an S3 drop."""

from __future__ import annotations

import hashlib
import json
import re
import shutil
from pathlib import Path

import numpy as np
import pyarrow.compute as pc
import pytest

from roverpipeline.storage import open_store, read_quarantine
from roverpipeline.synth.generate import SynthOptions, generate
from roverpipeline.tasks.ingest import IngestConfig
from roverpipeline.tasks.ingest import stage as ingest_stage
from rovervision.archive.pds4_ch3 import parse_xml
from rovervision.archive.records import ProductError
from rovervision.camera import parse_model, read_model

CONF = IngestConfig()


def run(conf, drop_uri, store):
    """The ingest stage on one drop."""
    return ingest_stage.execute(conf, {"drop": drop_uri}, store)


SHARED_CALIBRATION = (
    Path(__file__).resolve().parents[2] / "shared" / "realdata" / "ch3_navcam_pradan_calibration"
)


@pytest.fixture(scope="module")
def base_drop(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("ingest-drop")
    generate(root, SynthOptions(sites=1, frames=3, seed=2, size=(128, 128)))
    return root


@pytest.fixture
def drop(base_drop, tmp_path) -> Path:
    """A private copy of the drop (its nav/ only) to break."""
    copy = tmp_path / "drop"
    shutil.copytree(base_drop / "nav", copy / "nav")
    return copy


def labels(drop: Path) -> list[Path]:
    return sorted((drop / "nav" / "data" / "calibrated").glob("*/*.xml"))


def left_labels(drop: Path) -> list[Path]:
    return [p for p in labels(drop) if "_ncl_" in p.name]


def ingest(drop: Path, store_path: Path):
    store = open_store(str(store_path))
    return run(CONF, str(drop), store), store


def product_ids(store, result) -> list[str]:
    return sorted(store.read_table(result.outputs["products"]).column("product_id").to_pylist())


def codes(store) -> list[str]:
    return sorted(read_quarantine(store).column("code").to_pylist())


def test_a_good_drop(drop, tmp_path):
    result, store = ingest(drop, tmp_path / "store")
    assert result.counts["products_new"] == 6 and result.outputs["pairs"].rows == 3
    table = store.read_table(result.outputs["products"])
    row = table.to_pylist()[0]
    assert (
        row["mission"] == "ch3"
        and row["instrument"] == "navcam"
        and row["processing"] == "calibrated"
    )
    assert row["width"] == row["height"] == 128 and row["bit_depth"] == 8 and row["version"] == 1
    assert len(row["rig_id"]) == 64 and row["source_uri"].endswith(".png")
    image = Path(row["source_uri"]).read_bytes()
    assert row["sha256_image"] == hashlib.sha256(image).hexdigest()
    assert row["gain"] == 2.0 and row["integration_ms"] > 0 and row["roll_deg"] is not None
    pairs = store.read_table(result.outputs["pairs"]).to_pylist()
    assert all(30.0 <= p["delay_s"] <= 43.0 for p in pairs)
    assert all(p["left_product_id"].replace("_ncl_", "") != "" for p in pairs)
    assert codes(store) == []
    # partitioned by mission, instrument, acquisition date
    files = store.manifest(result.outputs["products"]).files
    assert all(
        re.search(r"mission=ch3/instrument=navcam/acquisition_date=\d{4}-\d\d-\d\d/", f.path)
        for f in files
    )


def test_rerun_writes_nothing_new(drop, tmp_path):
    first, _ = ingest(drop, tmp_path / "store")
    before = sorted(p for p in (tmp_path / "store").rglob("*") if p.is_file())
    again, _ = ingest(drop, tmp_path / "store")
    after = sorted(p for p in (tmp_path / "store").rglob("*") if p.is_file())
    assert (
        again.reused and again.outputs["products"] == first.outputs["products"] and before == after
    )


def test_the_nav_folder_itself_is_a_drop(drop, tmp_path):
    result, _ = run(CONF, str(drop / "nav"), open_store(str(tmp_path / "store"))), None
    assert result.counts["products_new"] == 6


def declare_file(label: Path, data: bytes) -> None:
    """Make a label's file size and MD5 agree with new image bytes."""
    text = label.read_text()
    text = re.sub(
        r'<file_size unit="byte">\d+</file_size>',
        f'<file_size unit="byte">{len(data)}</file_size>',
        text,
    )
    md5 = hashlib.md5(data).hexdigest()
    label.write_text(
        re.sub(r"<md5_checksum>\w+</md5_checksum>", f"<md5_checksum>{md5}</md5_checksum>", text)
    )


def break_label(label: Path, old: str, new: str) -> None:
    text = label.read_text()
    assert old in text, old
    label.write_text(text.replace(old, new, 1))


def assert_one_refused(drop: Path, tmp_path: Path, code: str, total: int = 6) -> list:
    result, store = ingest(drop, tmp_path / "store")
    refused = [c for c in codes(store) if c not in ("orphan",)]
    assert refused == [code], codes(store)
    assert result.counts["products_new"] == total - 1  # every other product is ingested
    rows = read_quarantine(store).to_pylist()
    row = next(r for r in rows if r["code"] == code)
    assert row["stage"] == "ingest" and row["message"]
    return rows


def test_truncated_png(drop, tmp_path):
    png = labels(drop)[0].with_suffix(".png")
    png.write_bytes(png.read_bytes()[: png.stat().st_size // 2])
    rows = assert_one_refused(drop, tmp_path, "bad_image")
    assert png.name in next(r for r in rows if r["code"] == "bad_image")["message"]


def test_truncated_png_whose_label_agrees(drop, tmp_path):
    label = labels(drop)[0]
    png = label.with_suffix(".png")
    data = png.read_bytes()[:-40]
    png.write_bytes(data)
    declare_file(label, data)
    rows = assert_one_refused(drop, tmp_path, "bad_image")
    assert "truncated" in next(r for r in rows if r["code"] == "bad_image")["message"]


def test_zero_byte_file(drop, tmp_path):
    labels(drop)[1].with_suffix(".png").write_bytes(b"")
    assert_one_refused(drop, tmp_path, "empty_file")


@pytest.mark.parametrize("size", ["1,048,576", "inf", "12.5"])
def test_a_file_size_that_is_not_a_whole_number(drop, tmp_path, size):
    label = labels(drop)[0]
    declared = r'(<file_size unit="byte">)\d+(</file_size>)'
    label.write_text(re.sub(declared, rf"\g<1>{size}\g<2>", label.read_text()))
    rows = assert_one_refused(drop, tmp_path, "malformed_label")
    message = next(r for r in rows if r["code"] == "malformed_label")["message"]
    assert label.name in message and "file_size" in message


def test_malformed_xml(drop, tmp_path):
    label = labels(drop)[2]
    label.write_text(label.read_text()[:500])
    assert_one_refused(drop, tmp_path, "malformed_label")


XXE = '<?xml version="1.0"?>\n<!DOCTYPE r [<!ENTITY xxe SYSTEM "file:///etc/passwd">]>\n'
LAUGHS = (
    '<?xml version="1.0"?>\n<!DOCTYPE lolz [<!ENTITY lol "lol">'
    + "".join(
        f'<!ENTITY lol{i} "{("&lol" + str(i - 1) + ";") * 10 if i > 1 else "&lol;" * 10}">'
        for i in range(1, 10)
    )
    + "]>\n"
)


@pytest.mark.parametrize("prologue", [XXE, LAUGHS], ids=["xxe", "billion-laughs"])
def test_entity_attacks(drop, tmp_path, prologue):
    label = labels(drop)[0]
    body = label.read_text().split("?>", 2)[-1]
    label.write_text(prologue + body.replace("<title>", "<title>&xxe;&lol9;", 1))
    rows = assert_one_refused(drop, tmp_path, "unsafe_label")
    assert "passwd" not in str(rows)


def test_file_name_walking_out_of_the_drop(drop, tmp_path):
    label = labels(drop)[0]
    name = label.with_suffix(".png").name
    break_label(
        label,
        f"<file_name>{name}</file_name>",
        "<file_name>../../../../../../etc/passwd</file_name>",
    )
    assert_one_refused(drop, tmp_path, "path_escape")


@pytest.mark.parametrize(
    ("lines", "code"), [(96, "shape_mismatch"), (100_000_000, "declared_too_large")]
)
def test_declared_lines_that_do_not_fit(drop, tmp_path, lines, code):
    label = labels(drop)[0]
    line_axis = "<axis_name>Line</axis_name>\n                <elements>{}</elements>"
    break_label(label, line_axis.format(128), line_axis.format(lines))
    assert_one_refused(drop, tmp_path, code)


def test_non_finite_cahv(drop, tmp_path):
    model = next((drop / "nav" / "calibration").glob("ch3_nav_left_*.txt"))
    model.write_text(re.sub(r"^C = .*$", "C = nan 0 0", model.read_text(), flags=re.MULTILINE))
    result, store = ingest(drop, tmp_path / "store")
    assert codes(store).count("bad_camera_model") == 3
    assert result.counts["products_new"] == 3  # the right images are all kept ...
    assert codes(store).count("orphan") == 3  # ... and wait for their left images


def test_missing_calibration(drop, tmp_path):
    next((drop / "nav" / "calibration").glob("ch3_nav_right_*.txt")).unlink()
    result, store = ingest(drop, tmp_path / "store")
    assert codes(store).count("missing_calibration") == 3
    assert result.counts["products_new"] == 3


def test_right_image_without_its_left(drop, tmp_path):
    left = left_labels(drop)[0]
    left.unlink()
    left.with_suffix(".png").unlink()
    result, store = ingest(drop, tmp_path / "store")
    assert result.counts["products_new"] == 5 and result.outputs["pairs"].rows == 2
    rows = read_quarantine(store).to_pylist()
    assert [r["code"] for r in rows] == ["orphan"] and rows[0]["stage"] == "pair"
    assert "no left image" in rows[0]["message"]


def test_image_without_a_label(drop, tmp_path):
    label = labels(drop)[0]
    shutil.copy(label.with_suffix(".png"), label.parent / "stray.png")
    result, store = ingest(drop, tmp_path / "store")
    assert codes(store) == ["missing_file"] and result.counts["products_new"] == 6


def test_redelivered_product_is_a_new_version(drop, tmp_path):
    first, store = ingest(drop, tmp_path / "store")
    second_drop = tmp_path / "second"
    shutil.copytree(drop, second_drop)
    label = labels(second_drop)[0]
    png = label.with_suffix(".png")
    import cv2
    import numpy as np

    image = cv2.imread(str(png), cv2.IMREAD_UNCHANGED)
    image[10:20, 10:20] = 255 - image[10:20, 10:20]
    data = cv2.imencode(".png", image)[1].tobytes()
    png.write_bytes(data)
    declare_file(label, data)
    second = run(CONF, str(second_drop), store)
    rows = store.read_table(second.outputs["products"]).to_pylist()
    assert [(r["product_id"], r["version"], r["status"]) for r in rows] == [
        (png.stem, 2, "redelivered")
    ]
    old = store.read_table(first.outputs["products"])
    assert png.stem in old.column("product_id").to_pylist()  # the old version is kept
    assert np.count_nonzero(pc.equal(old.column("version"), 1)) == 6
    assert second.outputs["pairs"].rows == 1  # re-paired with its partner


def test_later_drop_adds_only_its_new_products(drop, tmp_path):
    partial = tmp_path / "partial"
    shutil.copytree(drop, partial)
    for label in labels(partial)[-2:]:
        label.unlink()
        label.with_suffix(".png").unlink()
    store = open_store(str(tmp_path / "store"))
    first = run(CONF, str(partial), store)
    second = run(CONF, str(drop), store)
    assert first.counts["products_new"] == 4 and second.counts["products_new"] == 2
    assert first.outputs["pairs"].rows + second.outputs["pairs"].rows == 3
    rig = [
        read_model(drop / "nav" / "calibration" / f"ch3_nav_{side}_cahv.txt", units="mm")
        for side in ("left", "right")
    ]
    for ref in (
        first.outputs["pairs"],
        second.outputs["pairs"],
    ):  # models carried, also for an earlier drop's product
        for row in store.read_table(ref).to_pylist():
            for side, model in zip(("left", "right"), rig, strict=True):
                carried = parse_model(row[f"{side}_model"], units="m")
                np.testing.assert_allclose(carried.c, model.c, atol=1e-9)
                np.testing.assert_allclose(carried.h, model.h, atol=1e-6)


def test_real_isro_calibration_labels_parse():
    folder = SHARED_CALIBRATION if SHARED_CALIBRATION.exists() else None
    if folder is None:
        pytest.skip("the shared real-data folder is not on this machine")
    for name in ("ch3_nav_left_cahv.xml", "ch3_nav_right_cahv.xml", "bundle_nav.xml"):
        root = parse_xml((folder / name).read_bytes(), name)
        assert root.tag.endswith(("Product_File_Text", "Product_Bundle"))


def test_parse_xml_refuses_what_it_should():
    with pytest.raises(ProductError) as err:
        parse_xml((XXE + "<r>&xxe;</r>").encode(), "x.xml")
    assert err.value.code == "unsafe_label"
    with pytest.raises(ProductError) as err:
        parse_xml(b"<r><unclosed></r>", "y.xml")
    assert err.value.code == "malformed_label" and "y.xml" in err.value.message


def test_drop_on_s3(drop, tmp_path, s3_server, monkeypatch):
    client = s3_server.client()
    prefix = "drops/2023-08-25"
    for path in sorted(p for p in drop.rglob("*") if p.is_file()):
        client.put_object(
            Bucket=s3_server.bucket,
            Key=f"{prefix}/{path.relative_to(drop)}",
            Body=path.read_bytes(),
        )
    # a drop on S3 is reached the way the AWS CLI would reach it: by the usual variables
    monkeypatch.setenv("AWS_ENDPOINT_URL", s3_server.url)
    monkeypatch.setenv("AWS_ACCESS_KEY_ID", "testing")
    monkeypatch.setenv("AWS_SECRET_ACCESS_KEY", "testing")
    monkeypatch.setenv("AWS_DEFAULT_REGION", "us-east-1")
    store = open_store(s3_server.uri(), **s3_server.options)
    result = run(CONF, f"s3://{s3_server.bucket}/{prefix}", store)
    assert result.counts["products_new"] == 6 and result.outputs["pairs"].rows == 3
    row = store.read_table(result.outputs["products"]).to_pylist()[0]
    assert row["source_uri"].startswith(f"s3://{s3_server.bucket}/{prefix}/nav/data/calibrated/")
    again = run(CONF, f"s3://{s3_server.bucket}/{prefix}", store)
    assert again.reused and again.outputs["products"] == result.outputs["products"]


def test_other_missions_labels_in_one_drop(drop, tmp_path):
    """A drop may also carry PDS3 (MER) products and Mars 2020 metadata: one reader each."""
    import cv2
    import numpy as np
    from test_archive_pds3 import MER_IMG, write_mer

    data = drop / "nav" / "data"
    write_mer(data)
    m2020 = data / "m2020"
    m2020.mkdir()
    realdata = Path(__file__).resolve().parent / "data" / "realdata"
    for stem in (
        "NRF_0731_0731848568_991ECM_N0361610NCAM12731_04_195J01",
        "NLF_0670_0726421423_362ECM_N0320604NCAM08111_01_095J01",
    ):
        meta = json.loads((realdata / f"{stem}-metadata.json").read_text())
        size = (968, 1288)
        if stem.startswith("NLF"):  # its full-resolution tile's model, on the sensor binned 4x
            meta |= {"subframe_rect": [1, 1, 5120, 3840], "scale_factor": 4}
            meta["dimension"], size = "(1280,960)", (960, 1280)
        (m2020 / f"{stem}-metadata.json").write_text(json.dumps(meta))
        image = np.random.default_rng(0).integers(0, 255, (*size, 3), dtype=np.uint8)
        (m2020 / f"{stem}.png").write_bytes(cv2.imencode(".png", image)[1].tobytes())
    result, store = ingest(drop, tmp_path / "store")
    rows = store.read_table(result.outputs["products"]).to_pylist()
    missions = sorted(r["mission"] for r in rows)
    assert missions.count("ch3") == 6 and "mer" in missions and "m2020" in missions
    mer = next(r for r in rows if r["mission"] == "mer")
    assert (
        mer["source_uri"].endswith(MER_IMG) and mer["bit_depth"] == 16 and len(mer["rig_id"]) == 64
    )
    quarantine = read_quarantine(store).to_pylist()
    mismatch = [q for q in quarantine if q["code"] == "model_size_mismatch"]
    assert len(mismatch) == 1 and "NLF_0670" in mismatch[0]["item"]


def test_labels_read_side_by_side_give_what_one_at_a_time_gives(drop, tmp_path):
    """Labels are read and checked on threads and their outcomes taken in path order: the
    products, pairs, quarantine and file accounts of a drop with faults are those of one
    thread, and the threads are no part of the key."""
    broken = labels(drop)
    png = broken[0].with_suffix(".png")
    png.write_bytes(png.read_bytes()[: png.stat().st_size // 2])
    broken[2].with_suffix(".png").write_bytes(b"")
    broken[3].write_text("<not-a-label")
    found = []
    for threads in (1, 2):
        store = open_store(str(tmp_path / f"store-{threads}"))
        result = run(IngestConfig(threads=threads), str(drop), store)
        tables = {name: store.read_table(ref) for name, ref in result.outputs.items()}
        refused = read_quarantine(store).select(["item", "code", "message"]).to_pylist()
        found.append((result.outputs, result.counts, tables, refused))
    (outputs, counts, tables, refused), (outputs_2, counts_2, tables_2, refused_2) = found
    assert outputs == outputs_2 and counts == counts_2
    codes = sorted(r["code"] for r in refused)
    assert codes == ["bad_image", "empty_file", "malformed_label", "orphan"], codes
    assert refused == refused_2
    for name, table in tables.items():
        assert table.equals(tables_2[name]), name
