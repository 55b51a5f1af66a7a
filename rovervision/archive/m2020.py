"""Mars 2020 raw images: the NASA raw-image feed's ``<image>-metadata.json`` beside its PNG.

The feed's numbers are not reliable (notes/camera-models.md, pitfalls 3 and 4): the sol-670
NavCam record says 1288x968 at scale 1 while its CAHVORE model is in full-resolution
(5120-wide) pixels. So the model is taken exactly as written and checked against the
PNG's real size, read from its header; ``subframe_rect`` and ``scale_factor`` never
move or rescale it (nothing establishes how the ground system applied them) and only
appear in the refusal's message, to show what the feed claims.
"""

from __future__ import annotations

import json
import posixpath
import re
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
MAX_METADATA_BYTES = 1024 * 1024
MAX_PNG_BYTES = 4 * MAX_IMAGE_PIXELS  # more than any 8-bit RGB PNG of the largest allowed size
_PNG_END = b"\x00\x00\x00\x00IEND\xaeB`\x82"  # an empty IEND chunk, as every PNG ends
_DIMENSION = re.compile(r"\(\s*(\d{1,9})\s*,\s*(\d{1,9})\s*\)")
_GREY, _RGB = 0, 2  # PNG colour types


def accepts(label_path: str, head: bytes) -> bool:
    """A ``*-metadata.json`` file that opens a JSON object."""
    return label_path.endswith(METADATA_SUFFIX) and head.lstrip()[:1] == b"{"


def read_m2020(label_path: str, files: DropFiles) -> ProductRecord:
    """The record of a Mars 2020 raw image, once every check has passed and its PNG decodes."""
    return load_m2020(label_path, files)[0]


def load_m2020(label_path: str, files: DropFiles) -> tuple[ProductRecord, np.ndarray]:
    """The record and the image as 8-bit grey (an RGB PNG as its luminance, as OpenCV weighs it)."""
    label_path = resolve("", label_path, label_path)
    if not label_path.endswith(METADATA_SUFFIX):
        raise ProductError("malformed_label", f"{label_path}: not a *{METADATA_SUFFIX} file")
    meta = _metadata(files, label_path)
    instrument, camera = _instrument(meta, label_path)
    start_time = _start_time(meta, label_path)
    width, height = _dimension(meta, label_path)
    model = _model(meta, (width, height), label_path)
    # The PNG's name is the metadata's own, never a name the JSON gives (its "link" is a URL).
    image_path = resolve("", label_path[: -len(METADATA_SUFFIX)] + ".png", label_path)
    data = read_bounded(files, image_path, MAX_PNG_BYTES, "declared_too_large")
    png_width, png_height, depth, colour = png_header(data, image_path)
    check_declared_size(png_width, png_height, image_path)
    if (png_width, png_height) != (width, height):
        raise ProductError(
            "shape_mismatch",
            f"{image_path}: the PNG is {png_width}x{png_height}, "
            f"the metadata's dimension is {width}x{height}",
        )
    if depth != 8 or colour not in (_GREY, _RGB):
        raise ProductError(
            "shape_mismatch",
            f"{image_path}: the PNG has {depth}-bit samples of colour type {colour}; "
            "Mars 2020 raw images are 8-bit grey or RGB",
        )
    reason = image_size_mismatch(model, (png_width, png_height))
    if reason is not None:
        raise ProductError(
            "model_size_mismatch",
            f"{label_path}: {reason} (the feed claims subframe_rect "
            f"{shown(meta.get('subframe_rect'))} and scale_factor "
            f"{shown(meta.get('scale_factor'))})",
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
    )
    return record, image


def _metadata(files: DropFiles, path: str) -> dict[str, Any]:
    data = read_bounded(files, path, MAX_METADATA_BYTES, "malformed_label")
    try:
        meta = json.loads(data.decode("utf-8"))
    except (UnicodeDecodeError, ValueError, RecursionError) as err:
        raise ProductError("malformed_label", f"{path}: not JSON: {err}") from None
    if not isinstance(meta, dict):
        raise ProductError("malformed_label", f"{path}: the metadata is not a JSON object")
    return meta


def _field(meta: dict[str, Any], key: str, path: str) -> Any:
    if key not in meta:
        raise ProductError("malformed_label", f"{path}: {key} is missing")
    return meta[key]


def _instrument(meta: dict[str, Any], path: str) -> tuple[str, str]:
    """(navcam or hazcam, left or right) from e.g. NAVCAM_LEFT or FRONT_HAZCAM_RIGHT_A."""
    value = _field(meta, "instrument", path)
    tokens = value.upper().split("_") if isinstance(value, str) else []
    family = "navcam" if "NAVCAM" in tokens else "hazcam" if "HAZCAM" in tokens else None
    sides = [t.lower() for t in tokens if t in ("LEFT", "RIGHT")]
    if family is None or len(sides) != 1:
        raise ProductError(
            "malformed_label",
            f"{path}: instrument {shown(value)} is no left or right NavCam or HazCam",
        )
    return family, sides[0]


def _start_time(meta: dict[str, Any], path: str) -> datetime:
    value = _field(meta, "date_taken_utc", path)
    try:
        return parse_utc(value if isinstance(value, str) else repr(value))
    except ValueError as err:
        raise ProductError("bad_time", f"{path}: date_taken_utc: {err}") from None


def _dimension(meta: dict[str, Any], path: str) -> tuple[int, int]:
    """The declared (width, height), "(1288,968)" as the feed writes it, bounded at once."""
    value = _field(meta, "dimension", path)
    match = _DIMENSION.fullmatch(value.strip()) if isinstance(value, str) else None
    if match is None:
        raise ProductError(
            "malformed_label", f"{path}: dimension {shown(value)} is not '(width,height)'"
        )
    width, height = int(match.group(1)), int(match.group(2))
    check_declared_size(width, height, path)
    return width, height


def _model(meta: dict[str, Any], size: tuple[int, int], path: str) -> CameraModel:
    components = _field(meta, "camera_model_component_list", path)
    if not isinstance(components, str):
        raise ProductError("malformed_label", f"{path}: camera_model_component_list is no string")
    try:
        model = parse_component_list(components, units="m", image_size=size, source=path)
    except CameraModelError as err:
        raise ProductError(model_error_code(err), str(err)[:300]) from None
    kind = meta.get("camera_model_type")
    if kind is not None and kind != type(model).__name__:
        raise ProductError(
            "malformed_label",
            f"{path}: camera_model_type {shown(kind)}, "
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
