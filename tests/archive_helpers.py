"""Shared by the archive reader tests: a drop on a local folder, PNG writers, the test labels."""

from __future__ import annotations

import struct
import zlib
from collections.abc import Callable
from pathlib import Path

import cv2
import numpy as np
import pytest

from rovervision.archive.records import ProductError

ARCHIVE_DATA = Path(__file__).resolve().parent / "data" / "archive"
REALDATA_COPIES = Path(__file__).resolve().parent / "data" / "realdata"
SHARED_REALDATA = Path(__file__).resolve().parents[2] / "shared" / "realdata"


class FolderDrop:
    """DropFiles over a local folder; a path outside it fails the test (readers must not ask)."""

    def __init__(self, root: Path) -> None:
        self.root = root.resolve()
        self.reads: list[str] = []

    def _path(self, path: str) -> Path:
        full = (self.root / path).resolve()
        assert path and not path.startswith("/") and full.is_relative_to(self.root), path
        return full

    def exists(self, path: str) -> bool:
        return self._path(path).is_file()

    def size(self, path: str) -> int:
        return self._path(path).stat().st_size

    def read(self, path: str) -> bytes:
        self.reads.append(path)
        return self._path(path).read_bytes()


def refused(code: str, names: str, call: Callable[..., object], *args, **kwargs) -> ProductError:
    """The ProductError that call(*args) raises: of code `code`, its message naming `names`."""
    with pytest.raises(ProductError) as info:
        call(*args, **kwargs)
    assert info.value.code == code, info.value.message
    assert names in info.value.message, info.value.message
    return info.value


def png_bytes(image: np.ndarray) -> bytes:
    ok, encoded = cv2.imencode(".png", image)
    assert ok
    return encoded.tobytes()


def png_header_only(width: int, height: int, depth: int = 8, colour: int = 0) -> bytes:
    """A PNG signature, IHDR and IEND with no pixels: its header declares any size at no cost."""

    def chunk(kind: bytes, body: bytes) -> bytes:
        return (
            struct.pack(">I", len(body)) + kind + body + struct.pack(">I", zlib.crc32(kind + body))
        )

    ihdr = struct.pack(">IIBBBBB", width, height, depth, colour, 0, 0, 0)
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IEND", b"")


def noise(shape: tuple[int, ...], dtype: str = "u1", high: int = 256) -> np.ndarray:
    """A reproducible noise image."""
    return np.random.default_rng(7).integers(0, high, shape).astype(dtype)
