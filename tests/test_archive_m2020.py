"""The Mars 2020 raw-image reader, on the two real NavCam records and on every refusal.

The JSON copies are in tests/data/realdata/; the real PNGs stay in the shared real-data
folder, so the tests that need them skip where it is absent and the others use a
generated PNG of the real size (1288 x 968, 8-bit RGB like the real ones).
"""

from __future__ import annotations

import functools
import json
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

from rovervision.archive.m2020 import MAX_METADATA_BYTES, accepts, load_m2020, read_m2020
from rovervision.archive.records import ProductRecord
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
def test_the_real_left_navcam_model_is_for_the_full_frame(tmp_path, real):
    png = real_png(NLF) if real else rgb_png()[0]
    drop, label = write(tmp_path, NLF, real_meta(NLF), png)
    err = refused("model_size_mismatch", label, read_m2020, label, drop)
    assert "principal point (2594.8, 1942.6)" in err.message  # full-frame pixels
    assert "scale_factor 1" in err.message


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
