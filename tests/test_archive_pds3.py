"""The PDS3 / VICAR reader: MER-like attached, MSL-like detached and VICAR labels, and refusals.

The labels under tests/data/archive/ were written for these tests from the PDS3 field
descriptions of MER and MSL camera-model groups; their numbers are invented but
plausible (1024x1024 NavCams, hs about 1230 px, 0.2 m MER baseline).
"""

from __future__ import annotations

from datetime import datetime, timezone
from pathlib import Path

import numpy as np
import pytest
from archive_helpers import ARCHIVE_DATA, FolderDrop, noise, refused

from rovervision.archive.pds3 import (
    MAX_LABEL_BYTES,
    Measured,
    accepts,
    load_pds3,
    parse_odl,
    parse_utc,
    parse_vicar,
    read_pds3,
)
from rovervision.archive.records import ProductRecord
from rovervision.camera import CAHV, CAHVOR, CAHVORE

MER = (ARCHIVE_DATA / "mer_navcam_left_attached.lbl").read_text()
MSL = (ARCHIVE_DATA / "msl_navcam_left_detached.lbl").read_text()
VICAR = "  ".join((ARCHIVE_DATA / "mer_navcam_right_vicar.txt").read_text().split())  # one line
MER_IMG = "sol0014/2N127892311EFFA000P1905L0M1.IMG"
MSL_LBL = "msl/NLB_451022788EDR_F0060000NCAM00100M1.LBL"
MSL_IMG = "msl/NLB_451022788EDR_F0060000NCAM00100M1.IMG"
VICAR_IMG = "1N130512345EFF0400P1234R0M1.IMG"
MER_LABEL_BYTES = 3 * 2048  # ^IMAGE = 4 with RECORD_BYTES = 2048
MSL_HEADER_BYTES = 2 * 1024  # ^IMAGE = (..., 3) with RECORD_BYTES = 1024


def edited(text: str, old: str, new: str) -> str:
    assert old in text, old
    return text.replace(old, new)


def write_mer(root: Path, text: str | bytes = MER, pixels: np.ndarray | None = None):
    """An attached MER-like product: the label padded to 3 records, then 16-bit MSB pixels."""
    pixels = noise((1024, 1024), ">i2", 4096) if pixels is None else pixels
    head = text.encode("ascii") if isinstance(text, str) else text
    assert len(head) <= MER_LABEL_BYTES
    path = root / MER_IMG
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(head.ljust(MER_LABEL_BYTES, b" ") + pixels.tobytes())
    return FolderDrop(root), pixels


def write_msl(
    root: Path,
    text: str = MSL,
    pixels: np.ndarray | None = None,
    image: str | None = MSL_IMG,
    header: int = MSL_HEADER_BYTES,
):
    """A detached MSL-like product: the .LBL, and an .IMG of `header` bytes then 8-bit pixels."""
    pixels = noise((1024, 1024)) if pixels is None else pixels
    (root / "msl").mkdir(parents=True, exist_ok=True)
    (root / MSL_LBL).write_text(text)
    if image is not None:
        (root / image).write_bytes(b"\x00" * header + pixels.tobytes())
    return FolderDrop(root), pixels


def write_vicar(
    root: Path, text: str = VICAR, pixels: np.ndarray | None = None, before: bytes = b""
):
    """An attached VICAR product: the label NUL-padded to LBLSIZE 4096, then 16-bit LSB pixels."""
    pixels = noise((1024, 1024), "<i2", 4096) if pixels is None else pixels
    (root / VICAR_IMG).write_bytes(text.encode().ljust(4096, b"\x00") + before + pixels.tobytes())
    return FolderDrop(root), pixels


def test_mer_attached_label_with_a_cahvor_model(tmp_path):
    drop, written = write_mer(tmp_path)
    record, pixels = load_pds3(MER_IMG, drop)
    model = CAHVOR(
        c=(0.458, -0.0632, -1.2617),
        a=(0.8865162, 0.048012, 0.4601998),
        h=(385.4505, 1260.489, 234.84),
        v=(-112.8961, -6.114235, 1334.589),
        o=(0.886531, 0.04770203, 0.4602036),
        r=(1.2e-05, -0.0041, 0.0022),
        image_size=(1024, 1024),
    )
    assert record == ProductRecord(
        product_id="2N127892311EFFA000P1905L0M1",
        lid=None,
        mission="mer",
        instrument="navcam",
        camera="left",
        processing="raw",
        start_time=datetime(2004, 1, 18, 1, 15, 2, 311000, timezone.utc),
        station=None,
        mobility_id=None,
        width=1024,
        height=1024,
        bit_depth=16,
        gain=None,
        integration_ms=204.8,
        roll_deg=None,
        pitch_deg=None,
        image_path=MER_IMG,
        label_path=MER_IMG,
        model=model,
    )
    assert pixels.dtype == np.int16 and pixels.dtype.isnative
    np.testing.assert_array_equal(pixels, written)
    assert read_pds3(MER_IMG, drop) == record
    assert abs(record.model.hc - 510.3) < 0.01 and abs(record.model.hs - 1237.8) < 0.01


@pytest.mark.parametrize("on_disk", [MSL_IMG, "msl/nlb_451022788edr_f0060000ncam00100m1.img"])
def test_msl_detached_label_with_a_cahvore_model(tmp_path, on_disk):
    drop, written = write_msl(tmp_path, image=on_disk)
    record, pixels = load_pds3(MSL_LBL, drop)
    assert (record.mission, record.instrument, record.camera) == ("msl", "navcam", "left")
    assert record.product_id == "NLB_451022788EDR_F0060000NCAM00100M1"
    assert record.start_time == datetime(2014, 4, 18, 6, 42, 17, 902000, timezone.utc)
    assert record.integration_ms == pytest.approx(153.6)
    assert (record.width, record.height, record.bit_depth) == (1024, 1024, 8)
    assert (record.image_path, record.label_path) == (on_disk, MSL_LBL)
    model = record.model
    assert isinstance(model, CAHVORE) and (model.model_type, model.linearity) == (1, 1.0)
    np.testing.assert_array_equal(model.c, [0.79, 0.512, -1.951])
    np.testing.assert_array_equal(model.e, [0.00021, 0.00113, -0.00087])
    assert model.image_size == (1024, 1024)
    assert pixels.dtype == np.uint8
    np.testing.assert_array_equal(pixels, written)


def test_vicar_attached_label_with_a_cahv_model(tmp_path):
    drop, written = write_vicar(tmp_path)
    record, pixels = load_pds3(VICAR_IMG, drop)
    assert (record.mission, record.camera, record.processing) == ("mer", "right", "raw")
    assert record.product_id == "1N130512345EFF0400P1234R0M1"
    assert record.start_time == datetime(2004, 1, 30, 11, 2, 33, 456000, timezone.utc)
    assert record.integration_ms == 307.2
    assert (record.width, record.height, record.bit_depth) == (1024, 1024, 16)
    assert isinstance(record.model, CAHV) and record.model.image_size == (1024, 1024)
    np.testing.assert_array_equal(record.model.c, [0.458, 0.1368, -1.2617])
    assert pixels.dtype == np.int16 and pixels.dtype.isnative
    np.testing.assert_array_equal(pixels, written)


def test_vicar_binary_prefixes_and_header_lines_are_skipped(tmp_path):
    text = edited(edited(VICAR, "RECSIZE=2048", "RECSIZE=2052"), "NBB=0  NLB=0", "NBB=4  NLB=1")
    pixels = noise((1024, 1024), "<i2", 4096)
    rows = np.concatenate([np.full((1024, 4), 0xEE, np.uint8), pixels.view(np.uint8)], axis=1)
    drop, _ = write_vicar(tmp_path, text, rows, before=b"\xab" * 2052)
    np.testing.assert_array_equal(load_pds3(VICAR_IMG, drop)[1], pixels)


def test_detached_label_without_pointer_names_its_image_by_its_own_name(tmp_path):
    text = "".join(line for line in MSL.splitlines(True) if not line.startswith("^IMAGE"))
    drop, written = write_msl(tmp_path, text, header=0)
    record, pixels = load_pds3(MSL_LBL, drop)
    assert record.image_path == MSL_IMG
    np.testing.assert_array_equal(pixels, written)


def test_byte_pointers_and_line_prefixes(tmp_path):
    text = edited(MSL, 'M1.IMG", 3)', 'M1.IMG", 2049 <BYTES>)')
    text = edited(
        text, "SAMPLE_BITS                      = 8", "SAMPLE_BITS = 8\n  LINE_PREFIX_BYTES = 3"
    )
    pixels = noise((1024, 1024))
    rows = np.concatenate([np.full((1024, 3), 7, np.uint8), pixels], axis=1)
    drop, _ = write_msl(tmp_path, text, rows)
    np.testing.assert_array_equal(load_pds3(MSL_LBL, drop)[1], pixels)


def test_lengths_in_millimetres_are_converted_to_metres(tmp_path):
    old = "( 0.790000, 0.512000, -1.951000 )"
    drop, _ = write_msl(tmp_path, edited(MSL, old, "(790 <mm>, 512 <mm>, -1951 <mm>)"))
    np.testing.assert_allclose(read_pds3(MSL_LBL, drop).model.c, [0.79, 0.512, -1.951])


def test_odl_values_vectors_that_wrap_comments_units_and_blocks():
    label = parse_odl(
        "A = 1\n"
        "B = -2.5e3 <m>   /* a comment */\n"
        "C = ( 1, 2,\n"
        "      3.5 )\n"
        'D = "two\n     lines"\n'
        "E = 16#FF#\n"
        "F = {X, 'Y Z'}\n"
        "G = ((1, 2), (3, 4))\n"
        '^H = ("F.IMG", 12 <BYTES>)\n'
        "T = 2004-01-18T01:15:02.311Z\n"
        "GROUP = G1\n"
        "  OBJECT = O1\n"
        "    K = N/A\n"
        "  END_OBJECT\n"
        "END_GROUP = G1\n"
        "/* trailing */ END\n",
        "test.lbl",
    )
    assert label.items == {
        "A": 1,
        "B": Measured(-2500.0, "m"),
        "C": (1, 2, 3.5),
        "D": "two lines",
        "E": 255,
        "F": ("X", "Y Z"),
        "G": ((1, 2), (3, 4)),
        "^H": ("F.IMG", Measured(12.0, "BYTES")),
        "T": "2004-01-18T01:15:02.311Z",
    }
    (group,) = label.blocks
    assert (group.kind, group.name, group.items) == ("GROUP", "G1", {})
    (obj,) = group.blocks
    assert (obj.kind, obj.name, obj.items) == ("OBJECT", "O1", {"K": "N/A"})


@pytest.mark.parametrize(
    ("text", "why"),
    [
        ("A = 1\n", "ends where"),
        ("A = 1\nA = 2\nEND\n", "twice"),
        ("GROUP = G\nEND\n", "not closed"),
        ("GROUP = G\nEND_GROUP = H\nEND\n", "closes"),
        ("END_OBJECT\nEND\n", "without an open OBJECT"),
        ('A = "open\nEND\n', "unterminated string"),
        ("/* open\nEND\n", "unterminated comment"),
        ("A = 1 B\nEND\n", "expected '='"),
        ("A = (1, 2\nEND\n", "',' or ')'"),
        ("A = abc <m>\nEND\n", "no number"),
        ("END\nB = 1\n", "after END"),
        ("= 1\nEND\n", "expected a keyword"),
        ("A = " + "(" * 40 + "1" + ")" * 40 + "\nEND\n", "nested too deeply"),
        ("GROUP = (A)\nEND\n", "block name"),
    ],
)
def test_odl_syntax_errors_name_the_file_and_line(text, why):
    err = refused("malformed_label", why, parse_odl, text, "test.lbl")
    assert err.message.startswith("test.lbl: line ")


def test_vicar_values_properties_and_tasks():
    label = parse_vicar("LBLSIZE=100  A='it''s'  B=(1,2.5)  PROPERTY='P'  C=3  TASK='T'  C=4", "x")
    assert label.items == {"LBLSIZE": 100, "A": "it's", "B": (1, 2.5)}
    assert [(b.kind, b.name, b.items) for b in label.blocks] == [
        ("PROPERTY", "P", {"C": 3}),
        ("TASK", "T", {"C": 4}),
    ]
    refused("malformed_label", "starts with LBLSIZE", parse_vicar, "NL=3  LBLSIZE=100", "x")
    refused("malformed_label", "twice", parse_vicar, "LBLSIZE=100  NL=3  NL=4", "x")
    refused("malformed_label", "needs a name", parse_vicar, "LBLSIZE=100  PROPERTY=3", "x")


def test_utc_times_calendar_and_day_of_year():
    assert parse_utc("2004-030T11:02:33.456Z") == datetime(
        2004, 1, 30, 11, 2, 33, 456000, timezone.utc
    )
    assert parse_utc("2004-366T00:00:00") == datetime(2004, 12, 31, tzinfo=timezone.utc)
    assert parse_utc("2014-04-18T06:42:17.1234567") == datetime(
        2014, 4, 18, 6, 42, 17, 123456, timezone.utc
    )
    for bad in ("2003-366T00:00:00", "2004-000T00:00:00", "2004-02-30T00:00:00", "yesterday"):
        with pytest.raises(ValueError):
            parse_utc(bad)


@pytest.mark.parametrize(
    ("old", "new", "why"),
    [
        ("LINES                            = 1024", "LINES = many", "LINES"),
        ("  LINE_SAMPLES                     = 1024\n", "", "LINE_SAMPLES is missing"),
        ("LINES                            = 1024", "LINES = 0", "not positive"),
        ("= MSB_INTEGER", "= MSB_SPLIT_INTEGER", "SAMPLE_TYPE"),
        ("= NAVCAM_LEFT", "= MASTCAM_LEFT", "no NavCam"),
        ("FRAME_ID                           = LEFT", "FRAME_ID = RIGHT", "left or right"),
        ("= MER2", "= MSL", "mission"),
        ("MODEL_TYPE                       = CAHVOR", "MODEL_TYPE = PSPH", "MODEL_TYPE"),
        ("( 1.200000e-05, -4.100000e-03, 2.200000e-03 )", "(1.2e-05, 0.0)", "3-vector"),
        ("( 1.200000e-05, -4.100000e-03, 2.200000e-03 )", "(1, 2, X)", "not numeric"),
        ("( 8.865162e-01, 4.801200e-02", "( 8.865162e-01 <m>, 4.801200e-02", "unit <m>"),
        ("  MODEL_COMPONENT_5", "  MODEL_COMPONENT_7", "MODEL_COMPONENT_5 (O) is missing"),
        ("END_GROUP                          = GEOMETRIC_CAMERA_MODEL\n", "", "not closed"),
        ("END_OBJECT                         = IMAGE\nEND", "END_OBJECT = IMAGE\n", "line"),
        ("invented sol", "invent\xe9d sol", "not ASCII"),
        ("PRODUCT_TYPE                       = EDR", "PRODUCT_TYPE = BROWSE", "PRODUCT_TYPE"),
        ("^IMAGE                             = 4", "^IMAGE = (1, 2)", "not a pointer"),
        ("^IMAGE                             = 4", "RECORD_COUNT = 4", "lacks ^IMAGE"),
        ("START_TIME                         = 2004", "BEGIN_TIME = 2004", "START_TIME"),
        ("= IMAGE\n", "= TABLE\n", "IMAGE object"),
    ],
)
def test_malformed_labels(tmp_path, old, new, why):
    drop, _ = write_mer(tmp_path, edited(MER, old, new).encode("latin-1"))
    assert MER_IMG in refused("malformed_label", why, read_pds3, MER_IMG, drop).message


def test_malformed_vicar_labels(tmp_path):
    cases = [
        ("EOL=0", "EOL=1", "EOL"),
        ("RECSIZE=2048", "RECSIZE=2000", "RECSIZE"),
        ("INTFMT='LOW'", "INTFMT='MIDDLE'", "INTFMT"),
        ("TYPE='IMAGE'", "TYPE='TABULAR'", "TYPE"),
        ("LBLSIZE=4096", "LBLSIZE=99999999", "LBLSIZE"),
        ("NL=1024", "NL='many'", "NL"),
    ]
    for old, new, why in cases:
        drop, _ = write_vicar(tmp_path, edited(VICAR, old, new))
        refused("malformed_label", why, read_pds3, VICAR_IMG, drop)


def test_label_file_larger_than_the_bound(tmp_path):
    drop, _ = write_msl(tmp_path, MSL + " " * MAX_LABEL_BYTES)
    refused("malformed_label", MSL_LBL, read_pds3, MSL_LBL, drop)
    assert drop.reads == []


@pytest.mark.parametrize("time", ["2004-13-18T01:15:02Z", '"sol 14"', "2004-367T00:00:00"])
def test_bad_start_time(tmp_path, time):
    drop, _ = write_mer(tmp_path, edited(MER, "2004-01-18T01:15:02.311Z", time))
    refused("bad_time", "START_TIME", read_pds3, MER_IMG, drop)


def test_missing_files(tmp_path):
    drop, _ = write_msl(tmp_path, image=None)
    refused("missing_file", "NLB_451022788EDR_F0060000NCAM00100M1.IMG", read_pds3, MSL_LBL, drop)
    refused("missing_file", "msl/absent.LBL", read_pds3, "msl/absent.LBL", drop)


@pytest.mark.parametrize(
    "name", ["../../outside.IMG", "/etc/passwd", "a/../../../b.IMG", "c:\\\\x.IMG"]
)
def test_image_names_that_leave_the_drop(tmp_path, name):
    drop, _ = write_msl(tmp_path, edited(MSL, "NLB_451022788EDR_F0060000NCAM00100M1.IMG", name))
    refused("path_escape", MSL_LBL, read_pds3, MSL_LBL, drop)


def test_label_paths_that_leave_the_drop(tmp_path):
    drop, _ = write_msl(tmp_path)
    refused("path_escape", "../x.LBL", read_pds3, "../x.LBL", drop)
    refused("path_escape", "/x.LBL", read_pds3, "/x.LBL", drop)


def test_image_of_another_shape_or_type(tmp_path):
    drop, _ = write_msl(tmp_path, pixels=noise((1025, 1024)))
    refused("shape_mismatch", MSL_IMG, read_pds3, MSL_LBL, drop)
    assert drop.reads == [MSL_LBL]  # refused on its size, never read
    for old, new in [("BANDS                            = 1", "BANDS = 3"), ("= 8\n", "= 32\n")]:
        drop, _ = write_msl(tmp_path, edited(MSL, old, new))
        refused("shape_mismatch", "single-band", read_pds3, MSL_LBL, drop)
    drop, _ = write_vicar(tmp_path, edited(VICAR, "FORMAT='HALF'", "FORMAT='REAL'"))
    refused("shape_mismatch", "single-band", read_pds3, VICAR_IMG, drop)


def test_truncated_and_empty_images(tmp_path):
    drop, _ = write_msl(tmp_path, pixels=noise((1023, 1024)))
    refused("bad_image", "truncated", read_pds3, MSL_LBL, drop)
    (tmp_path / MSL_IMG).write_bytes(b"")
    refused("empty_file", MSL_IMG, read_pds3, MSL_LBL, drop)
    drop, _ = write_mer(tmp_path, pixels=noise((1000, 1024), ">i2"))
    refused("bad_image", "truncated", read_pds3, MER_IMG, drop)
    drop, _ = write_vicar(tmp_path, pixels=noise((1024, 1000), "<i2"))
    refused("bad_image", "truncated", read_pds3, VICAR_IMG, drop)
    (tmp_path / VICAR_IMG).write_bytes(b"")
    refused("empty_file", VICAR_IMG, read_pds3, VICAR_IMG, drop)


def test_absurd_declared_sizes_are_refused_before_anything_is_read(tmp_path):
    text = edited(MSL, "LINES                            = 1024", "LINES = 100000000")
    drop, _ = write_msl(tmp_path, text, image=None)
    refused("declared_too_large", MSL_LBL, read_pds3, MSL_LBL, drop)
    assert drop.reads == [MSL_LBL]
    text = edited(MER, "LINE_SAMPLES                     = 1024", "LINE_SAMPLES = 100000000")
    drop, _ = write_mer(tmp_path, text, pixels=noise((2, 2), ">i2"))
    refused("declared_too_large", MER_IMG, read_pds3, MER_IMG, drop)
    drop, _ = write_vicar(tmp_path, edited(VICAR, "NL=1024", "NL=100000000"), noise((1, 1), "<i2"))
    refused("declared_too_large", VICAR_IMG, read_pds3, VICAR_IMG, drop)


@pytest.mark.parametrize(
    ("old", "new", "why"),
    [
        ("( 4.580000e-01", "( 1.0e999", "not finite"),
        ("( 8.865162e-01, 4.801200e-02, 4.601998e-01 )", "(0, 0, 0)", "zero vector"),
        (
            "( 8.865162e-01, 4.801200e-02, 4.601998e-01 )",
            "(385.4505, 1260.489, 234.84)",
            "parallel",
        ),
        ("( 8.865310e-01, 4.770203e-02, 4.602036e-01 )", "(-0.88, -0.05, -0.46)", "O points away"),
    ],
)
def test_non_finite_or_degenerate_models(tmp_path, old, new, why):
    drop, _ = write_mer(tmp_path, edited(MER, old, new))
    refused("bad_camera_model", why, read_pds3, MER_IMG, drop)


def test_cahvore_type_and_linearity(tmp_path):
    drop, _ = write_msl(tmp_path, edited(MSL, "_9                = 1.0", "_9 = 0.0"))
    assert read_pds3(MSL_LBL, drop).model.linearity == 1.0  # type 1 fixes it, as JPL's cmod
    text = edited(
        edited(MSL, "_8                = 1", "_8 = 3"), "_9                = 1.0", "_9 = 0.37"
    )
    drop, _ = write_msl(tmp_path, text)
    assert read_pds3(MSL_LBL, drop).model.linearity == 0.37
    drop, _ = write_msl(tmp_path, edited(text, "_9 = 0.37", "_9 = 1e999"))
    refused("bad_camera_model", "linearity", read_pds3, MSL_LBL, drop)
    drop, _ = write_msl(tmp_path, edited(text, "_9 = 0.37", "_9 = FISHEYE"))
    refused("malformed_label", "MODEL_COMPONENT_9", read_pds3, MSL_LBL, drop)
    drop, _ = write_msl(tmp_path, edited(MSL, "_8                = 1", "_8 = 7"))
    refused("malformed_label", "MODEL_COMPONENT_8", read_pds3, MSL_LBL, drop)


def test_model_for_another_image_size(tmp_path):
    text = edited(MER, "LINES                            = 1024", "LINES = 256")
    text = edited(text, "LINE_SAMPLES                     = 1024", "LINE_SAMPLES = 256")
    drop, _ = write_mer(tmp_path, text, noise((256, 256), ">i2", 4096))
    refused("model_size_mismatch", "principal point", read_pds3, MER_IMG, drop)


def test_camera_model_groups_missing_or_repeated(tmp_path):
    drop, _ = write_mer(tmp_path, MER.replace("GEOMETRIC_CAMERA_MODEL", "GEOMETRIC_PARMS"))
    refused("missing_calibration", MER_IMG, read_pds3, MER_IMG, drop)
    second = "GROUP = GEOMETRIC_CAMERA_MODEL_PARMS\nMODEL_TYPE = CAHV\nEND_GROUP\nEND"
    drop, _ = write_mer(tmp_path, MER[: MER.rindex("END")] + second)
    refused("malformed_label", "2 camera model groups", read_pds3, MER_IMG, drop)


@pytest.mark.parametrize(
    ("name", "head", "expected"),
    [
        ("a/X.LBL", b"PDS_VERSION_ID = PDS3\r\n", True),
        ("X.lbl", b"CCSD3ZF0000100000001NJPL3IF0PDS200000001 = SFDU_LABEL\nPDS_VERSION_ID", True),
        ("X.IMG", b"PDS_VERSION_ID = PDS3", True),
        ("X.img", b"LBLSIZE=4096  FORMAT='HALF'", True),
        ("X.LBL", b"LBLSIZE=4096  FORMAT='HALF'", False),
        ("X.IMG", b"\x00\x01\x02\x03", False),
        ("X.xml", b"PDS_VERSION_ID = PDS3", False),
        ("X.LBL", b"", False),
    ],
)
def test_accepts(name, head, expected):
    assert accepts(name, head) is expected
