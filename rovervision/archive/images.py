"""Checking image files against what their labels declare, before trusting a pixel of them."""

from __future__ import annotations

import posixpath
import struct

import cv2
import numpy as np

from rovervision.archive.records import MAX_IMAGE_PIXELS, ProductError

_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
_PNG_END = b"\x00\x00\x00\x00IEND\xaeB`\x82"


def resolve(directory: str, name: str, label_path: str) -> str:
    """The drop-relative path of file `name` that a label in `directory` refers to.

    Refuses absolute names and names that walk out of the drop (``../``).
    """
    if not name or name.startswith("/") or "\\" in name or "\x00" in name:
        raise ProductError(
            "path_escape", f"{label_path}: file name {name!r} is not a plain relative name"
        )
    joined = posixpath.normpath(posixpath.join(directory, name))
    if joined == ".." or joined.startswith(("../", "/")):
        raise ProductError("path_escape", f"{label_path}: file name {name!r} walks out of the drop")
    return joined


def check_declared_size(width: int, height: int, where: str) -> None:
    """Refuse absurd declared sizes before anything is allocated for them."""
    if width <= 0 or height <= 0:
        raise ProductError(
            "malformed_label", f"{where}: declared size {width}x{height} is not positive"
        )
    if width * height > MAX_IMAGE_PIXELS:
        raise ProductError(
            "declared_too_large",
            f"{where}: declared size {width}x{height} exceeds the {MAX_IMAGE_PIXELS:,}-pixel bound",
        )


def png_header(data: bytes, path: str) -> tuple[int, int, int, int]:
    """(width, height, bit depth, colour type) from a PNG's IHDR, without decoding it."""
    if len(data) == 0:
        raise ProductError("empty_file", f"{path}: the file is empty")
    if len(data) < 33 or data[:8] != _PNG_SIGNATURE or data[12:16] != b"IHDR":
        raise ProductError("bad_image", f"{path}: not a PNG file")
    width, height, depth, colour = struct.unpack(">IIBB", data[16:26])
    return width, height, depth, colour


def decode_png(data: bytes, path: str, declared: tuple[int, int, int]) -> np.ndarray:
    """The image of a PNG that must be `declared` = (width, height, bit depth) and grey."""
    width, height, depth, colour = png_header(data, path)
    if (width, height, depth) != declared:
        raise ProductError(
            "shape_mismatch",
            f"{path}: the PNG is {width}x{height} at {depth} bits, the label declares "
            f"{declared[0]}x{declared[1]} at {declared[2]} bits",
        )
    if colour != 0:
        raise ProductError(
            "shape_mismatch", f"{path}: the PNG is not single-channel grey (colour type {colour})"
        )
    check_declared_size(width, height, path)
    if not data.endswith(_PNG_END):
        raise ProductError("bad_image", f"{path}: the PNG is truncated (no IEND chunk at its end)")
    image = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    if image is None or image.shape != (height, width):
        raise ProductError(
            "bad_image", f"{path}: the PNG does not decode to a {width}x{height} image"
        )
    return image
