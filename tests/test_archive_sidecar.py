"""The sidecar reader: a PNG with a .cahv/.cahvor/.cahvore of the same stem and no label."""

from __future__ import annotations

from datetime import datetime, timezone
from pathlib import Path

import numpy as np
import pytest
from archive_helpers import (
    ARCHIVE_DATA,
    REALDATA_COPIES,
    FolderDrop,
    noise,
    png_bytes,
    png_header_only,
    refused,
)

from rovervision.archive.records import ProductRecord
from rovervision.archive.sidecar import MAX_SIDECAR_BYTES, accepts, load_sidecar, read_sidecar
from rovervision.camera import CAHV, CAHVORE, parse_model

CAHVORE_TEXT = (ARCHIVE_DATA / "navcam_cahvore.txt").read_text()  # 640x480, metres
ISRO_LEFT = (REALDATA_COPIES / "ch3_nav_left_cahv.txt").read_text()  # 1024x1024, millimetres
CH3 = "ch3_nav_nrl_20230825T1040153807_d_img_d32_003"
SITE = "site3_L_2024-05-01T12-30-45.250"
FOLDER = "drop/sol0001"


def write(
    root: Path,
    stem: str,
    text: str | bytes,
    png: bytes | None,
    suffix: str = ".cahvore",
) -> tuple[FolderDrop, str]:
    folder = root / FOLDER
    folder.mkdir(parents=True, exist_ok=True)
    raw = text.encode() if isinstance(text, str) else text
    (folder / f"{stem}{suffix}").write_bytes(raw)
    if png is not None:
        (folder / f"{stem}.png").write_bytes(png)
    return FolderDrop(root), f"{FOLDER}/{stem}{suffix}"


def grey_png(width: int = 640, height: int = 480, dtype: str = "u1") -> bytes:
    return png_bytes(noise((height, width), dtype, 256 if dtype == "u1" else 65536))


def test_chandrayaan_style_cahv_sidecar_in_millimetres(tmp_path):
    image = noise((1024, 1024))
    drop, label = write(tmp_path, CH3, ISRO_LEFT, png_bytes(image), ".cahv")
    record, pixels = load_sidecar(label, drop, units="mm", mission="ch3")
    assert record == ProductRecord(
        product_id=CH3,
        lid=None,
        mission="ch3",
        instrument="navcam",
        camera="left",
        processing="raw",
        start_time=datetime(2023, 8, 25, 10, 40, 15, 380700, timezone.utc),
        station=None,
        mobility_id=None,
        width=1024,
        height=1024,
        bit_depth=8,
        gain=None,
        integration_ms=None,
        roll_deg=None,
        pitch_deg=None,
        image_path=f"{FOLDER}/{CH3}.png",
        label_path=label,
        model=parse_model(ISRO_LEFT, units="mm"),
    )
    assert isinstance(record.model, CAHV)
    np.testing.assert_allclose(record.model.c, [-0.01475594, 0.12424118, 0.32607168])
    np.testing.assert_array_equal(pixels, image)
    assert read_sidecar(label, drop, units="mm", mission="ch3") == record


def test_jpl_cahvore_sidecar_in_metres_with_a_16_bit_png(tmp_path):
    image = noise((480, 640), "u2", 65536)
    drop, label = write(tmp_path, SITE, CAHVORE_TEXT, png_bytes(image))
    record, pixels = load_sidecar(label, drop)
    assert (record.camera, record.processing, record.mission) == ("left", "raw", "unknown")
    assert record.start_time == datetime(2024, 5, 1, 12, 30, 45, 250000, timezone.utc)
    assert (record.width, record.height, record.bit_depth) == (640, 480, 16)
    assert isinstance(record.model, CAHVORE) and record.model.image_size == (640, 480)
    np.testing.assert_array_equal(record.model.c, [0.41, 0.06, 1.52])
    np.testing.assert_array_equal(record.model.e, [0.00012, 0.0021, -0.0009])
    assert pixels.dtype == np.uint16
    np.testing.assert_array_equal(pixels, image)


def test_a_model_without_dimensions_takes_the_image_size(tmp_path):
    text = CAHVORE_TEXT.replace("Dimensions = 640 480\n", "")
    drop, label = write(tmp_path, SITE, text, grey_png())
    assert read_sidecar(label, drop).model.image_size == (640, 480)


@pytest.mark.parametrize(
    ("stem", "camera", "processing", "time"),
    [
        (
            "ch3_nav_ncr_20230825T1040561234_d_img_d32_003",
            "right",
            "calibrated",
            datetime(2023, 8, 25, 10, 40, 56, 123400, timezone.utc),
        ),
        ("navcam-right-20240501_123045", "right", "raw", datetime(2024, 5, 1, 12, 30, 45)),
        ("LEFT_20240501T123045.5", "left", "raw", datetime(2024, 5, 1, 12, 30, 45, 500000)),
        ("frame_R_20240501t123045123456", "right", "raw", datetime(2024, 5, 1, 12, 30, 45, 123456)),
    ],
)
def test_camera_processing_and_time_from_the_name(tmp_path, stem, camera, processing, time):
    drop, label = write(tmp_path, stem, CAHVORE_TEXT, grey_png())
    record = read_sidecar(label, drop)
    assert (record.camera, record.processing) == (camera, processing)
    assert record.start_time == time.replace(tzinfo=timezone.utc)


@pytest.mark.parametrize("stem", ["navcam_20240501T123045", "pair_L_R_20240501T123045"])
def test_names_without_exactly_one_camera(tmp_path, stem):
    drop, label = write(tmp_path, stem, CAHVORE_TEXT, grey_png())
    refused("malformed_label", label, read_sidecar, label, drop)


@pytest.mark.parametrize(
    ("stem", "why"),
    [
        ("navcam_L", "0 timestamps"),
        ("L_20240501T123045_20240501T123046", "2 timestamps"),
        ("L_20241301T123045", "month"),
        ("L_20240501T256045", "hour"),
        ("L_2024-0501T123045", "0 timestamps"),
    ],
)
def test_names_without_exactly_one_valid_timestamp(tmp_path, stem, why):
    drop, label = write(tmp_path, stem, CAHVORE_TEXT, grey_png())
    refused("bad_time", why, read_sidecar, label, drop)


@pytest.mark.parametrize(
    ("text", "suffix", "why"),
    [
        ("this is not a camera model\n", ".cahvore", "lacks C, A, H, V"),
        (CAHVORE_TEXT.replace("C = 0.41 0.06 1.52", "C = 0.41 0.06"), ".cahvore", "needs 3"),
        (CAHVORE_TEXT.replace("C = 0.41", "C = zero"), ".cahvore", "not numeric"),
        (CAHVORE_TEXT.replace("invented", "invent\xe9d").encode("latin-1"), ".cahvore", "ASCII"),
        (CAHVORE_TEXT, ".cahv", "CAHVORE model"),
        (CAHVORE_TEXT.replace("Model = CAHVORE1", "Model = PSPH"), ".cahvore", "unknown model"),
        (CAHVORE_TEXT + "T = nan\n", ".cahvore", "integer"),
        (CAHVORE_TEXT.replace("640 480", "1e999 480"), ".cahvore", "integer"),
        (CAHVORE_TEXT + " " * MAX_SIDECAR_BYTES, ".cahvore", "bytes, more than"),
    ],
)
def test_malformed_sidecars(tmp_path, text, suffix, why):
    drop, label = write(tmp_path, SITE, text, grey_png(), suffix)
    assert label in refused("malformed_label", why, read_sidecar, label, drop).message


def test_missing_image_or_sidecar(tmp_path):
    drop, label = write(tmp_path, SITE, CAHVORE_TEXT, None)
    refused("missing_file", f"{SITE}.png", read_sidecar, label, drop)
    absent = f"{FOLDER}/L_20240501T123045.cahv"
    refused("missing_file", absent, read_sidecar, absent, drop)


@pytest.mark.parametrize("label", ["../L_20240501T123045.cahv", "/drops/L_20240501T123045.cahv"])
def test_paths_that_leave_the_drop(tmp_path, label):
    drop, _ = write(tmp_path, SITE, CAHVORE_TEXT, grey_png())
    refused("path_escape", label, read_sidecar, label, drop)


def test_pngs_of_another_type(tmp_path):
    drop, label = write(tmp_path, SITE, CAHVORE_TEXT, png_bytes(noise((480, 640, 3))))
    refused("shape_mismatch", "colour type 2", read_sidecar, label, drop)


def test_truncated_and_empty_files(tmp_path):
    png = grey_png()
    drop, label = write(tmp_path, SITE, CAHVORE_TEXT, png[: len(png) - 100])
    refused("bad_image", "truncated", read_sidecar, label, drop)
    drop, label = write(tmp_path, SITE, CAHVORE_TEXT, b"")
    refused("empty_file", f"{SITE}.png", read_sidecar, label, drop)
    drop, label = write(tmp_path, SITE, b"", png)
    refused("empty_file", label, read_sidecar, label, drop)


def test_absurd_png_sizes_are_refused_before_decoding(tmp_path):
    drop, label = write(tmp_path, SITE, CAHVORE_TEXT, png_header_only(100000, 100000))
    refused("declared_too_large", f"{SITE}.png", read_sidecar, label, drop)


@pytest.mark.parametrize(
    ("old", "new", "why"),
    [
        ("C = 0.41 0.06 1.52", "C = nan 0.06 1.52", "not finite"),
        ("A = 0.9775517 0.03413686 -0.2079117", "A = 0 0 0", "zero vector"),
        ("O = 0.9777046 0.0334045 -0.2073109", "O = -0.9777046 0 0.2", "O points away"),
        ("Dimensions = 640 480", "Dimensions = 0 480", "positive"),
    ],
)
def test_non_finite_or_degenerate_models(tmp_path, old, new, why):
    drop, label = write(tmp_path, SITE, CAHVORE_TEXT.replace(old, new), grey_png())
    assert label in refused("bad_camera_model", why, read_sidecar, label, drop).message


def test_models_for_another_image_size(tmp_path):
    drop, label = write(tmp_path, SITE, CAHVORE_TEXT, grey_png(320, 240))
    refused("model_size_mismatch", "for 640x480 images, not 320x240", read_sidecar, label, drop)
    text = CAHVORE_TEXT.replace("Dimensions = 640 480\n", "")
    drop, label = write(tmp_path, SITE, text, grey_png(160, 120))
    refused("model_size_mismatch", "principal point", read_sidecar, label, drop)


def test_units_must_be_metres_or_millimetres(tmp_path):
    drop, label = write(tmp_path, SITE, CAHVORE_TEXT, grey_png())
    with pytest.raises(ValueError, match="units"):
        read_sidecar(label, drop, units="ft")  # type: ignore[arg-type]


@pytest.mark.parametrize(
    ("name", "head", "expected"),
    [
        ("a/x_L_20240501T123045.cahv", b"C = 1 2 3", True),
        ("x.CAHVOR", b"# comment\nModel = CAHVOR", True),
        ("x.cahvore", b"Model = CAHVORE1", True),
        ("x.cahv", b"\x89PNG\r\n", False),
        ("x.cahv", b"", False),
        ("x.txt", b"Model = CAHV", False),
        ("x.png", b"\x89PNG", False),
    ],
)
def test_accepts(name, head, expected):
    assert accepts(name, head) is expected
