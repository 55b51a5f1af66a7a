"""What a label tells about a product, and the refusals a product can get."""

from __future__ import annotations

from dataclasses import dataclass
from datetime import datetime
from typing import Protocol

from rovervision.camera import CameraModel

# Every reason a product is refused; the quarantine table groups by these codes.
QUARANTINE_CODES = {
    "missing_file": "a file the label names is not in the drop",
    "path_escape": "a file name walks out of the drop",
    "undecodable_name": "a product's file name is not UTF-8, so no table can name it to read",
    "link_outside_drop": "a link in the drop leads out of it (never followed)",
    "broken_link": "a link in the drop leads to no file",
    "conflicting_copies": "one product id twice in a drop, with other bytes (both refused)",
    "empty_file": "a file has no bytes",
    "declared_too_large": "the label declares an image larger than the bound",
    "shape_mismatch": "the image is not the size or type the label declares",
    "bad_image": "the image does not decode (truncated or not an image)",
    "malformed_label": "the label does not parse, lacks a required field, or is over its bound",
    "unsafe_label": "the label uses DTDs or entities (XXE, billion laughs)",
    "bad_time": "a time in the label or the file name does not parse",
    "missing_calibration": "no camera model for the product's camera",
    "bad_camera_model": "the camera model is non-finite or degenerate",
    "model_size_mismatch": "the camera model does not belong to the image's size",
    "unknown_label": "no reader knows this label",
    "unsupported_image": "a stage cannot read this image format yet",
    "orphan": "a stereo image without its partner",
    "ambiguous_pair": "more than one partner fits",
}

# Every reason a file of a drop is ignored (drop accounting: rovervision/archive/accounting.py).
IGNORED_REASONS = {
    "calibration": "a rig model file or its label: read as the rig, not a product",
    "bundle_file": "a bundle's or collection's own label, document or table",
    "not_a_product": "no reader knows it and no label names it (a README, a checksum list)",
    "duplicate_product": "a second copy, byte for byte, of a product this drop holds already",
    "folder_link": "a link to a folder inside the drop, whose files are listed under their path",
    "not_a_file": "a pipe, socket or device: never opened",
}

MAX_IMAGE_PIXELS = 64 * 1024 * 1024  # the bound on a declared image size, before any allocation


class NotAProduct(Exception):
    """A file a reader recognised as something other than a product: ignored, not refused.
    `reason` is one of IGNORED_REASONS."""

    def __init__(self, reason: str, message: str) -> None:
        if reason not in IGNORED_REASONS:
            raise ValueError(f"unknown reason to ignore a file {reason!r}")
        super().__init__(message)
        self.reason = reason


class ProductError(Exception):
    """A product refused: `code` is one of QUARANTINE_CODES, `message` names the file and why."""

    def __init__(self, code: str, message: str) -> None:
        if code not in QUARANTINE_CODES:
            raise ValueError(f"unknown quarantine code {code!r}")
        super().__init__(message)
        self.code = code
        self.message = message


class DropFiles(Protocol):
    """Read access to the files of one drop, by path relative to the drop's root."""

    def exists(self, path: str) -> bool: ...

    def size(self, path: str) -> int: ...

    def read(self, path: str) -> bytes: ...


@dataclass(frozen=True, kw_only=True)
class ProductRecord:
    """One image product as its label describes it, checked. The fields that default to None
    are the ones only some missions' labels carry."""

    product_id: str
    mission: str  # ch3, m2020, msl, mer
    instrument: str  # navcam
    camera: str  # left or right
    processing: str  # raw or calibrated
    start_time: datetime  # UTC
    width: int
    height: int
    bit_depth: int
    image_path: str  # relative to the drop
    label_path: str
    lid: str | None = None
    station: str | None = None
    mobility_id: int | None = None
    gain: float | None = None
    integration_ms: float | None = None
    roll_deg: float | None = None
    pitch_deg: float | None = None
    model: CameraModel | None = None  # the label's own camera model, where it carries one
    # The frame geometry a Mars 2020 feed record gives: the two quadrant tiles of one frame
    # share times and differ only here, so pairing matches a left and right on it.
    subframe_rect: tuple[int, int, int, int] | None = None  # (x, y, w, h) on the sensor
    scale_factor: float | None = None  # the binning: 2 for a 2x-binned tile
    sample_type: str | None = None  # the feed's kind of product: "Full", "Thumbnail"
