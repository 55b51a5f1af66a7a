"""Write rendered NavCam images as a drop laid out like ISRO's PRADAN Chandrayaan-3 NavCam bundle.

The ingest stage reads synthetic and real drops with the same code, so a drop mirrors the
real bundle ``urn:isro:isda:ch3_chr.nav``: ``nav/bundle.xml``, calibrated products under
``nav/data/calibrated/YYYYMMDD/`` (a PNG and its detached PDS4 label each), the rig's
camera model files under ``nav/calibration/`` with ``Product_File_Text`` labels, and a
collection inventory in each collection folder. Product LIDs are the file names in lower
case (:func:`product_lid`), as PDS4 requires and ISRO does for Chandrayaan-2.

Like the real labels, an observational label carries no rover pose and no per-image camera
model: the rig model is in ``calibration/``, one file per camera. The instrument fields the
real labels carry (gain setting, integration time, selected frame index, inclinometer roll
and pitch with their own timestamp) sit in ``Mission_Area``. ISRO's NavCam local data
dictionary is not public, so those fields use our own namespace, :data:`LOCAL_NAMESPACE`
(prefix :data:`LOCAL_PREFIX`), under names of our choosing; ingest must read them from that
namespace in synthetic drops and expect ISRO's own names in real ones.

Output is deterministic: times come from the observations (never the clock), products and
calibration files are written in sorted order, and XML has a fixed declaration and
indentation. Each file is written under a temporary name and moved into place, and
``bundle.xml`` is written last, so a drop with a bundle label is complete.
"""

from __future__ import annotations

import hashlib
import math
import os
import re
import secrets
import struct
import xml.etree.ElementTree as ET
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from datetime import datetime, timedelta, timezone
from pathlib import Path

BUNDLE_LID = "urn:isro:isda:ch3_chr.nav"
CALIBRATION_LID = f"{BUNDLE_LID}:calibration"
DATA_CALIBRATED_LID = f"{BUNDLE_LID}:data_calibrated"
VERSION_ID = "1.0"
INFORMATION_MODEL_VERSION = "1.11.0.0"
STATIONS = ("d32", "gnh", "kru", "nno", "bl1")
CAMERA_CODES = {"left": "ncl", "right": "ncr"}

PDS_NAMESPACE = "http://pds.nasa.gov/pds4/pds/v1"
XSI_NAMESPACE = "http://www.w3.org/2001/XMLSchema-instance"
LOCAL_NAMESPACE = "http://rover-vision.invalid/pds4/synth_ch3_nav/v1"
LOCAL_PREFIX = "rv_nav"

_SCHEMA = "https://pds.nasa.gov/pds4/pds/v1/PDS4_PDS_1B00"
_HEADER = (
    '<?xml version="1.0" encoding="UTF-8"?>\n'
    f'<?xml-model href="{_SCHEMA}.sch" schematypens="http://purl.oclc.org/dsdl/schematron"?>\n'
)
_SYNTHETIC = "Synthetic data written by rover-vision; not an ISRO product."
_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
_CALIBRATION_NAME = re.compile(r"^[a-z0-9][a-z0-9_-]*\.txt$")
_TENTH_MS = timedelta(microseconds=100)

# PDS4 labels put the PDS namespace as the default and name the others; ET's registry is
# global, and these are the prefixes any PDS4 writer would want.
ET.register_namespace("", PDS_NAMESPACE)
ET.register_namespace("xsi", XSI_NAMESPACE)
ET.register_namespace(LOCAL_PREFIX, LOCAL_NAMESPACE)


@dataclass(frozen=True)
class Observation:
    """One NavCam image product."""

    camera: str  # "left" or "right"
    start_time: datetime  # UTC, aware; names and labels carry 4 decimals of seconds
    stop_time: datetime  # start + exposure
    station: str  # ground station code: d32, gnh, kru, nno, bl1
    mobility_id: int  # rover mobility id (3 digits in names; repeats across acquisitions)
    png: bytes  # the encoded 8-bit grey PNG (already made by the caller)
    width: int
    height: int
    gain: int  # gain setting (e.g. 1-4)
    integration_lines: int  # integration time in lines (e.g. 20)
    integration_ms: float  # the same in ms (e.g. 7.0)
    frame_index: int  # selected frame index
    roll_deg: float  # inclinometer roll
    pitch_deg: float  # inclinometer pitch
    inclinometer_time: datetime


def _round(moment: datetime) -> datetime:
    """`moment` rounded to the 0.1 ms that names and labels carry."""
    moment += _TENTH_MS / 2
    return moment.replace(microsecond=moment.microsecond // 100 * 100)


def _utc(moment: datetime) -> datetime:
    return _round(moment.astimezone(timezone.utc))


def _stamp(moment: datetime) -> str:
    """The time as product names write it: ``YYYYMMDDTHHMMSSffff``."""
    return f"{moment:%Y%m%dT%H%M%S}{moment.microsecond // 100:04d}"


def _aware(moment: datetime) -> bool:
    return moment.tzinfo is not None and moment.utcoffset() is not None


def _label_time(moment: datetime) -> str:
    utc = _utc(moment)
    return f"{utc:%Y-%m-%dT%H:%M:%S}.{utc.microsecond // 100:04d}Z"


def _name(code: str, stamp: str, obs: Observation) -> str:
    return f"ch3_nav_{code}_{stamp}_d_img_{obs.station}_{obs.mobility_id:03d}"


def product_id(obs: Observation) -> str:
    """The calibrated product's name as PRADAN forms it: camera, UTC start, station, mobility."""
    if obs.camera not in CAMERA_CODES:
        raise ValueError(f"camera must be 'left' or 'right', got {obs.camera!r}")
    if not _aware(obs.start_time):
        raise ValueError(f"start_time must be timezone-aware (UTC), got {obs.start_time!r}")
    return _name(CAMERA_CODES[obs.camera], _stamp(_utc(obs.start_time)), obs)


def product_lid(name: str) -> str:
    """The product's LID: PDS4 LIDs are lowercase, so the name's ``T`` becomes ``t``.

    ISRO does the same on Chandrayaan-2 (file ``..._20200229T0739312111_...``, LID
    ``..._20200229t0739312111_...``); the file names keep the upper case.
    """
    return f"{DATA_CALIBRATED_LID}:{name.lower()}"


def _png_header(png: bytes) -> tuple[int, int, int, int]:
    """(width, height, bit depth, colour type) from the IHDR chunk, which PNG puts first."""
    if len(png) < 26 or png[:8] != _PNG_SIGNATURE or png[12:16] != b"IHDR":
        raise ValueError("not a PNG (no signature and IHDR chunk)")
    return struct.unpack(">IIBB", png[16:26])


def _name_for_errors(obs: Observation) -> str:
    """The product id, or as much of it as a faulty observation allows."""
    start = _utc(obs.start_time) if _aware(obs.start_time) else _round(obs.start_time)
    return _name(CAMERA_CODES.get(obs.camera, obs.camera), _stamp(start), obs)


def _check(obs: Observation) -> str:
    """The observation's product id, or a ValueError naming the product and what is wrong."""
    name = _name_for_errors(obs)
    if obs.camera not in CAMERA_CODES:
        raise ValueError(f"{name}: camera must be 'left' or 'right', got {obs.camera!r}")
    for field in ("start_time", "stop_time", "inclinometer_time"):
        if not _aware(getattr(obs, field)):
            raise ValueError(f"{name}: {field} must be timezone-aware (UTC)")
    name = product_id(obs)
    if obs.stop_time < obs.start_time:
        raise ValueError(f"{name}: stop_time is before start_time")
    if obs.station not in STATIONS:
        raise ValueError(f"{name}: station must be one of {STATIONS}, got {obs.station!r}")
    if not 0 <= obs.mobility_id <= 999:
        raise ValueError(f"{name}: mobility_id must have 3 digits, got {obs.mobility_id}")
    for field in ("integration_ms", "roll_deg", "pitch_deg"):
        if not math.isfinite(getattr(obs, field)):
            raise ValueError(f"{name}: {field} must be finite, got {getattr(obs, field)}")
    try:
        width, height, depth, colour = _png_header(obs.png)
    except ValueError as error:
        raise ValueError(f"{name}: {error}") from None
    if (width, height) != (obs.width, obs.height):
        raise ValueError(
            f"{name}: PNG is {width}x{height}, observation says {obs.width}x{obs.height}"
        )
    if (depth, colour) != (8, 0):
        raise ValueError(f"{name}: PNG must be 8-bit grey, got bit depth {depth} colour {colour}")
    return name


def _pds(tag: str) -> str:
    return f"{{{PDS_NAMESPACE}}}{tag}"


def _local(tag: str) -> str:
    return f"{{{LOCAL_NAMESPACE}}}{tag}"


def _add(parent: ET.Element, tag: str, text: str | None = None, **attributes: str) -> ET.Element:
    """A child element; `tag` is a PDS4 name unless already qualified as ``{namespace}name``."""
    child = ET.SubElement(parent, tag if tag.startswith("{") else _pds(tag), attributes)
    child.text = text
    return child


def _reference(parent: ET.Element, lid: str, reference_type: str) -> None:
    reference = _add(parent, "Internal_Reference")
    _add(reference, "lid_reference", lid)
    _add(reference, "reference_type", reference_type)


def _root(product_class: str) -> ET.Element:
    return ET.Element(
        _pds(product_class),
        {f"{{{XSI_NAMESPACE}}}schemaLocation": f"{PDS_NAMESPACE} {_SCHEMA}.xsd"},
    )


def _identification(
    root: ET.Element, lid: str, title: str, product_class: str, year: int, description: str
) -> ET.Element:
    area = _add(root, "Identification_Area")
    _add(area, "logical_identifier", lid)
    _add(area, "version_id", VERSION_ID)
    _add(area, "title", title)
    _add(area, "information_model_version", INFORMATION_MODEL_VERSION)
    _add(area, "product_class", product_class)
    citation = _add(area, "Citation_Information")
    _add(citation, "author_list", "rover-vision")
    _add(citation, "publication_year", str(year))
    _add(citation, "description", description)
    return area


def _context(
    area: ET.Element, start: str, stop: str, to_investigation: str, processing_level: str = ""
) -> None:
    """Time span, mission, rover and camera, target: the context every NavCam label states."""
    times = _add(area, "Time_Coordinates")
    _add(times, "start_date_time", start)
    _add(times, "stop_date_time", stop)
    if processing_level:
        summary = _add(area, "Primary_Result_Summary")
        _add(summary, "purpose", "Science")
        _add(summary, "processing_level", processing_level)
    investigation = _add(area, "Investigation_Area")
    _add(investigation, "name", "Chandrayaan-3")
    _add(investigation, "type", "Mission")
    _reference(investigation, "urn:isro:isda:ch3_chr:context:mission", to_investigation)
    system = _add(area, "Observing_System")
    _add(system, "name", "Chandrayaan-3")
    for name, kind, lid, reference_type in (
        ("Chandrayaan-3 Rover Module", "Spacecraft", "inst_host_spacecraft", "is_instrument_host"),
        ("Navigational Camera", "Instrument", "inst_nav", "is_instrument"),
    ):
        component = _add(system, "Observing_System_Component")
        _add(component, "name", name)
        _add(component, "type", kind)
        _reference(component, f"urn:isro:isda:ch3_chr:context:{lid}", reference_type)
    target = _add(area, "Target_Identification")
    _add(target, "name", "Moon")
    _add(target, "type", "Satellite")
    _reference(target, "urn:nasa:pds:context:target:satellite.earth.moon", "data_to_target")


def _file(area: ET.Element, name: str, data: bytes) -> None:
    file = _add(area, "File")
    _add(file, "file_name", name)
    _add(file, "file_size", str(len(data)), unit="byte")
    _add(file, "md5_checksum", hashlib.md5(data, usedforsecurity=False).hexdigest())


def _xml(root: ET.Element) -> bytes:
    ET.indent(root, space="    ")
    return (_HEADER + ET.tostring(root, encoding="unicode") + "\n").encode("utf-8")


def _observation_label(obs: Observation, name: str) -> bytes:
    root = _root("Product_Observational")
    camera = f"{obs.camera} camera"
    _identification(
        root,
        product_lid(name),
        f"Chandrayaan-3 Rover NavCam calibrated {camera} image {_label_time(obs.start_time)}",
        "Product_Observational",
        _utc(obs.start_time).year,
        f"NavCam calibrated {camera} image. {_SYNTHETIC}",
    )
    area = _add(root, "Observation_Area")
    start, stop = _label_time(obs.start_time), _label_time(obs.stop_time)
    _context(area, start, stop, "data_to_investigation", processing_level="Calibrated")
    parameters = _add(_add(area, "Mission_Area"), _local("NavCam_Parameters"))
    _add(parameters, _local("gain_setting"), str(obs.gain))
    _add(parameters, _local("integration_time_lines"), str(obs.integration_lines))
    _add(parameters, _local("integration_time"), repr(float(obs.integration_ms)), unit="ms")
    _add(parameters, _local("selected_frame_index"), str(obs.frame_index))
    inclinometer = _add(parameters, _local("Inclinometer"))
    _add(inclinometer, _local("inclinometer_date_time"), _label_time(obs.inclinometer_time))
    _add(inclinometer, _local("roll"), repr(float(obs.roll_deg)), unit="deg")
    _add(inclinometer, _local("pitch"), repr(float(obs.pitch_deg)), unit="deg")
    files = _add(root, "File_Area_Observational")
    _file(files, f"{name}.png", obs.png)
    image = _add(files, "Array_2D_Image")
    _add(image, "offset", "0", unit="byte")
    _add(image, "axes", "2")
    _add(image, "axis_index_order", "Last Index Fastest")
    _add(image, "description", "8-bit grey image, PNG encoded")
    _add(_add(image, "Element_Array"), "data_type", "UnsignedByte")
    for axis, elements, sequence in (("Line", obs.height, 1), ("Sample", obs.width, 2)):
        array = _add(image, "Axis_Array")
        _add(array, "axis_name", axis)
        _add(array, "elements", str(elements))
        _add(array, "sequence_number", str(sequence))
    return _xml(root)


def _calibration_label(file_name: str, data: bytes, year: int) -> bytes:
    stem = file_name.removesuffix(".txt")
    root = _root("Product_File_Text")
    title = f"NavCam calibration file {stem}"
    _identification(
        root,
        f"{CALIBRATION_LID}:{stem}",
        title,
        "Product_File_Text",
        year,
        f"{title}. {_SYNTHETIC}",
    )
    files = _add(root, "File_Area_Text")
    _file(files, file_name, data)
    stream = _add(files, "Stream_Text")
    _add(stream, "offset", "0", unit="byte")
    _add(stream, "parsing_standard_id", "7-Bit ASCII Text")
    _add(stream, "record_delimiter", "Carriage-Return Line-Feed")
    return _xml(root)


def _bundle_label(observations: Sequence[Observation]) -> bytes:
    start = min(_utc(obs.start_time) for obs in observations)
    stop = max(_utc(obs.stop_time) for obs in observations)
    root = _root("Product_Bundle")
    area = _identification(
        root,
        BUNDLE_LID,
        "Chandrayaan-3 Rover NavCam Mobility Experiment (synthetic, rover-vision)",
        "Product_Bundle",
        stop.year,
        f"Chandrayaan-3 Rover NavCam calibrated image products. {_SYNTHETIC}",
    )
    detail = _add(_add(area, "Modification_History"), "Modification_Detail")
    _add(detail, "modification_date", f"{stop:%Y-%m-%d}")
    _add(detail, "version_id", VERSION_ID)
    _add(detail, "description", f"Drop dated by its last observation. {_SYNTHETIC}")
    _context(
        _add(root, "Context_Area"),
        f"{start:%Y-%m-%d}Z",
        f"{stop:%Y-%m-%d}Z",
        "bundle_to_investigation",
    )
    _add(_add(root, "Bundle"), "bundle_type", "Archive")
    for lid, kind in ((CALIBRATION_LID, "calibration"), (DATA_CALIBRATED_LID, "data")):
        member = _add(root, "Bundle_Member_Entry")
        _add(member, "lid_reference", lid)
        _add(member, "member_status", "Primary")
        _add(member, "reference_type", f"bundle_has_{kind}_collection")
    return _xml(root)


def _inventory(lids: Sequence[str]) -> bytes:
    return "".join(f"P,{lid}::{VERSION_ID}\r\n" for lid in lids).encode("ascii")


def _crlf(name: str, text: str) -> bytes:
    """The file's records with CRLF delimiters, as the real labels declare."""
    if not text.isascii():
        raise ValueError(f"calibration file {name}: text must be 7-bit ASCII")
    return text.replace("\r\n", "\n").replace("\r", "\n").replace("\n", "\r\n").encode("ascii")


def _write(out_dir: Path, relative: Path, data: bytes) -> Path:
    """Write `data` under a temporary name and move it into place, so readers never see half."""
    target = out_dir / relative
    target.parent.mkdir(parents=True, exist_ok=True)
    temporary = target.with_name(f".{target.name}.{secrets.token_hex(8)}.tmp")
    try:
        descriptor = os.open(temporary, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666)
        with os.fdopen(descriptor, "wb") as out:
            out.write(data)
            out.flush()
            os.fsync(out.fileno())
        os.replace(temporary, target)
    except BaseException:
        temporary.unlink(missing_ok=True)
        raise
    return relative


def write_drop(
    out_dir: Path, observations: Sequence[Observation], calibration: Mapping[str, str]
) -> list[Path]:
    """Write `observations` and the rig's `calibration` files as a PRADAN-style drop.

    `calibration` maps a file name (``ch3_nav_left_cahv.txt``) to its text. Everything is
    checked before the first file is written, so a refused drop leaves nothing behind.
    Returns the files written, relative to `out_dir`, in the order written.
    """
    if not observations:
        raise ValueError("a drop needs at least one observation")
    products: dict[str, Observation] = {}
    for obs in observations:
        name = _check(obs)
        if name in products:
            raise ValueError(f"{name}: two observations give this product id")
        products[name] = obs
    texts: dict[str, bytes] = {}
    for file_name in sorted(calibration):
        if not _CALIBRATION_NAME.fullmatch(file_name):
            raise ValueError(f"calibration file name {file_name!r} is not a lowercase .txt name")
        texts[file_name] = _crlf(file_name, calibration[file_name])

    out_dir = Path(out_dir)
    nav = Path("nav")
    data = nav / "data" / "calibrated"
    written: list[Path] = []
    for name in sorted(products):
        obs = products[name]
        folder = data / f"{_utc(obs.start_time):%Y%m%d}"
        written.append(_write(out_dir, folder / f"{name}.png", obs.png))
        written.append(_write(out_dir, folder / f"{name}.xml", _observation_label(obs, name)))
    written.append(
        _write(
            out_dir,
            data / "collection_data_calibrated_inventory.csv",
            _inventory([product_lid(name) for name in sorted(products)]),
        )
    )
    year = max(_utc(obs.stop_time) for obs in observations).year
    for file_name, text in texts.items():
        stem = file_name.removesuffix(".txt")
        written.append(_write(out_dir, nav / "calibration" / file_name, text))
        label = _calibration_label(file_name, text, year)
        written.append(_write(out_dir, nav / "calibration" / f"{stem}.xml", label))
    written.append(
        _write(
            out_dir,
            nav / "calibration" / "collection_calibration_inventory.csv",
            _inventory([f"{CALIBRATION_LID}:{name.removesuffix('.txt')}" for name in texts]),
        )
    )
    written.append(_write(out_dir, nav / "bundle.xml", _bundle_label(observations)))
    return written
