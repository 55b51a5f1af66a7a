"""Mars 2020 raw images from NASA's raw-image feed: a JSON record beside its PNG, in two layouts.

The layouts, and which file is the image:

- flattened: ``<image>-metadata.json``, as mars-raw-utils writes it, describes ``<image>.png``;
- nested: the feed's own per-image record, ``<image>.json`` (any ``*.json`` that is not a
  ``-metadata.json``), describes ``<image>.png``.

The layout is told by the content (a ``camera`` or ``extended`` key makes a record nested, so
a ``-metadata.json`` holding the feed's record is read as nested), the image by the record's
file name, never by a name or URL inside the JSON. Upper-case ``.JSON``/``.PNG`` names work too.

Where each field is read from, flattened | nested:

- instrument and camera: ``instrument`` | ``camera.instrument``, a NavCam or HazCam name with
  exactly one LEFT or RIGHT token (NAVCAM_LEFT, FRONT_HAZCAM_RIGHT_A): instrument ``navcam`` or
  ``hazcam``, camera ``left`` or ``right``;
- model: ``camera_model_component_list`` | ``camera.camera_model_component_list``, the string
  "C;A;H;V[;O;R[;E;T;P]]" in metres, checked against ``camera_model_type`` |
  ``camera.camera_model_type`` where given (CAHV, CAHVOR, CAHVORE);
- declared width and height: ``dimension`` | ``extended.dimension``, the string "(w,h)";
- start_time: ``date_taken_utc`` | ``date_taken_utc`` ("2024-09-25T23:29:17.666", UTC);
- subframe_rect and scale_factor: ``subframe_rect`` and ``scale_factor`` |
  ``extended.subframeRect`` and ``extended.scaleFactor``, the rectangle (x, y, w, h) on the
  sensor and the binning (``[1.0, 1.0, 2576.0, 1936.0]`` and ``2`` as mars-raw-utils writes
  them, ``"(1,1,2576,1936)"`` and ``"2"`` as the feed does; either form in either layout),
  also named in the model_size_mismatch message;
- sample_type: ``sample_type`` | ``sample_type`` ("Full", "Thumbnail"). This and the two
  above are optional: one missing or not parsing (the rectangle not four whole numbers, the
  scale not a number from 1 to 256, the type not a short name) is None, never a refusal;
- product_id: the PNG's stem; width and height: the PNG's own (which must equal the declared
  dimension); bit_depth 8, mission ``m2020``, processing ``raw``;
- station and mobility_id: None in both layouts, so pairing groups a mission's NavCam (or
  HazCam) images together and pairs a left with the right of the same frame geometry taken at
  or just after its time (a real NavCam pair has the same ``date_taken_utc``, and so do the
  quadrant tiles of one frame, told apart by their subframe rectangle);
- not read: ``imageid``, ``sol``, ``site``, ``drive``, ``sclk``, ``attitude``, ``xyz``, mast
  azimuth and elevation, ``camera_vector`` and ``camera_position`` (they repeat the model's A and
  C), ``filter_name``, ``image_files``/``link`` (URLs), ``caption``, ``credit``, ``title``,
  ``date_taken_mars``, ``date_received``; mars-raw-utils' own flags
  (``decompand``, ``debayer``...).

The model is the tile's as delivered: it is taken exactly as written, and the subframe
rectangle and scale factor never move or rescale it. They tell which frame a product is, for
pairing, and where on the sensor the tile lies, which the check of the model against the PNG
uses (`model_mismatch`): a full-resolution tile in a corner of the sensor (the sol-670
record's) has its principal point two or three tile widths off the tile, near the middle of
the 5120x3840 sensor, where every NavCam model of the feed has it. A model whose principal
point falls outside the sensor's middle half, or off the image where no tile agrees with the
PNG's size, is refused, the message naming what the feed claims. The browse PNGs are 8-bit
RGB (or grey); RGB is turned grey with OpenCV's luminance weights.

Which files are records (``accepts``, from the first 4096 bytes): a ``*-metadata.json`` that
opens a JSON object; a ``*.json`` whose head is a JSON object with the top-level key
``imageid`` and one of ``camera``, ``extended``, ``image_files`` (the feed's record). The head
is walked key by key, so a record longer than the head, or broken after those keys, still
counts (and a broken one is then refused with its reason). Other JSON (a README.json, a
checksum list, an array, a feed page listing records under ``images``) is not a record.
"""

from __future__ import annotations

import json
import posixpath
import re
from dataclasses import dataclass
from datetime import datetime
from typing import Any

import cv2
import numpy as np

from rovervision.archive.images import check_declared_size, decode_png, png_header, resolve
from rovervision.archive.pds3 import parse_utc, read_bounded, shown
from rovervision.archive.records import MAX_IMAGE_PIXELS, DropFiles, ProductError, ProductRecord
from rovervision.archive.sidecar import model_error_code
from rovervision.camera import (
    CameraModel,
    CameraModelError,
    image_size_mismatch,
    parse_component_list,
)

METADATA_SUFFIX = "-metadata.json"
JSON_SUFFIX = ".json"
MAX_METADATA_BYTES = 1024 * 1024
MAX_PNG_BYTES = 4 * MAX_IMAGE_PIXELS  # more than any 8-bit RGB PNG of the largest allowed size
FEED_KEYS = frozenset({"camera", "extended", "image_files"})  # with "imageid": a feed record
NESTED_KEYS = ("camera", "extended")  # a record with either is in the nested layout
_PNG_END = b"\x00\x00\x00\x00IEND\xaeB`\x82"  # an empty IEND chunk, as every PNG ends
_DIMENSION = re.compile(r"\(\s*(\d{1,9})\s*,\s*(\d{1,9})\s*\)")
_RECT = re.compile(r"\(\s*(\d{1,9})\s*,\s*(\d{1,9})\s*,\s*(\d{1,9})\s*,\s*(\d{1,9})\s*\)")
_SAMPLE_TYPE = re.compile(r"[A-Za-z][A-Za-z0-9 _-]{0,31}")
_MAX_RECT = 10**9  # the bound on a rectangle's numbers, as the regexes' 9 digits
_SPACE = re.compile(r"[ \t\n\r]*")
_GREY, _RGB = 0, 2  # PNG colour types
# the sensor of Mars 2020's engineering cameras, NavCams and HazCams alike (Maki et al.
# 2020): every product of theirs is a window of it, binned by its scale factor
ECAM_SENSOR = (5120, 3840)
MAX_SCALE = 256  # the coarsest binning a record's scale factor is taken for


@dataclass(frozen=True)
class Layout:
    """Where a layout keeps each field the reader uses, as a path of keys."""

    name: str
    instrument: tuple[str, ...]
    components: tuple[str, ...]
    model_type: tuple[str, ...]
    dimension: tuple[str, ...]
    subframe: tuple[str, ...]
    scale: tuple[str, ...]
    sample_type: tuple[str, ...]
    time: tuple[str, ...]


FLATTENED = Layout(
    name="flattened",
    instrument=("instrument",),
    components=("camera_model_component_list",),
    model_type=("camera_model_type",),
    dimension=("dimension",),
    subframe=("subframe_rect",),
    scale=("scale_factor",),
    sample_type=("sample_type",),
    time=("date_taken_utc",),
)
NESTED = Layout(
    name="nested",
    instrument=("camera", "instrument"),
    components=("camera", "camera_model_component_list"),
    model_type=("camera", "camera_model_type"),
    dimension=("extended", "dimension"),
    subframe=("extended", "subframeRect"),
    scale=("extended", "scaleFactor"),
    sample_type=("sample_type",),
    time=("date_taken_utc",),
)


def accepts(label_path: str, head: bytes) -> bool:
    """A ``*-metadata.json`` that opens a JSON object, or a ``*.json`` whose head is the
    feed's record: a JSON object with ``imageid`` and one of `FEED_KEYS` at its top level."""
    lower = label_path.lower()
    if lower.endswith(METADATA_SUFFIX):
        return _without_bom(head).lstrip()[:1] == b"{"
    if lower.endswith(JSON_SUFFIX):
        keys = top_level_keys(head)
        return "imageid" in keys and not keys.isdisjoint(FEED_KEYS)
    return False


def top_level_keys(head: bytes) -> set[str]:
    """The keys of the JSON object that `head` opens, as far as the head reads: a key counts
    once its colon is read, even if its value runs past the head's end or is broken.
    Nothing nested counts; a head that opens no object has none."""
    text = _without_bom(head).decode("utf-8", errors="ignore")  # a cut last character goes
    decoder = json.JSONDecoder()
    keys: set[str] = set()
    at = _SPACE.match(text).end()
    if text[at : at + 1] != "{":
        return keys
    at += 1
    while True:
        at = _SPACE.match(text, at).end()
        if text[at : at + 1] != '"':
            return keys
        try:
            key, at = decoder.raw_decode(text, at)
        except ValueError:
            return keys
        at = _SPACE.match(text, at).end()
        if text[at : at + 1] != ":":
            return keys
        keys.add(key)
        at = _SPACE.match(text, at + 1).end()
        try:
            _, at = decoder.raw_decode(text, at)
        except (ValueError, RecursionError):
            return keys
        at = _SPACE.match(text, at).end()
        if text[at : at + 1] != ",":
            return keys
        at += 1


def read_m2020(label_path: str, files: DropFiles) -> ProductRecord:
    """The record of a Mars 2020 raw image, once every check has passed and its PNG decodes."""
    return load_m2020(label_path, files)[0]


def load_m2020(label_path: str, files: DropFiles) -> tuple[ProductRecord, np.ndarray]:
    """The record and the image as 8-bit grey (an RGB PNG as its luminance, as OpenCV weighs it)."""
    label_path = resolve("", label_path, label_path)
    stem = _stem(label_path)
    meta = _metadata(files, label_path)
    layout = NESTED if any(key in meta for key in NESTED_KEYS) else FLATTENED
    instrument, camera = _instrument(meta, layout, label_path)
    start_time = _start_time(meta, layout, label_path)
    width, height = _dimension(meta, layout, label_path)
    model = _model(meta, layout, (width, height), label_path)
    # The PNG's name is the record's own, never a name the JSON gives (its links are URLs).
    image_path = _image_path(files, stem, label_path)
    data = read_bounded(files, image_path, MAX_PNG_BYTES, "declared_too_large")
    png_width, png_height, depth, colour = png_header(data, image_path)
    check_declared_size(png_width, png_height, image_path)
    if (png_width, png_height) != (width, height):
        raise ProductError(
            "shape_mismatch",
            f"{image_path}: the PNG is {png_width}x{png_height}, "
            f"the record's {_dotted(layout.dimension)} is {width}x{height}",
        )
    if depth != 8 or colour not in (_GREY, _RGB):
        raise ProductError(
            "shape_mismatch",
            f"{image_path}: the PNG has {depth}-bit samples of colour type {colour}; "
            "Mars 2020 raw images are 8-bit grey or RGB",
        )
    subframe = _subframe_rect(_optional(meta, layout.subframe))
    scale = _scale_factor(_optional(meta, layout.scale))
    reason = model_mismatch(model, (png_width, png_height), subframe, scale)
    if reason is not None:
        raise ProductError(
            "model_size_mismatch",
            f"{label_path}: {reason} (the feed claims {_dotted(layout.subframe)} "
            f"{shown(_optional(meta, layout.subframe))} and {_dotted(layout.scale)} "
            f"{shown(_optional(meta, layout.scale))})",
        )
    image = _decode(data, image_path, colour, (width, height))
    record = ProductRecord(
        product_id=posixpath.basename(image_path)[: -len(".png")],
        mission="m2020",
        instrument=instrument,
        camera=camera,
        processing="raw",
        start_time=start_time,
        width=width,
        height=height,
        bit_depth=8,
        image_path=image_path,
        label_path=label_path,
        model=model,
        subframe_rect=subframe,
        scale_factor=scale,
        sample_type=_sample_type(_optional(meta, layout.sample_type)),
    )
    return record, image


def model_mismatch(
    model: CameraModel,
    size: tuple[int, int],
    subframe: tuple[int, int, int, int] | None,
    scale: float | None,
) -> str | None:
    """Why `model` cannot be the model of the PNG of `size`, or None if it can.

    A tile of the sensor (a subframe rectangle on the sensor and a scale that give the PNG's
    size) can have its principal point far off the tile: a full-resolution tile in a corner of
    the 5120-wide sensor has it two or three tile widths away. Such a model fits where its
    principal point, taken back to sensor pixels through the tile, lies in the sensor's
    middle half, around its optical axis; a model of another grid (unshifted for its window,
    or for another binning) lands a quarter of the sensor or more from it. Without such a
    tile the principal point must lie near the image (`image_size_mismatch`)."""
    if subframe is None or scale is None:
        return image_size_mismatch(model, size)
    width, height = size
    sensor_width, sensor_height = ECAM_SENSOR
    x, y, w, h = subframe
    on_sensor = x >= 1 and y >= 1 and x - 1 + w <= sensor_width and y - 1 + h <= sensor_height
    if not on_sensor or round(w / scale) != width or round(h / scale) != height:
        return image_size_mismatch(model, size)
    # sensor pixels of the principal point (pixel centres; the rectangle's origin is 1-based)
    u = (x - 1) + scale * (model.hc + 0.5) - 0.5
    v = (y - 1) + scale * (model.vc + 0.5) - 0.5
    near_u = abs(u - sensor_width / 2) <= sensor_width / 4
    near_v = abs(v - sensor_height / 2) <= sensor_height / 4
    if near_u and near_v:
        return None
    return (
        f"principal point ({model.hc:.1f}, {model.vc:.1f}) of the {width}x{height} tile lies at "
        f"({u:.0f}, {v:.0f}) on the sensor, outside the middle half of its "
        f"{sensor_width}x{sensor_height} pixels: the model is for another pixel grid"
    )


def _without_bom(data: bytes) -> bytes:
    return data[3:] if data.startswith(b"\xef\xbb\xbf") else data


def _stem(label_path: str) -> str:
    """The path of the record without its suffix: its image is this stem plus .png."""
    lower = label_path.lower()
    for suffix in (METADATA_SUFFIX, JSON_SUFFIX):
        if lower.endswith(suffix) and len(posixpath.basename(lower)) > len(suffix):
            return label_path[: -len(suffix)]
    raise ProductError(
        "malformed_label", f"{label_path}: not a *{METADATA_SUFFIX} or *{JSON_SUFFIX} file"
    )


def _image_path(files: DropFiles, stem: str, label_path: str) -> str:
    """``<stem>.png``, or ``<stem>.PNG`` where only that one is in the drop."""
    path = resolve("", stem + ".png", label_path)
    upper = resolve("", stem + ".PNG", label_path)
    return upper if not files.exists(path) and files.exists(upper) else path


def _metadata(files: DropFiles, path: str) -> dict[str, Any]:
    data = read_bounded(files, path, MAX_METADATA_BYTES, "malformed_label")
    try:
        meta = json.loads(data.decode("utf-8-sig"))
    except (UnicodeDecodeError, ValueError, RecursionError) as err:
        raise ProductError("malformed_label", f"{path}: not JSON: {str(err)[:200]}") from None
    if not isinstance(meta, dict):
        raise ProductError(
            "malformed_label", f"{path}: the metadata is not a JSON object (a {_kind(meta)})"
        )
    return meta


def _kind(value: Any) -> str:
    return {list: "list", str: "string", bool: "boolean", type(None): "null"}.get(
        type(value), "number"
    )


def _dotted(keys: tuple[str, ...]) -> str:
    return ".".join(keys)


def _field(meta: dict[str, Any], keys: tuple[str, ...], path: str) -> Any:
    """The value at `keys`, refused as malformed where it or an object above it is missing."""
    value: Any = meta
    for depth, key in enumerate(keys):
        if not isinstance(value, dict):
            raise ProductError(
                "malformed_label",
                f"{path}: {_dotted(keys[:depth])} is not a JSON object (a {_kind(value)})",
            )
        if key not in value:
            raise ProductError(
                "malformed_label", f"{path}: {_dotted(keys[: depth + 1])} is missing"
            )
        value = value[key]
    return value


def _optional(meta: dict[str, Any], keys: tuple[str, ...]) -> Any:
    """The value at `keys`, or None where anything on the way is missing or no object."""
    value: Any = meta
    for key in keys:
        if not isinstance(value, dict):
            return None
        value = value.get(key)
    return value


def _instrument(meta: dict[str, Any], layout: Layout, path: str) -> tuple[str, str]:
    """(navcam or hazcam, left or right) from e.g. NAVCAM_LEFT or FRONT_HAZCAM_RIGHT_A."""
    value = _field(meta, layout.instrument, path)
    tokens = value.upper().split("_") if isinstance(value, str) else []
    family = "navcam" if "NAVCAM" in tokens else "hazcam" if "HAZCAM" in tokens else None
    sides = [t.lower() for t in tokens if t in ("LEFT", "RIGHT")]
    if family is None or len(sides) != 1:
        raise ProductError(
            "malformed_label",
            f"{path}: {_dotted(layout.instrument)} {shown(value)} "
            "is no left or right NavCam or HazCam",
        )
    return family, sides[0]


def _start_time(meta: dict[str, Any], layout: Layout, path: str) -> datetime:
    value = _field(meta, layout.time, path)
    try:
        return parse_utc(value if isinstance(value, str) else repr(value))
    except ValueError as err:
        raise ProductError("bad_time", f"{path}: {_dotted(layout.time)}: {err}") from None


def _dimension(meta: dict[str, Any], layout: Layout, path: str) -> tuple[int, int]:
    """The declared (width, height), "(1288,968)" as the feed writes it, bounded at once."""
    value = _field(meta, layout.dimension, path)
    match = _DIMENSION.fullmatch(value.strip()) if isinstance(value, str) else None
    if match is None:
        raise ProductError(
            "malformed_label",
            f"{path}: {_dotted(layout.dimension)} {shown(value)} is not '(width,height)'",
        )
    width, height = int(match.group(1)), int(match.group(2))
    check_declared_size(width, height, path)
    return width, height


def _subframe_rect(value: Any) -> tuple[int, int, int, int] | None:
    """(x, y, w, h) from "(1,1,2576,1936)" (nested) or [1.0, 1.0, 2576.0, 1936.0] (flattened);
    None where it is not four whole numbers from 0 to below 10**9."""
    if isinstance(value, str):
        match = _RECT.fullmatch(value.strip())
        numbers = [int(part) for part in match.groups()] if match else []
    elif isinstance(value, list) and all(_whole(part) for part in value):
        numbers = [int(part) for part in value]
    else:
        return None
    if len(numbers) != 4:
        return None
    x, y, w, h = numbers
    return x, y, w, h


def _whole(value: Any) -> bool:
    """A JSON number that is a whole number from 0 to below 10**9 (mars-raw-utils writes 1.0);
    the range is checked first, so NaN, infinities and huge integers fail it."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        return False
    return 0 <= value < _MAX_RECT and value == int(value)


def _scale_factor(value: Any) -> float | None:
    """The binning, "2" (nested) or 2 (flattened); None where it is no number from 1 to
    MAX_SCALE (a tile is never finer than the sensor)."""
    if isinstance(value, bool) or not isinstance(value, (int, float, str)):
        return None
    try:
        scale = float(value)
    except (ValueError, OverflowError):
        return None
    return scale if 1 <= scale <= MAX_SCALE else None


def _sample_type(value: Any) -> str | None:
    """The feed's kind of product ("Full", "Thumbnail"); None where it is no short name."""
    if not isinstance(value, str) or _SAMPLE_TYPE.fullmatch(value.strip()) is None:
        return None
    return value.strip()


def _model(meta: dict[str, Any], layout: Layout, size: tuple[int, int], path: str) -> CameraModel:
    components = _field(meta, layout.components, path)
    if not isinstance(components, str):
        raise ProductError("malformed_label", f"{path}: {_dotted(layout.components)} is no string")
    try:
        model = parse_component_list(components, units="m", image_size=size, source=path)
    except CameraModelError as err:
        raise ProductError(model_error_code(err), str(err)[:300]) from None
    kind = _optional(meta, layout.model_type)
    if kind is not None and kind != type(model).__name__:
        raise ProductError(
            "malformed_label",
            f"{path}: {_dotted(layout.model_type)} {shown(kind)}, "
            f"but the component list is a {type(model).__name__}",
        )
    return model


def _decode(data: bytes, path: str, colour: int, size: tuple[int, int]) -> np.ndarray:
    if colour == _GREY:
        return decode_png(data, path, (size[0], size[1], 8))
    if not data.endswith(_PNG_END):
        raise ProductError("bad_image", f"{path}: the PNG is truncated (no IEND chunk at its end)")
    image = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    if image is None or image.shape != (size[1], size[0], 3):
        raise ProductError(
            "bad_image", f"{path}: the PNG does not decode to a {size[0]}x{size[1]} image"
        )
    return cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
