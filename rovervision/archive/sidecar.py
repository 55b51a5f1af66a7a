"""A PNG with a JPL camera-model sidecar of the same stem (.cahv, .cahvor, .cahvore), no label.

With no label, what a label would say comes from the file name (the sidecar's stem,
which is the PNG's):

- camera: a name token (the stem split at ``_``, ``-``, ``.`` and spaces, any case) ``l``,
  ``left``, ``nrl`` or ``ncl`` means left; ``r``, ``right``, ``nrr`` or ``ncr`` right.
  Exactly one side must appear: ``site3_L_...``, ``navcam-left-...``, ``ch3_nav_nrl_...``.
- processing: ``ncl``/``ncr`` (Chandrayaan-3 calibrated) is calibrated; anything else raw.
- start time (UTC): one timestamp ``YYYYMMDDTHHMMSS[ffff]`` (Chandrayaan-3 style, any number
  of fraction digits up to 6), ``YYYYMMDD_HHMMSS[.ffffff]`` or ``YYYY-MM-DDTHH-MM-SS[.ffffff]``;
  none, several, or an impossible date is bad_time.

Lengths in the sidecar are in metres unless the caller says ``units="mm"`` (ISRO style).
The PNG must be single-channel grey, 8 or 16 bits: a NavCam image.
"""

from __future__ import annotations

import dataclasses
import posixpath
import re
from datetime import datetime, timezone
from typing import Literal

import numpy as np

from rovervision.archive.images import check_declared_size, decode_png, png_header, resolve
from rovervision.archive.pds3 import read_bounded
from rovervision.archive.records import MAX_IMAGE_PIXELS, DropFiles, ProductError, ProductRecord
from rovervision.camera import (
    CameraModel,
    CameraModelError,
    CameraModelFileError,
    image_size_mismatch,
    parse_model,
)

Units = Literal["m", "mm"]
SIDECAR_SUFFIXES = (".cahv", ".cahvor", ".cahvore")
MAX_SIDECAR_BYTES = 1024 * 1024  # JPL files with covariance are a few kB
MAX_PNG_BYTES = 4 * MAX_IMAGE_PIXELS  # more than any 16-bit grey PNG of the largest allowed size
_LEFT = {"l", "left", "nrl", "ncl"}
_RIGHT = {"r", "right", "nrr", "ncr"}
_CALIBRATED = {"ncl", "ncr"}
_NAME_TIME = re.compile(
    r"(?<!\d)(\d{4})(-?)(\d{2})\2(\d{2})[T_](\d{2})(-?)(\d{2})\6(\d{2})(?:\.?(\d{1,6}))?(?!\d)",
    re.IGNORECASE,
)


def accepts(label_path: str, head: bytes) -> bool:
    """A .cahv/.cahvor/.cahvore file whose first bytes are text."""
    suffix = posixpath.splitext(label_path)[1].lower()
    return suffix in SIDECAR_SUFFIXES and bool(head) and head.isascii() and b"\x00" not in head


def read_sidecar(
    label_path: str,
    files: DropFiles,
    *,
    units: Units = "m",
    mission: str = "unknown",
    instrument: str = "navcam",
) -> ProductRecord:
    """The record of a PNG with a camera-model sidecar, once every check has passed.

    The sidecar says neither mission nor instrument: the caller, who knows the drop, does.
    """
    return load_sidecar(label_path, files, units=units, mission=mission, instrument=instrument)[0]


def load_sidecar(
    label_path: str,
    files: DropFiles,
    *,
    units: Units = "m",
    mission: str = "unknown",
    instrument: str = "navcam",
) -> tuple[ProductRecord, np.ndarray]:
    """The record and the grey image (uint8 or uint16) of a PNG with a camera-model sidecar."""
    if units not in ("m", "mm"):
        raise ValueError(f"units must be 'm' or 'mm', got {units!r}")
    label_path = resolve("", label_path, label_path)
    directory, name = posixpath.split(label_path)
    stem, suffix = posixpath.splitext(name)
    if suffix.lower() not in SIDECAR_SUFFIXES:
        raise ProductError(
            "malformed_label", f"{label_path}: not a {'/'.join(SIDECAR_SUFFIXES)} file"
        )
    camera, processing = _camera(stem, label_path)
    start_time = _start_time(stem, label_path)
    model = _model(files, label_path, suffix.lower()[1:].upper(), units)
    image_path = _image(files, directory, stem, label_path)
    data = read_bounded(files, image_path, MAX_PNG_BYTES, "declared_too_large")
    width, height, depth, colour = png_header(data, image_path)
    check_declared_size(width, height, image_path)
    if depth not in (8, 16) or colour != 0:
        raise ProductError(
            "shape_mismatch",
            f"{image_path}: the PNG has {depth}-bit samples of colour type {colour}, "
            "not 8- or 16-bit grey",
        )
    reason = image_size_mismatch(model, (width, height))
    if reason is not None:
        raise ProductError("model_size_mismatch", f"{label_path}: {reason}")
    image = decode_png(data, image_path, (width, height, depth))
    if model.image_size is None:
        model = dataclasses.replace(model, image_size=(width, height))
    record = ProductRecord(
        product_id=stem,
        mission=mission,
        instrument=instrument,
        camera=camera,
        processing=processing,
        start_time=start_time,
        width=width,
        height=height,
        bit_depth=depth,
        image_path=image_path,
        label_path=label_path,
        model=model,
    )
    return record, image


def _camera(stem: str, path: str) -> tuple[str, str]:
    """(left or right, raw or calibrated) from the name's tokens."""
    tokens = set(re.split(r"[_\-.\s]+", stem.lower()))
    sides = [side for side, names in (("left", _LEFT), ("right", _RIGHT)) if tokens & names]
    if len(sides) != 1:
        raise ProductError(
            "malformed_label",
            f"{path}: the name says {'both cameras' if sides else 'no camera'}; "
            "it needs one of the tokens L/left/nrl/ncl or R/right/nrr/ncr",
        )
    return sides[0], "calibrated" if tokens & _CALIBRATED else "raw"


def _start_time(stem: str, path: str) -> datetime:
    matches = list(_NAME_TIME.finditer(stem))
    if len(matches) != 1:
        raise ProductError(
            "bad_time",
            f"{path}: the name holds {len(matches)} timestamps, not one "
            "(YYYYMMDDTHHMMSS[ffff], YYYYMMDD_HHMMSS or YYYY-MM-DDTHH-MM-SS)",
        )
    year, _, month, day, hour, _, minute, second, fraction = matches[0].groups()
    try:
        return datetime(
            int(year),
            int(month),
            int(day),
            int(hour),
            int(minute),
            int(second),
            int((fraction or "0").ljust(6, "0")),
            timezone.utc,
        )
    except ValueError as err:
        raise ProductError("bad_time", f"{path}: {matches[0].group()!r}: {err}") from None


def model_error_code(err: CameraModelError) -> str:
    """The quarantine code of a camera model text that camera.io refused.

    camera.io reports syntax as CameraModelFileError; a model that parsed but is degenerate
    or non-finite is reported the same way, with the model's own CameraModelError as context.
    """
    syntax = isinstance(err, CameraModelFileError) and not isinstance(
        err.__context__, CameraModelError
    )
    return "malformed_label" if syntax else "bad_camera_model"


def _model(files: DropFiles, path: str, kind: str, units: Units) -> CameraModel:
    data = read_bounded(files, path, MAX_SIDECAR_BYTES, "malformed_label")
    try:
        model = parse_model(data.decode("ascii"), units=units, source=path)
    except UnicodeDecodeError as err:
        raise ProductError(
            "malformed_label", f"{path}: not ASCII text (byte {err.start})"
        ) from None
    except CameraModelError as err:
        raise ProductError(model_error_code(err), str(err)[:300]) from None
    if type(model).__name__ != kind:
        raise ProductError(
            "malformed_label",
            f"{path}: a .{kind.lower()} file holding a {type(model).__name__} model",
        )
    return model


def _image(files: DropFiles, directory: str, stem: str, path: str) -> str:
    """The PNG of the sidecar's stem (.png or .PNG)."""
    for suffix in (".png", ".PNG"):
        image_path = resolve(directory, stem + suffix, path)
        if files.exists(image_path):
            return image_path
    raise ProductError("missing_file", f"{path}: its image {stem}.png is not in the drop")
