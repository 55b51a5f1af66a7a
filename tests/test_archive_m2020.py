"""The Mars 2020 raw-image reader, on the real NavCam records and on every refusal.

Two layouts: the flattened ``-metadata.json`` of mars-raw-utils (two real records, sols 670
and 731, not a pair) and the feed's own nested ``.json`` (a real left/right pair, sol 1280).
The JSON copies are in tests/data/realdata/; the real PNGs stay in the shared real-data
folder, so the tests that need them skip where it is absent and the others use a
generated PNG of the real size (1288 x 968 or 1280 x 960, 8-bit RGB like the real ones).
"""

from __future__ import annotations

import functools
import json
from dataclasses import replace
from datetime import datetime, timezone
from pathlib import Path

import cv2
import numpy as np
import pytest
from archive_helpers import (
    REALDATA_COPIES,
    SHARED_REALDATA,
    FolderDrop,
    noise,
    png_bytes,
    png_header_only,
    refused,
)

from rovervision.archive.m2020 import (
    MAX_METADATA_BYTES,
    METADATA_SUFFIX,
    accepts,
    load_m2020,
    read_m2020,
)
from rovervision.archive.pairing import make_pairs
from rovervision.archive.readers import read_product
from rovervision.archive.records import NotAProduct, ProductError, ProductRecord
from rovervision.camera import CAHVORE, parse_component_list

NLF = "NLF_0670_0726421423_362ECM_N0320604NCAM08111_01_095J01"
NRF = "NRF_0731_0731848568_991ECM_N0361610NCAM12731_04_195J01"
REAL_PNGS = SHARED_REALDATA / "marsraw_m2020_navcam"
FOLDER = "m2020/sol0731"


def real_meta(name: str) -> dict:
    return json.loads((REALDATA_COPIES / f"{name}-metadata.json").read_text())


def real_png(name: str) -> bytes:
    path = REAL_PNGS / f"{name}.png"
    if not path.is_file():
        pytest.skip(f"the real PNG {path.name} is not on this machine")
    return path.read_bytes()


@functools.cache
def rgb_png(width: int = 1288, height: int = 968) -> tuple[bytes, np.ndarray]:
    image = noise((height, width, 3))
    return png_bytes(image), image


def write(root: Path, name: str, meta: dict | bytes, png: bytes | None) -> tuple[FolderDrop, str]:
    """A drop with `name`-metadata.json (a dict as JSON, or raw bytes) and `name`.png."""
    folder = root / FOLDER
    folder.mkdir(parents=True, exist_ok=True)
    raw = meta if isinstance(meta, bytes) else json.dumps(meta).encode()
    (folder / f"{name}-metadata.json").write_bytes(raw)
    if png is not None:
        (folder / f"{name}.png").write_bytes(png)
    return FolderDrop(root), f"{FOLDER}/{name}-metadata.json"


def with_fields(name: str, **fields) -> dict:
    meta = real_meta(name)
    meta.update(fields)
    return {k: v for k, v in meta.items() if v is not None}


def test_the_real_right_navcam_record_with_a_generated_png(tmp_path):
    meta = real_meta(NRF)
    png, rgb = rgb_png()
    drop, label = write(tmp_path, NRF, meta, png)
    record, image = load_m2020(label, drop)
    model = parse_component_list(
        meta["camera_model_component_list"], units="m", image_size=(1288, 968)
    )
    assert record == ProductRecord(
        product_id=NRF,
        lid=None,
        mission="m2020",
        instrument="navcam",
        camera="right",
        processing="raw",
        start_time=datetime(2023, 3, 11, 23, 26, 11, 688000, timezone.utc),
        station=None,
        mobility_id=None,
        width=1288,
        height=968,
        bit_depth=8,
        gain=None,
        integration_ms=None,
        roll_deg=None,
        pitch_deg=None,
        image_path=f"{FOLDER}/{NRF}.png",
        label_path=label,
        model=model,
        subframe_rect=(2545, 1, 2576, 1936),  # the upper-right quadrant tile, binned 2x
        scale_factor=2.0,
        sample_type="Full",
    )
    assert isinstance(record.model, CAHVORE)
    assert (record.model.model_type, record.model.linearity) == (2, 0.0)
    # the tile's model: principal point near the left edge (notes: hc 17.2, vc 974.0)
    assert record.model.hc == pytest.approx(17.2, abs=0.1)
    assert record.model.vc == pytest.approx(974.0, abs=0.1)
    assert image.dtype == np.uint8 and image.shape == (968, 1288)
    np.testing.assert_array_equal(image, cv2.cvtColor(rgb, cv2.COLOR_BGR2GRAY))
    assert read_m2020(label, drop) == record


def test_the_real_right_navcam_record_with_its_real_png(tmp_path):
    drop, label = write(tmp_path, NRF, real_meta(NRF), real_png(NRF))
    record, image = load_m2020(label, drop)
    assert (record.camera, record.width, record.height) == ("right", 1288, 968)
    assert image.shape == (968, 1288) and 0 < image.mean() < 255


@pytest.mark.parametrize("real", [False, True])
def test_the_real_left_navcam_record_is_a_full_resolution_corner_tile(tmp_path, real):
    """Sol 670's record is the 1288x968 full-resolution tile in the sensor's upper-left
    corner: its principal point lies two tile widths off it, at the sensor's middle."""
    png = real_png(NLF) if real else rgb_png()[0]
    drop, label = write(tmp_path, NLF, real_meta(NLF), png)
    record = read_m2020(label, drop)
    assert (record.width, record.height, record.subframe_rect) == (1288, 968, (1, 1, 1288, 968))
    assert record.model.hc == pytest.approx(2594.8, abs=0.05)


def test_a_tiles_model_for_another_pixel_grid_is_refused(tmp_path):
    """The same model on a 1280x960 record of the whole sensor binned 4x has its principal
    point near 4 x 2594.8 on the sensor, off its middle: a model of another grid; so does it on
    a full-resolution window in the sensor's middle, unshifted for it; with no subframe to go
    by, the principal point must lie near the image itself."""
    binned = with_fields(
        NLF, subframe_rect=[1.0, 1.0, 5120.0, 3840.0], scale_factor=4, dimension="(1280,960)"
    )
    drop, label = write(tmp_path, NLF, binned, rgb_png(1280, 960)[0])
    err = refused("model_size_mismatch", label, read_m2020, label, drop)
    assert "(2594.8, 1942.6)" in err.message and "(10381, 7772) on the sensor" in err.message
    assert "scale_factor 4" in err.message
    middle = with_fields(NLF, subframe_rect=[1913.0, 1433.0, 1288.0, 968.0])
    drop, label = write(tmp_path / "middle", NLF, middle, rgb_png()[0])
    err = refused("model_size_mismatch", label, read_m2020, label, drop)
    assert "(4507, 3375) on the sensor" in err.message
    bare = with_fields(NLF, subframe_rect=None, scale_factor=None)
    drop, label = write(tmp_path / "bare", NLF, bare, rgb_png()[0])
    err = refused("model_size_mismatch", label, read_m2020, label, drop)
    assert "principal point (2594.8, 1942.6) lies far outside the 1288x968 image" in err.message
    # a rectangle off the sensor places nothing: the image alone decides, as with none
    off = with_fields(NLF, subframe_rect=[1.0, 1.0, 5152.0, 3872.0], scale_factor=4)
    drop, label = write(tmp_path / "off", NLF, off, rgb_png()[0])
    err = refused("model_size_mismatch", label, read_m2020, label, drop)
    assert "lies far outside the 1288x968 image" in err.message


def test_grey_pngs_are_read_as_they_are(tmp_path):
    grey = noise((968, 1288))
    drop, label = write(tmp_path, NRF, real_meta(NRF), png_bytes(grey))
    np.testing.assert_array_equal(load_m2020(label, drop)[1], grey)


@pytest.mark.parametrize(
    ("meta", "why"),
    [
        (b"{not json", "not JSON"),
        (b"\xff\xfe{}", "not JSON"),
        (b"[1, 2]", "not a JSON object"),
        (b"[" * 100000 + b"]" * 100000, "not JSON"),
        (with_fields(NRF, instrument=None), "instrument is missing"),
        (with_fields(NRF, instrument="MASTCAM_Z_LEFT"), "MASTCAM_Z_LEFT"),
        (with_fields(NRF, instrument="NAVCAM"), "no left or right"),
        (with_fields(NRF, instrument=7), "7"),
        (with_fields(NRF, dimension="1288x968"), "dimension"),
        (with_fields(NRF, dimension=[1288, 968]), "dimension"),
        (with_fields(NRF, dimension="(0,968)"), "not positive"),
        (with_fields(NRF, camera_model_component_list=None), "component_list is missing"),
        (with_fields(NRF, camera_model_component_list=[1, 2]), "no string"),
        (with_fields(NRF, camera_model_component_list="(1,2,3);(4,5,6)"), "4, 6 or 9 parts"),
        (with_fields(NRF, camera_model_type="CAHVOR"), "CAHVOR"),
    ],
)
def test_malformed_metadata(tmp_path, meta, why):
    drop, label = write(tmp_path, NRF, meta, rgb_png()[0])
    err = refused("malformed_label", why, read_m2020, label, drop)
    assert label in err.message


def test_malformed_component_lists(tmp_path):
    parts = real_meta(NRF)["camera_model_component_list"].split(";")
    for index, bad in [(0, "(a,b,c)"), (1, "(1,2)"), (7, "nan"), (7, "1e999")]:
        edited = ";".join(bad if i == index else p for i, p in enumerate(parts))
        meta = with_fields(NRF, camera_model_component_list=edited)
        drop, label = write(tmp_path, NRF, meta, rgb_png()[0])
        refused("malformed_label", label, read_m2020, label, drop)


def test_metadata_larger_than_the_bound(tmp_path):
    drop, label = write(tmp_path, NRF, b" " * MAX_METADATA_BYTES + b"{}", rgb_png()[0])
    refused("malformed_label", label, read_m2020, label, drop)
    assert drop.reads == []


@pytest.mark.parametrize("when", ["2023-03-11 23:26", "2023-02-30T23:26:11.688", 1678577171, None])
def test_bad_times(tmp_path, when):
    meta = real_meta(NRF)
    meta["date_taken_utc"] = when
    drop, label = write(tmp_path, NRF, meta, rgb_png()[0])
    refused("bad_time", "date_taken_utc", read_m2020, label, drop)


def test_missing_time_is_a_malformed_label(tmp_path):
    drop, label = write(tmp_path, NRF, with_fields(NRF, date_taken_utc=None), rgb_png()[0])
    refused("malformed_label", "date_taken_utc is missing", read_m2020, label, drop)


@pytest.mark.parametrize(
    ("index", "bad", "why"),
    [
        (0, "(nan,0.460145,-1.94506)", "not finite"),
        (1, "(0,0,0)", "zero vector"),
        (4, "(0.811535,-0.532626,-0.240282)", "O points away"),
        (8, "0.5", "linearity"),
    ],
)
def test_non_finite_or_degenerate_models(tmp_path, index, bad, why):
    parts = real_meta(NRF)["camera_model_component_list"].split(";")
    parts[index] = bad
    meta = with_fields(NRF, camera_model_component_list=";".join(parts))
    drop, label = write(tmp_path, NRF, meta, rgb_png()[0])
    refused("bad_camera_model", why, read_m2020, label, drop)


def test_missing_png(tmp_path):
    drop, label = write(tmp_path, NRF, real_meta(NRF), None)
    refused("missing_file", f"{NRF}.png", read_m2020, label, drop)


@pytest.mark.parametrize("label", [f"../{NRF}-metadata.json", f"/{NRF}-metadata.json"])
def test_paths_that_leave_the_drop(tmp_path, label):
    # The PNG is named after the metadata file, never by the JSON, so only the label path
    # given to the reader can escape.
    drop, _ = write(tmp_path, NRF, real_meta(NRF), rgb_png()[0])
    refused("path_escape", label, read_m2020, label, drop)


@pytest.mark.parametrize(
    ("png", "why"),
    [
        (rgb_png(1288, 967)[0], "1288x967"),
        (rgb_png(968, 1288)[0], "968x1288"),
        (png_bytes(noise((968, 1288), "u2", 65536)), "16-bit"),
        (png_bytes(noise((968, 1288, 4))), "colour type 6"),
    ],
)
def test_pngs_of_another_size_or_type(tmp_path, png, why):
    drop, label = write(tmp_path, NRF, real_meta(NRF), png)
    refused("shape_mismatch", why, read_m2020, label, drop)


def test_dimension_unlike_the_png(tmp_path):
    drop, label = write(tmp_path, NRF, with_fields(NRF, dimension="(1200,968)"), rgb_png()[0])
    refused("shape_mismatch", "1200x968", read_m2020, label, drop)


def test_truncated_empty_or_broken_pngs(tmp_path):
    png = rgb_png()[0]
    cases = [
        (png[: len(png) // 2], "bad_image", "truncated"),
        (b"", "empty_file", "empty"),
        (b"GIF89a" + b"\x00" * 64, "bad_image", "not a PNG"),
        (png[:40] + bytes(len(png) - 52) + png[-12:], "bad_image", "does not decode"),
    ]
    for data, code, why in cases:
        drop, label = write(tmp_path, NRF, real_meta(NRF), data)
        refused(code, why, read_m2020, label, drop)


def test_absurd_sizes_are_refused_before_decoding(tmp_path):
    meta = with_fields(NRF, dimension="(100000000,100000000)")
    drop, label = write(tmp_path, NRF, meta, None)
    refused("declared_too_large", label, read_m2020, label, drop)
    assert drop.reads == [label]
    drop, label = write(tmp_path, NRF, real_meta(NRF), png_header_only(100000, 100000, 8, 2))
    refused("declared_too_large", f"{NRF}.png", read_m2020, label, drop)


def test_the_real_metadata_copies_match_the_shared_ones():
    for name in (NLF, NRF):
        shared = REAL_PNGS / f"{name}-metadata.json"
        if not shared.is_file():
            pytest.skip("the shared real-data folder is not on this machine")
        assert json.loads(shared.read_text()) == real_meta(name)


@pytest.mark.parametrize(
    ("name", "head", "expected"),
    [
        (f"a/{NRF}-metadata.json", b'{\n  "link"', True),
        (f"{NRF}-metadata.json", b"  \n{", True),
        (f"{NRF}-metadata.json", b"[1]", False),
        (f"{NRF}.json", b"{", False),
        (f"{NRF}.png", b"\x89PNG", False),
    ],
)
def test_accepts(name, head, expected):
    assert accepts(name, head) is expected


# The feed's own nested record (``<image>.json``), on the real sol-1280 NavCam pair.

PAIR_LEFT = "NLF_1280_0780577966_409ECM_N0600186NCAM00301_01_295J"
PAIR_RIGHT = "NRF_1280_0780577966_409ECM_N0600186NCAM00301_01_295J"
PAIR_PNGS = SHARED_REALDATA / "m2020_raw_api_pair"
PAIR_TIME = datetime(2024, 9, 25, 23, 29, 17, 666000, timezone.utc)


def real_nested(name: str) -> dict:
    return json.loads((REALDATA_COPIES / f"{name}.json").read_text())


def write_nested(
    root: Path, name: str, meta: dict | bytes, png: bytes | None, suffix: str = ".json"
) -> tuple[FolderDrop, str]:
    """A drop with `name` + `suffix` (a dict as JSON, or raw bytes) and `name`.png."""
    folder = root / FOLDER
    folder.mkdir(parents=True, exist_ok=True)
    raw = meta if isinstance(meta, bytes) else json.dumps(meta, indent=2).encode()
    (folder / f"{name}{suffix}").write_bytes(raw)
    if png is not None:
        (folder / f"{name}.png").write_bytes(png)
    return FolderDrop(root), f"{FOLDER}/{name}{suffix}"


def pair_png() -> bytes:
    return rgb_png(1280, 960)[0]


def edited(meta: dict, keys: tuple[str, ...], value: object = None) -> dict:
    """A deep copy of `meta` with the value at `keys` replaced, or removed where `value` is None."""
    meta = json.loads(json.dumps(meta))
    parent = meta
    for key in keys[:-1]:
        parent = parent[key]
    if value is None:
        del parent[keys[-1]]
    else:
        parent[keys[-1]] = value
    return meta


def _numbers(text: str) -> list[float]:
    return [float(x) for x in text.strip("()").split(",")]


def flatten(nested: dict) -> dict:
    """The flattened record mars-raw-utils writes for a feed record (its field names and types)."""
    camera, extended = nested["camera"], nested["extended"]
    return {
        "link": nested["image_files"]["full_res"],
        "credit": nested["credit"],
        "sol": nested["sol"],
        "imageid": nested["imageid"],
        "caption": nested["caption"],
        "date_taken_utc": nested["date_taken_utc"],
        "date_taken_mars": nested["date_taken_mars"],
        "subframe_rect": _numbers(extended["subframeRect"]),
        "scale_factor": int(extended["scaleFactor"]),
        "instrument": camera["instrument"],
        "filter_name": camera["filter_name"],
        "camera_vector": _numbers(camera["camera_vector"]),
        "mast_az": float(extended["mastAz"]),
        "mast_el": float(extended["mastEl"]),
        "sclk": float(extended["sclk"]),
        "date_received": nested["date_received"],
        "sample_type": nested["sample_type"],
        "dimension": extended["dimension"],
        "camera_position": camera["camera_position"],
        "xyz": extended["xyz"],
        "camera_model_type": camera["camera_model_type"],
        "site": nested["site"],
        "drive": int(nested["drive"]),
        "camera_model_component_list": camera["camera_model_component_list"],
        **dict.fromkeys(("decompand", "debayer", "flatfield", "radiometric", "inpaint"), False),
    }


def nest(flat: dict) -> dict:
    """The feed's nested record of a flattened one (strings where the feed writes strings)."""

    def tuple_text(values: list[float]) -> str:
        return "(" + ",".join(f"{v:g}" for v in values) + ")"

    return {
        "extended": {
            "mastAz": str(flat["mast_az"]),
            "mastEl": str(flat["mast_el"]),
            "sclk": str(flat["sclk"]),
            "scaleFactor": str(flat["scale_factor"]),
            "xyz": flat["xyz"],
            "subframeRect": tuple_text(flat["subframe_rect"]),
            "dimension": flat["dimension"],
        },
        "sol": flat["sol"],
        "image_files": {"full_res": flat["link"]},
        "imageid": flat["imageid"],
        "camera": {
            "filter_name": flat["filter_name"],
            "camera_vector": tuple_text(flat["camera_vector"]),
            "camera_model_component_list": flat["camera_model_component_list"],
            "camera_position": flat["camera_position"],
            "instrument": flat["instrument"],
            "camera_model_type": flat["camera_model_type"],
        },
        "caption": flat["caption"],
        "sample_type": flat["sample_type"],
        "date_taken_utc": flat["date_taken_utc"],
        "site": flat["site"],
        "drive": str(flat["drive"]),
    }


def test_the_real_nested_pair_with_generated_pngs(tmp_path):
    png, rgb = rgb_png(1280, 960)
    records = {}
    for name in (PAIR_LEFT, PAIR_RIGHT):
        meta = real_nested(name)
        drop, label = write_nested(tmp_path, name, meta, png)
        record, image = load_m2020(label, drop)
        model = parse_component_list(
            meta["camera"]["camera_model_component_list"], units="m", image_size=(1280, 960)
        )
        assert record == ProductRecord(
            product_id=name,
            mission="m2020",
            instrument="navcam",
            camera="left" if name == PAIR_LEFT else "right",
            processing="raw",
            start_time=PAIR_TIME,
            width=1280,
            height=960,
            bit_depth=8,
            image_path=f"{FOLDER}/{name}.png",
            label_path=label,
            model=model,
            subframe_rect=(1, 1, 5120, 3840),  # the whole sensor, binned 4x
            scale_factor=4.0,
            sample_type="Full",
        )
        assert isinstance(record.model, CAHVORE)
        # the models are in the binned PNG's own pixels: principal point near its centre
        assert record.model.hc == pytest.approx(646, abs=3)
        assert record.model.vc == pytest.approx(486, abs=2)
        np.testing.assert_array_equal(image, cv2.cvtColor(rgb, cv2.COLOR_BGR2GRAY))
        assert read_m2020(label, drop) == record
        records[name] = record
    left, right = records[PAIR_LEFT], records[PAIR_RIGHT]
    pairs, unpaired = make_pairs([right, left])
    assert unpaired == [] and [(p.left, p.right) for p in pairs] == [(left, right)]
    assert pairs[0].delay_s == 0.0
    baseline = np.linalg.norm(np.subtract(right.model.c, left.model.c))
    assert baseline == pytest.approx(0.4244, abs=1e-4)


def test_the_real_nested_pair_with_its_real_pngs(tmp_path):
    records = []
    for name in (PAIR_LEFT, PAIR_RIGHT):
        path = PAIR_PNGS / f"{name}.png"
        if not path.is_file():
            pytest.skip(f"the real PNG {path.name} is not on this machine")
        drop, label = write_nested(tmp_path, name, real_nested(name), path.read_bytes())
        record, image = load_m2020(label, drop)
        assert (record.width, record.height) == (1280, 960)
        assert image.dtype == np.uint8 and image.shape == (960, 1280) and 0 < image.mean() < 255
        records.append(record)
    pairs, unpaired = make_pairs(records)
    assert len(pairs) == 1 and unpaired == []
    assert (pairs[0].left.product_id, pairs[0].right.product_id) == (PAIR_LEFT, PAIR_RIGHT)


def test_the_real_nested_copies_match_the_shared_ones():
    for name in (PAIR_LEFT, PAIR_RIGHT):
        shared = PAIR_PNGS / f"{name}.json"
        if not shared.is_file():
            pytest.skip("the shared real-data folder is not on this machine")
        assert shared.read_bytes() == (REALDATA_COPIES / f"{name}.json").read_bytes()


@pytest.mark.parametrize(
    ("name", "nested", "flat", "size"),
    [
        (PAIR_LEFT, real_nested(PAIR_LEFT), flatten(real_nested(PAIR_LEFT)), (1280, 960)),
        (PAIR_RIGHT, real_nested(PAIR_RIGHT), flatten(real_nested(PAIR_RIGHT)), (1280, 960)),
        (NRF, nest(real_meta(NRF)), real_meta(NRF), (1288, 968)),
    ],
    ids=["sol1280-left", "sol1280-right", "sol731-right"],
)
def test_nested_and_flattened_forms_give_the_same_record(tmp_path, name, nested, flat, size):
    png = rgb_png(*size)[0]
    drop, nested_label = write_nested(tmp_path, name, nested, png)
    _, flat_label = write(tmp_path, name, flat, png)
    from_nested, nested_image = load_m2020(nested_label, drop)
    from_flat, flat_image = load_m2020(flat_label, drop)
    assert from_nested.label_path == nested_label and from_flat.label_path == flat_label
    assert replace(from_nested, label_path=flat_label) == from_flat
    np.testing.assert_array_equal(nested_image, flat_image)


def test_the_flattened_pair_pairs_as_the_nested_one(tmp_path):
    png = pair_png()
    nested, flat = [], []
    for name in (PAIR_LEFT, PAIR_RIGHT):
        drop, label = write_nested(tmp_path, name, real_nested(name), png)
        nested.append(read_m2020(label, drop))
        drop, label = write(tmp_path, name, flatten(real_nested(name)), png)
        flat.append(read_m2020(label, drop))
    ids = [
        [(p.left.product_id, p.right.product_id) for p in make_pairs(r)[0]] for r in (nested, flat)
    ]
    assert ids[0] == ids[1] == [(PAIR_LEFT, PAIR_RIGHT)]


@pytest.mark.parametrize(
    ("rect", "scale", "sample_type", "expected"),
    [
        (" ( 2545, 1,2576,1936 ) ", " 2 ", "Thumbnail", ((2545, 1, 2576, 1936), 2.0, "Thumbnail")),
        (None, None, None, (None, None, None)),  # removed
        ("(1,1,2576)", "two", "", (None, None, None)),
        ("(1,1,2576,1936.5)", "0", "x" * 100, (None, None, None)),
        ([1, 1, 2576, 1936], "nan", 3, ((1, 1, 2576, 1936), None, None)),  # either form
        ({}, "1e999", ["Full"], (None, None, None)),
    ],
)
def test_the_nested_frame_geometry_is_optional(tmp_path, rect, scale, sample_type, expected):
    """What does not parse is None: the product is read, and pairs by time alone."""
    meta = real_nested(PAIR_LEFT)
    for keys, value in (
        (("extended", "subframeRect"), rect),
        (("extended", "scaleFactor"), scale),
        (("sample_type",), sample_type),
    ):
        meta = edited(meta, keys, value)
    drop, label = write_nested(tmp_path, PAIR_LEFT, meta, pair_png())
    record = read_m2020(label, drop)
    assert (record.subframe_rect, record.scale_factor, record.sample_type) == expected


@pytest.mark.parametrize(
    ("rect", "scale", "expected"),
    [
        ([2545.0, 1.0, 2576.0, 1936.0], 2, ((2545, 1, 2576, 1936), 2.0)),
        ([2545, 1, 2576, 1936], 2.0, ((2545, 1, 2576, 1936), 2.0)),
        ([1.0, 1.0, 2576.0], 0, (None, None)),
        ([1.0, 1.0, 2576.0, 1936.5], True, (None, None)),
        ([1, 1, 1e308, 1], -2, (None, None)),
        ([True, 1, 2576, 1936], [2], (None, None)),
        ("(2545,1,2576,1936)", "2", ((2545, 1, 2576, 1936), 2.0)),  # the feed's strings
    ],
)
def test_the_flattened_frame_geometry_is_optional(tmp_path, rect, scale, expected):
    drop, label = write(
        tmp_path, NRF, with_fields(NRF, subframe_rect=rect, scale_factor=scale), rgb_png()[0]
    )
    record = read_m2020(label, drop)
    assert (record.subframe_rect, record.scale_factor, record.sample_type) == (*expected, "Full")
    drop, label = write(
        tmp_path, NRF, with_fields(NRF, subframe_rect=None, scale_factor=None), rgb_png()[0]
    )
    assert read_m2020(label, drop).subframe_rect is read_m2020(label, drop).scale_factor is None


def test_the_nested_sol_670_record_is_read_and_refused_as_the_flattened_one(tmp_path):
    drop, label = write_nested(tmp_path, NLF, nest(real_meta(NLF)), rgb_png()[0])
    assert read_m2020(label, drop).subframe_rect == (1, 1, 1288, 968)
    binned = nest(
        with_fields(
            NLF, subframe_rect=[1.0, 1.0, 5120.0, 3840.0], scale_factor=4, dimension="(1280,960)"
        )
    )
    drop, label = write_nested(tmp_path / "binned", NLF, binned, rgb_png(1280, 960)[0])
    err = refused("model_size_mismatch", label, read_m2020, label, drop)
    assert "(10381, 7772) on the sensor" in err.message
    assert "extended.subframeRect '(1,1,5120,3840)'" in err.message
    assert "extended.scaleFactor '4'" in err.message


def test_a_nested_record_named_metadata_json_is_read_as_nested(tmp_path):
    drop, label = write_nested(
        tmp_path, PAIR_LEFT, real_nested(PAIR_LEFT), pair_png(), METADATA_SUFFIX
    )
    record = read_m2020(label, drop)
    assert (record.product_id, record.camera, record.start_time) == (PAIR_LEFT, "left", PAIR_TIME)


def test_upper_case_names(tmp_path):
    folder = tmp_path / FOLDER
    folder.mkdir(parents=True)
    (folder / f"{PAIR_LEFT}.JSON").write_text(json.dumps(real_nested(PAIR_LEFT)))
    (folder / f"{PAIR_LEFT}.PNG").write_bytes(pair_png())
    label = f"{FOLDER}/{PAIR_LEFT}.JSON"
    assert accepts(label, (folder / f"{PAIR_LEFT}.JSON").read_bytes()[:4096])
    record = read_m2020(label, FolderDrop(tmp_path))
    assert record.image_path == f"{FOLDER}/{PAIR_LEFT}.PNG" and record.product_id == PAIR_LEFT


def test_read_product_chooses_this_reader_for_a_nested_record(tmp_path):
    drop, label = write_nested(tmp_path, PAIR_RIGHT, real_nested(PAIR_RIGHT), pair_png())
    record = read_product(label, drop, {}, {})
    assert (record.mission, record.camera, record.product_id) == ("m2020", "right", PAIR_RIGHT)


@pytest.mark.parametrize(
    ("name", "raw"),
    [
        ("README.json", b'{"title": "Mars 2020 NavCam pair", "files": ["a.png", "a.json"]}'),
        ("checksums.json", b'[["9f86d081884c7d65", "NLF_1280.png"]]'),
    ],
)
def test_read_product_says_other_json_is_not_a_product(tmp_path, name, raw):
    (tmp_path / name).write_bytes(raw)
    with pytest.raises(NotAProduct) as info:
        read_product(name, FolderDrop(tmp_path), {}, {})
    assert info.value.reason == "not_a_product"


def test_read_product_refuses_a_broken_feed_record(tmp_path):
    drop, label = write_nested(tmp_path, PAIR_LEFT, _broken_record(), pair_png())
    refused("malformed_label", f"{label}: not JSON", read_product, label, drop, {}, {})


def _real_bytes(name: str) -> bytes:
    return (REALDATA_COPIES / f"{name}.json").read_bytes()


def _long_record() -> bytes:
    """The real record, in the feed's key order, with a caption that runs past the head."""
    meta = real_nested(PAIR_LEFT)
    meta["caption"] = "x" * 6000
    return json.dumps(meta, indent=2).encode()


def _broken_record() -> bytes:
    """The real record cut off after its camera object (so no longer JSON)."""
    text = _real_bytes(PAIR_LEFT)
    return text[: text.index(b'"caption"')] + b'"caption": '


@pytest.mark.parametrize(
    ("name", "head", "expected"),
    [
        (f"{PAIR_LEFT}.json", _real_bytes(PAIR_LEFT), True),
        (f"a/b/{PAIR_RIGHT}.json", _real_bytes(PAIR_RIGHT), True),
        (f"{PAIR_LEFT}.json", b"\xef\xbb\xbf" + _real_bytes(PAIR_LEFT), True),
        (f"{PAIR_LEFT}.json", _long_record()[:4096], True),
        (f"{PAIR_LEFT}.json", _broken_record(), True),  # read refuses it: malformed_label
        (f"{PAIR_LEFT}.json", b'{"imageid": "X", "camera": "NAVCAM_LEFT"}', True),
        (f"{PAIR_LEFT}.json", b'{"imageid": "X", "extended": {"dimension": "(1,1)"}}', True),
        (f"{PAIR_LEFT}.json", b'{"imageid": "X", "image_files": {}}', True),
        ("README.json", b'{"title": "Mars 2020 NavCam pair", "files": ["a.png", "a.json"]}', False),
        ("README.json", b'{\n  "readme": "imageid and camera are the feed\'s keys"\n}', False),
        (
            "SHA256SUMS.json",
            b'{"NLF_1280.png": "9f86d081884c7d65", "NLF_1280.json": "60303ae2"}',
            False,
        ),
        ("checksums.json", b'[["9f86d081884c7d65", "NLF_1280.png"]]', False),
        (f"{PAIR_LEFT}.json", b"[" + _real_bytes(PAIR_LEFT) + b"]", False),
        (f"{PAIR_LEFT}.json", b'"NLF_1280"', False),
        (f"{PAIR_LEFT}.json", b"", False),
        (f"{PAIR_LEFT}.json", b"\x89PNG\r\n\x1a\n", False),
        ("page.json", b'{"images": [' + _real_bytes(PAIR_LEFT) + b'], "per_page": 1}', False),
        ("page.json", (b'{"images": [' + _long_record() * 2)[:4096], False),
        (
            "nested.json",
            b'{"note": {"imageid": "X", "camera": {"instrument": "NAVCAM_LEFT"}}}',
            False,
        ),
        (f"{PAIR_LEFT}.json", json.dumps(flatten(real_nested(PAIR_LEFT))).encode(), False),
        (f"{PAIR_LEFT}.json", b'{"camera": {}, "extended": {}}', False),
        (f"{PAIR_LEFT}.png", _real_bytes(PAIR_LEFT), False),
        (f"{PAIR_LEFT}.json.txt", _real_bytes(PAIR_LEFT), False),
        (f"{PAIR_LEFT}-metadata.json", _real_bytes(PAIR_LEFT), True),
        (f"{PAIR_LEFT}.json", b'{"imageid": "X", "camera": ' + b"[" * 4000, True),
        (f"{PAIR_LEFT}.json", b'{"camera": ' + b"[" * 4000 + b'], "imageid": "X"}', False),
        (f"{PAIR_LEFT}.json", b'{"imageid": "X",, "camera": {}}', False),
        (f"{PAIR_LEFT}.json", b"{" + b" " * 4095, False),
    ],
)
def test_accepts_the_feeds_own_records_and_no_other_json(name, head, expected):
    assert accepts(name, head[:4096]) is expected


@pytest.mark.parametrize(
    ("keys", "value", "code", "why"),
    [
        (("camera",), None, "malformed_label", "camera is missing"),
        (("camera",), "NAVCAM_LEFT", "malformed_label", "camera is not a JSON object (a string)"),
        (("extended",), None, "malformed_label", "extended is missing"),
        (("extended",), [1280, 960], "malformed_label", "extended is not a JSON object (a list)"),
        (("camera", "instrument"), None, "malformed_label", "camera.instrument is missing"),
        (("camera", "instrument"), "MASTCAM_Z_LEFT", "malformed_label", "MASTCAM_Z_LEFT"),
        (("camera", "instrument"), "NAVCAM", "malformed_label", "no left or right"),
        (("camera", "instrument"), 7, "malformed_label", "camera.instrument 7"),
        (("extended", "dimension"), None, "malformed_label", "extended.dimension is missing"),
        (("extended", "dimension"), "1280x960", "malformed_label", "extended.dimension '1280x960'"),
        (("extended", "dimension"), [1280, 960], "malformed_label", "extended.dimension"),
        (("extended", "dimension"), "(0,960)", "malformed_label", "not positive"),
        (("extended", "dimension"), "(100000,100000)", "declared_too_large", "100000x100000"),
        (("extended", "dimension"), "(1280,959)", "shape_mismatch", "1280x959"),
        (
            ("camera", "camera_model_component_list"),
            None,
            "malformed_label",
            "camera.camera_model_component_list is missing",
        ),
        (("camera", "camera_model_component_list"), [1, 2], "malformed_label", "no string"),
        (
            ("camera", "camera_model_component_list"),
            "(1,2,3);(4,5,6)",
            "malformed_label",
            "4, 6 or 9",
        ),
        (
            ("camera", "camera_model_type"),
            "CAHV",
            "malformed_label",
            "camera.camera_model_type 'CAHV'",
        ),
        (("date_taken_utc",), None, "malformed_label", "date_taken_utc is missing"),
        (("date_taken_utc",), "2024-09-25 23:29", "bad_time", "date_taken_utc"),
        (("date_taken_utc",), 1727306957.666, "bad_time", "date_taken_utc"),
    ],
)
def test_malformed_nested_records(tmp_path, keys, value, code, why):
    meta = edited(real_nested(PAIR_LEFT), keys, value)
    drop, label = write_nested(tmp_path, PAIR_LEFT, meta, pair_png())
    err = refused(code, why, read_m2020, label, drop)
    assert PAIR_LEFT in err.message


@pytest.mark.parametrize(
    ("index", "bad", "code", "why"),
    [
        (0, "(a,b,c)", "malformed_label", ""),
        (1, "(1,2)", "malformed_label", ""),
        (5, "(x,0.05,-0.017)", "malformed_label", ""),
        (7, "two", "malformed_label", ""),
        (0, "(nan,0.346457,-1.90383)", "bad_camera_model", "not finite"),
        (6, "(1e999,0,0)", "bad_camera_model", "not finite"),
        (1, "(0,0,0)", "bad_camera_model", "zero vector"),
        (8, "0.5", "bad_camera_model", "linearity"),
    ],
)
def test_bad_nested_component_lists(tmp_path, index, bad, code, why):
    meta = real_nested(PAIR_LEFT)
    parts = meta["camera"]["camera_model_component_list"].split(";")
    parts[index] = bad
    meta["camera"]["camera_model_component_list"] = ";".join(parts)
    drop, label = write_nested(tmp_path, PAIR_LEFT, meta, pair_png())
    err = refused(code, why, read_m2020, label, drop)
    assert label in err.message


@pytest.mark.parametrize(
    ("raw", "why"),
    [
        (b"{not json", "not JSON"),
        (_broken_record(), "not JSON"),
        (b"[" + _real_bytes(PAIR_LEFT) + b"]", "not a JSON object (a list)"),
        (b'"NLF_1280"', "not a JSON object (a string)"),
        (b"null", "not a JSON object (a null)"),
        (b" " * MAX_METADATA_BYTES + _real_bytes(PAIR_LEFT), "more than the"),
        (b'{"imageid": ' + b"9" * 5000 + b"}", "not JSON"),
    ],
)
def test_nested_records_that_are_no_json_object(tmp_path, raw, why):
    drop, label = write_nested(tmp_path, PAIR_LEFT, raw, pair_png())
    refused("malformed_label", f"{label}: ", read_m2020, label, drop)
    refused("malformed_label", why, read_m2020, label, drop)
    assert f"{FOLDER}/{PAIR_LEFT}.png" not in drop.reads


def test_a_nested_record_without_its_png(tmp_path):
    drop, label = write_nested(tmp_path, PAIR_LEFT, real_nested(PAIR_LEFT), None)
    refused("missing_file", f"{PAIR_LEFT}.png", read_m2020, label, drop)


@pytest.mark.parametrize(
    ("png", "why"),
    [
        (rgb_png(960, 1280)[0], "960x1280"),
        (png_bytes(noise((960, 1280), "u2", 65536)), "16-bit"),
        (png_bytes(noise((960, 1280, 4))), "colour type 6"),
    ],
)
def test_a_nested_record_beside_a_png_of_another_size_or_type(tmp_path, png, why):
    drop, label = write_nested(tmp_path, PAIR_LEFT, real_nested(PAIR_LEFT), png)
    refused("shape_mismatch", why, read_m2020, label, drop)


def _paths(value: object, keys: tuple[str, ...] = ()) -> list[tuple[str, ...]]:
    if not isinstance(value, dict):
        return [keys]
    return ([keys] if keys else []) + [p for k, v in value.items() for p in _paths(v, (*keys, k))]


def test_no_edit_of_a_nested_record_gives_a_traceback(tmp_path):
    """Every field replaced by junk of every JSON type, or removed: a record or a ProductError."""
    meta = real_nested(PAIR_LEFT)
    junk = [0, -1, 1e308, True, "", "((", "(1,2)", [], [1, 2, 3], {}, {"a": [None]}, "x" * 1000]
    png = png_header_only(1280, 960, 8, 2)
    outcomes = set()
    for keys in _paths(meta):
        for value in [None, *junk]:
            candidate = edited(meta, keys, value)  # None: the field removed
            drop, label = write_nested(tmp_path, PAIR_LEFT, candidate, png)
            try:
                read_m2020(label, drop)
                outcomes.add("read")
            except ProductError as err:
                assert PAIR_LEFT in err.message and "\n" not in err.message, err.message
                outcomes.add(err.code)
    # the unread fields change nothing: the header-only PNG is what refuses those records
    assert {"bad_image", "malformed_label", "bad_time"} <= outcomes
