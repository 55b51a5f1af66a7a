"""The synthetic drop is laid out and labelled like ISRO's real PRADAN NavCam bundle."""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import logging
import re
from collections.abc import Iterator
from datetime import datetime, timedelta, timezone
from pathlib import Path

import cv2
import numpy as np
import pds4_tools
import pytest
from defusedxml import ElementTree as SafeET

from roverpipeline.synth.archive import (
    LOCAL_NAMESPACE,
    Observation,
    product_id,
    write_drop,
)

PDS = "{http://pds.nasa.gov/pds4/pds/v1}"
LOCAL = f"{{{LOCAL_NAMESPACE}}}"
REALDATA = Path(__file__).parent / "data" / "realdata"

# Real raw product ids and start times from PRADAN file names (shared realdata, section 1.2).
REAL_PRODUCTS = (
    ("ch3_nav_nrl_20230823T1801171121_d_img_d32_001", "2023-08-23T18:01:17.112100"),
    ("ch3_nav_nrr_20230824T1415423708_d_img_d32_002", "2023-08-24T14:15:42.370800"),
    ("ch3_nav_nrl_20230825T1040153807_d_img_d32_003", "2023-08-25T10:40:15.380700"),
    ("ch3_nav_nrl_20230826T1910175356_d_img_gnh_005", "2023-08-26T19:10:17.535600"),
    ("ch3_nav_nrr_20230827T0345344591_d_img_bl1_006", "2023-08-27T03:45:34.459100"),
    ("ch3_nav_nrl_20230829T0528081571_d_img_nno_015", "2023-08-29T05:28:08.157100"),
    ("ch3_nav_nrr_20230830T0412211503_d_img_kru_027", "2023-08-30T04:12:21.150300"),
)
REAL_NAME = (
    r"ch3_nav_(?P<cam>{cams})_(?P<time>\d{{8}}T\d{{10}})"
    r"_d_img_(?P<station>[a-z0-9]{{3}})_(?P<mob>\d{{3}})"
)
RAW_ID = re.compile(REAL_NAME.format(cams="nrl|nrr"))
CALIBRATED_ID = re.compile(REAL_NAME.format(cams="ncl|ncr"))
LABEL_TIME = re.compile(r"\d{4}-\d\d-\d\dT\d\d:\d\d:\d\d\.\d{4}Z")


def _png(width: int, height: int, flip: bool = False) -> bytes:
    gradient = np.add.outer(np.arange(height) * 2, np.arange(width) * 3).astype(np.uint8)
    ok, encoded = cv2.imencode(".png", gradient[:, ::-1] if flip else gradient)
    assert ok
    return encoded.tobytes()


def _observation(
    camera: str, start: datetime, station: str, mobility: int, **changes
) -> Observation:
    obs = Observation(
        camera=camera,
        start_time=start,
        stop_time=start + timedelta(milliseconds=7),
        station=station,
        mobility_id=mobility,
        png=_png(64, 48, flip=camera == "right"),
        width=64,
        height=48,
        gain=2,
        integration_lines=20,
        integration_ms=7.0,
        frame_index=3,
        roll_deg=-1.375,
        pitch_deg=0.625,
        inclinometer_time=start - timedelta(seconds=2.5),
    )
    return dataclasses.replace(obs, **changes)


def _pair(left_start: datetime, station: str, mobility: int, gain: int) -> list[Observation]:
    right_start = left_start + timedelta(seconds=40.1286)
    return [
        _observation("left", left_start, station, mobility, gain=gain),
        _observation("right", right_start, station, mobility, gain=gain, roll_deg=2.0),
    ]


OBSERVATIONS = (
    _pair(datetime(2023, 8, 25, 10, 40, 15, 380700, tzinfo=timezone.utc), "d32", 3, 2)
    + _pair(datetime(2023, 8, 25, 14, 29, 2, 559300, tzinfo=timezone.utc), "d32", 3, 1)
    + _pair(datetime(2023, 9, 2, 8, 58, 23, 837700, tzinfo=timezone.utc), "nno", 47, 4)
)
CALIBRATION = {
    name: (REALDATA / name).read_text()
    for name in ("ch3_nav_left_cahv.txt", "ch3_nav_right_cahv.txt")
}


@pytest.fixture(scope="module")
def drop(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, list[Path]]:
    out = tmp_path_factory.mktemp("drop")
    return out, write_drop(out, OBSERVATIONS, CALIBRATION)


def _files(root: Path) -> set[Path]:
    return {path.relative_to(root) for path in root.rglob("*") if path.is_file()}


def _observational_labels(out: Path) -> list[Path]:
    return sorted((out / "nav" / "data" / "calibrated").glob("*/*.xml"))


def _text(root, path: str) -> str:
    value = root.findtext(path)
    assert value is not None, path
    return value


def test_the_drop_has_every_expected_file_and_nothing_else(drop):
    out, written = drop
    days = {
        "20230825": (
            "ch3_nav_ncl_20230825T1040153807_d_img_d32_003",
            "ch3_nav_ncr_20230825T1040555093_d_img_d32_003",
            "ch3_nav_ncl_20230825T1429025593_d_img_d32_003",
            "ch3_nav_ncr_20230825T1429426879_d_img_d32_003",
        ),
        "20230902": (
            "ch3_nav_ncl_20230902T0858238377_d_img_nno_047",
            "ch3_nav_ncr_20230902T0859039663_d_img_nno_047",  # the real right id of that pair
        ),
    }
    expected = {
        Path("nav/bundle.xml"),
        Path("nav/data/calibrated/collection_data_calibrated_inventory.csv"),
        Path("nav/calibration/collection_calibration_inventory.csv"),
        *(
            Path("nav/calibration") / f"ch3_nav_{cam}_cahv.{ext}"
            for cam in ("left", "right")
            for ext in ("txt", "xml")
        ),
    }
    for day, names in days.items():
        expected |= {
            Path(f"nav/data/calibrated/{day}/{n}.{ext}") for n in names for ext in ("png", "xml")
        }
    assert len(expected) == 19
    assert _files(out) == expected
    assert len(written) == len(set(written)) and set(written) == expected
    assert written[-1] == Path("nav/bundle.xml")


def test_product_ids_follow_the_real_naming():
    for real, _ in REAL_PRODUCTS:
        assert RAW_ID.fullmatch(real), real
    for obs in OBSERVATIONS:
        match = CALIBRATED_ID.fullmatch(product_id(obs))
        assert match and match["cam"] == {"left": "ncl", "right": "ncr"}[obs.camera]
    for real, start in REAL_PRODUCTS:
        raw = RAW_ID.fullmatch(real)
        camera = "left" if raw["cam"] == "nrl" else "right"
        start_time = datetime.fromisoformat(start).replace(tzinfo=timezone.utc)
        obs = _observation(camera, start_time, raw["station"], int(raw["mob"]))
        assert product_id(obs) == real.replace("_nrl_", "_ncl_").replace("_nrr_", "_ncr_")


def test_times_are_utc_rounded_to_a_tenth_of_a_millisecond():
    ist = timezone(timedelta(hours=5, minutes=30))
    start = datetime(2023, 8, 25, 16, 10, 15, 380660, tzinfo=ist)  # 10:40:15.38066 UTC
    assert product_id(_observation("left", start, "d32", 3)).split("_")[3] == "20230825T1040153807"


@contextlib.contextmanager
def _pds4_tools_log() -> Iterator[list[logging.LogRecord]]:
    """What pds4_tools logs; its logger does not propagate, so caplog would not see it."""
    records: list[logging.LogRecord] = []
    handler = logging.Handler(logging.DEBUG)
    handler.emit = records.append
    logger = logging.getLogger("PDS4ToolsLogger")
    logger.addHandler(handler)
    try:
        yield records
    finally:
        logger.removeHandler(handler)


def test_every_label_reads_in_pds4_tools_without_warnings(drop):
    out, _ = drop
    labels = sorted(out.rglob("*.xml"))
    assert len(labels) == 9
    with _pds4_tools_log() as records:
        structures = {
            label: pds4_tools.read(str(label), lazy_load=True, quiet=True) for label in labels
        }
    assert [r.getMessage() for r in records if r.levelno >= logging.WARNING] == []
    for label, found in structures.items():
        if label.parent.name == "calibration" or label.name == "bundle.xml":
            assert len(found) == 0  # no array or table: the text is the product
            continue
        obs = next(o for o in OBSERVATIONS if product_id(o) == label.stem)
        (image,) = found
        assert image.type == "Array_2D_Image"
        assert image.meta_data.dimensions() == [obs.height, obs.width]
        assert image.meta_data["Element_Array"]["data_type"] == "UnsignedByte"
        assert image.meta_data["offset"] == 0
        assert image.meta_data["axis_index_order"] == "Last Index Fastest"
        axes = [
            (a["axis_name"], a["elements"], a["sequence_number"])
            for a in image.meta_data["Axis_Array"]
        ]
        assert axes == [("Line", obs.height, 1), ("Sample", obs.width, 2)]
        lid = found.label.findtext("Identification_Area/logical_identifier")
        assert lid == f"urn:isro:isda:ch3_chr.nav:data_calibrated:{label.stem.lower()}"


def test_pds4_tools_reads_the_label_but_not_the_png_pixels(drop):
    """It takes an Array_2D_Image as raw bytes; ingest decodes the PNG itself, as for real drops."""
    out, _ = drop
    label = _observational_labels(out)[0]
    (image,) = pds4_tools.read(str(label), lazy_load=True, quiet=True)
    with pytest.raises(ValueError, match="reshape"):
        _ = image.data
    png = cv2.imdecode(np.fromfile(label.with_suffix(".png"), np.uint8), cv2.IMREAD_UNCHANGED)
    assert list(png.shape) == image.meta_data.dimensions()


def test_observational_labels_carry_the_real_fields(drop):
    out, _ = drop
    labels = _observational_labels(out)
    assert len(labels) == len(OBSERVATIONS)
    for obs in OBSERVATIONS:
        name = product_id(obs)
        label = out / "nav/data/calibrated" / f"{obs.start_time:%Y%m%d}" / f"{name}.xml"
        root = SafeET.parse(label).getroot()
        assert root.tag == f"{PDS}Product_Observational"
        ident = f"{PDS}Identification_Area/{PDS}"
        assert (
            _text(root, ident + "logical_identifier")
            == f"urn:isro:isda:ch3_chr.nav:data_calibrated:{name.lower()}"
        )
        assert _text(root, ident + "version_id") == "1.0"
        assert _text(root, ident + "information_model_version") == "1.11.0.0"
        assert _text(root, ident + "product_class") == "Product_Observational"
        assert obs.camera in _text(root, ident + "title")

        area = root.find(f"{PDS}Observation_Area")
        start = _text(area, f"{PDS}Time_Coordinates/{PDS}start_date_time")
        stop = _text(area, f"{PDS}Time_Coordinates/{PDS}stop_date_time")
        assert LABEL_TIME.fullmatch(start) and LABEL_TIME.fullmatch(stop)
        assert (
            start == f"{obs.start_time:%Y-%m-%dT%H:%M:%S}.{obs.start_time.microsecond // 100:04d}Z"
        )
        assert datetime.fromisoformat(stop[:-1] + "+00:00") == obs.stop_time
        assert _text(area, f"{PDS}Investigation_Area/{PDS}name") == "Chandrayaan-3"
        components = [_text(c, f"{PDS}name") for c in area.iter(f"{PDS}Observing_System_Component")]
        assert components == ["Chandrayaan-3 Rover Module", "Navigational Camera"]
        assert _text(area, f"{PDS}Target_Identification/{PDS}name") == "Moon"

        parameters = area.find(f"{PDS}Mission_Area/{LOCAL}NavCam_Parameters")
        assert int(_text(parameters, f"{LOCAL}gain_setting")) == obs.gain
        assert int(_text(parameters, f"{LOCAL}integration_time_lines")) == obs.integration_lines
        integration = parameters.find(f"{LOCAL}integration_time")
        assert float(integration.text) == obs.integration_ms and integration.get("unit") == "ms"
        assert int(_text(parameters, f"{LOCAL}selected_frame_index")) == obs.frame_index
        inclinometer = parameters.find(f"{LOCAL}Inclinometer")
        for tag, value in (("roll", obs.roll_deg), ("pitch", obs.pitch_deg)):
            element = inclinometer.find(LOCAL + tag)
            assert float(element.text) == value and element.get("unit") == "deg"
        when = _text(inclinometer, f"{LOCAL}inclinometer_date_time")
        assert LABEL_TIME.fullmatch(when)
        assert datetime.fromisoformat(when[:-1] + "+00:00") == obs.inclinometer_time

        png = (label.parent / f"{name}.png").read_bytes()
        assert png == obs.png
        file = root.find(f"{PDS}File_Area_Observational/{PDS}File")
        assert _text(file, f"{PDS}file_name") == f"{name}.png"
        assert int(_text(file, f"{PDS}file_size")) == len(png)
        assert file.find(f"{PDS}file_size").get("unit") == "byte"
        assert _text(file, f"{PDS}md5_checksum") == hashlib.md5(png).hexdigest()
        decoded = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_UNCHANGED)
        axes = root.findall(f"{PDS}File_Area_Observational/{PDS}Array_2D_Image/{PDS}Axis_Array")
        sizes = {_text(a, f"{PDS}axis_name"): int(_text(a, f"{PDS}elements")) for a in axes}
        assert decoded.dtype == np.uint8 and sizes == {
            "Line": decoded.shape[0],
            "Sample": decoded.shape[1],
        }


def test_observational_labels_carry_no_pose_and_no_camera_model(drop):
    out, _ = drop
    words = (
        "pose|position|orientation|quaternion|rotation|translation|attitude|cahv|camera_model"
        "|geometry|coordinate_space|vector|discipline_area"
    )
    forbidden = re.compile(rf"(?<![a-z])({words})(?![a-z])", re.IGNORECASE)  # not "purpose"
    assert forbidden.search("Rover_Pose") and not forbidden.search("purpose")
    for label in _observational_labels(out):
        root = SafeET.parse(label).getroot()
        for element in root.iter():
            assert not forbidden.search(element.tag), (label.name, element.tag)
            assert not forbidden.search(element.text or ""), (label.name, element.text)
        parameters = root.find(f"{PDS}Observation_Area/{PDS}Mission_Area/{LOCAL}NavCam_Parameters")
        leaves = {e.tag.removeprefix(LOCAL) for e in parameters.iter() if len(e) == 0}
        expected = {
            "gain_setting",
            "integration_time_lines",
            "integration_time",
            "selected_frame_index",
        }
        assert leaves == expected | {"inclinometer_date_time", "roll", "pitch"}


def test_calibration_files_use_crlf_and_have_text_labels(drop):
    out, _ = drop
    folder = out / "nav" / "calibration"
    for name, text in CALIBRATION.items():
        data = (folder / name).read_bytes()
        assert b"\n" in data and data.count(b"\n") == data.count(b"\r\n") == data.count(b"\r")
        assert data == text.replace("\n", "\r\n").encode("ascii")
        root = SafeET.parse(folder / name.replace(".txt", ".xml")).getroot()
        assert root.tag == f"{PDS}Product_File_Text"
        stem = name.removesuffix(".txt")
        lid = _text(root, f"{PDS}Identification_Area/{PDS}logical_identifier")
        assert lid == f"urn:isro:isda:ch3_chr.nav:calibration:{stem}"
        file = root.find(f"{PDS}File_Area_Text/{PDS}File")
        assert _text(file, f"{PDS}file_name") == name
        assert int(_text(file, f"{PDS}file_size")) == len(data)
        assert _text(file, f"{PDS}md5_checksum") == hashlib.md5(data).hexdigest()
        stream = root.find(f"{PDS}File_Area_Text/{PDS}Stream_Text")
        assert _text(stream, f"{PDS}record_delimiter") == "Carriage-Return Line-Feed"
        assert _text(stream, f"{PDS}parsing_standard_id") == "7-Bit ASCII Text"


def _inventory(path: Path) -> list[str]:
    data = path.read_bytes()
    assert data.endswith(b"\r\n") and data.count(b"\n") == data.count(b"\r\n")
    lines = data.decode("ascii").split("\r\n")[:-1]
    for line in lines:
        assert re.fullmatch(r"P,urn:isro:isda:ch3_chr\.nav:[a-z_]+:[a-z0-9_]+::1\.0", line), line
    return [line[2:].removesuffix("::1.0") for line in lines]


def test_inventories_list_every_product_by_its_label_lid(drop):
    out, _ = drop
    nav = out / "nav"
    data = _inventory(nav / "data/calibrated/collection_data_calibrated_inventory.csv")
    calibration = _inventory(nav / "calibration/collection_calibration_inventory.csv")
    assert data == sorted(
        f"urn:isro:isda:ch3_chr.nav:data_calibrated:{product_id(o).lower()}" for o in OBSERVATIONS
    )
    assert calibration == [
        "urn:isro:isda:ch3_chr.nav:calibration:ch3_nav_left_cahv",
        "urn:isro:isda:ch3_chr.nav:calibration:ch3_nav_right_cahv",
    ]
    lids = {
        _text(SafeET.parse(label).getroot(), f"{PDS}Identification_Area/{PDS}logical_identifier")
        for label in nav.rglob("*.xml")
        if label.name != "bundle.xml"
    }
    assert lids == set(data) | set(calibration)


def test_bundle_label_spans_the_observations_and_says_it_is_synthetic(drop):
    out, _ = drop
    root = SafeET.parse(out / "nav" / "bundle.xml").getroot()
    assert root.tag == f"{PDS}Product_Bundle"
    ident = root.find(f"{PDS}Identification_Area")
    assert _text(ident, f"{PDS}logical_identifier") == "urn:isro:isda:ch3_chr.nav"
    assert _text(ident, f"{PDS}product_class") == "Product_Bundle"
    description = _text(ident, f"{PDS}Citation_Information/{PDS}description")
    assert "Synthetic" in description and "rover-vision" in description
    times = root.find(f"{PDS}Context_Area/{PDS}Time_Coordinates")
    assert _text(times, f"{PDS}start_date_time") == "2023-08-25Z"
    assert _text(times, f"{PDS}stop_date_time") == "2023-09-02Z"
    members = [_text(m, f"{PDS}lid_reference") for m in root.iter(f"{PDS}Bundle_Member_Entry")]
    assert members == [
        "urn:isro:isda:ch3_chr.nav:calibration",
        "urn:isro:isda:ch3_chr.nav:data_calibrated",
    ]


def test_same_inputs_in_any_order_give_byte_identical_drops(drop, tmp_path):
    out, written = drop
    again = write_drop(tmp_path, OBSERVATIONS[::-1], dict(reversed(CALIBRATION.items())))
    assert again == written
    for relative in written:
        assert (tmp_path / relative).read_bytes() == (out / relative).read_bytes(), relative
    first = (out / "nav" / "bundle.xml").read_text().splitlines()
    assert first[0] == '<?xml version="1.0" encoding="UTF-8"?>'
    assert first[3].startswith("    <Identification_Area>")


def test_rewriting_a_drop_replaces_its_files(tmp_path):
    write_drop(tmp_path, OBSERVATIONS[:2], CALIBRATION)
    changed = [dataclasses.replace(OBSERVATIONS[0], gain=3), OBSERVATIONS[1]]
    written = write_drop(tmp_path, changed, CALIBRATION)
    assert _files(tmp_path) == set(written)
    label = tmp_path / written[1]
    assert SafeET.parse(label).getroot().findtext(f".//{LOCAL}gain_setting") == "3"


def test_a_failed_write_leaves_no_temporary_file(tmp_path):
    (tmp_path / "nav" / "bundle.xml").mkdir(parents=True)
    with pytest.raises(OSError):
        write_drop(tmp_path, OBSERVATIONS[:2], CALIBRATION)
    assert not [path for path in tmp_path.rglob("*") if path.name.endswith(".tmp")]


LEFT = OBSERVATIONS[0]
NAIVE = LEFT.start_time.replace(tzinfo=None)


@pytest.mark.parametrize(
    ("observations", "message"),
    [
        pytest.param(
            [
                LEFT,
                dataclasses.replace(LEFT, start_time=LEFT.start_time + timedelta(microseconds=30)),
            ],
            r"ch3_nav_ncl_20230825T1040153807_d_img_d32_003: two observations",
            id="same-product-id",
        ),
        pytest.param(
            [dataclasses.replace(LEFT, camera="centre")],
            r"ch3_nav_centre_20230825T1040153807_d_img_d32_003: camera must be",
            id="camera",
        ),
        pytest.param(
            [dataclasses.replace(LEFT, start_time=NAIVE)],
            r"ch3_nav_ncl_20230825T1040153807_d_img_d32_003: start_time must be timezone-aware",
            id="naive-start",
        ),
        pytest.param(
            [dataclasses.replace(LEFT, stop_time=NAIVE)],
            r"ch3_nav_ncl_.*: stop_time must be timezone-aware",
            id="naive-stop",
        ),
        pytest.param(
            [dataclasses.replace(LEFT, inclinometer_time=NAIVE)],
            r"ch3_nav_ncl_.*: inclinometer_time must be timezone-aware",
            id="naive-inclinometer",
        ),
        pytest.param(
            [dataclasses.replace(LEFT, width=48, height=64)],
            r"ch3_nav_ncl_20230825T1040153807_d_img_d32_003: PNG is 64x48, observation says 48x64",
            id="png-size",
        ),
        pytest.param(
            [
                dataclasses.replace(
                    LEFT, png=cv2.imencode(".png", np.zeros((48, 64, 3), np.uint8))[1].tobytes()
                )
            ],
            r"ch3_nav_ncl_.*: PNG must be 8-bit grey",
            id="png-colour",
        ),
        pytest.param(
            [dataclasses.replace(LEFT, png=b"GIF89a" + bytes(40))],
            r"ch3_nav_ncl_.*: not a PNG",
            id="not-png",
        ),
        pytest.param(
            [dataclasses.replace(LEFT, station="xyz")],
            r"ch3_nav_ncl_.*_xyz_003: station must be one of",
            id="station",
        ),
    ],
)
def test_bad_observations_are_refused_before_anything_is_written(tmp_path, observations, message):
    with pytest.raises(ValueError, match=message):
        write_drop(tmp_path, [OBSERVATIONS[1], *observations], CALIBRATION)
    assert _files(tmp_path) == set()


def test_an_empty_drop_is_refused(tmp_path):
    with pytest.raises(ValueError, match="at least one observation"):
        write_drop(tmp_path, [], CALIBRATION)


def test_bad_calibration_names_and_text_are_refused(tmp_path):
    with pytest.raises(ValueError, match=r"'Left\.cahv'"):
        write_drop(tmp_path, OBSERVATIONS[:1], {"Left.cahv": "C = 0 0 0\n"})
    with pytest.raises(ValueError, match=r"ch3_nav_left_cahv\.txt: text must be 7-bit ASCII"):
        write_drop(tmp_path, OBSERVATIONS[:1], {"ch3_nav_left_cahv.txt": "C = 0 0 0 µm\n"})
    assert _files(tmp_path) == set()
