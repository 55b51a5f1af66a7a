"""An archive drop to read: whatever local folder or s3:// prefix the user points at.

A PRADAN bundle is read as its `nav/` folder, whether the caller named `nav/` or the folder
holding it (beside which a synthetic drop keeps its truth), and its paths start with
``nav/``. Any other folder (a flat folder of products, a PDS3 volume, sub-folders to any
depth) is read whole, its paths relative to it.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass, field
from typing import Any

import pyarrow.fs as pafs

from storage.uri import open_location

MAX_FILES = 1_000_000


@dataclass
class Drop:
    """Read access to one drop's files (the DropFiles protocol of rovervision.archive)."""

    filesystem: pafs.FileSystem
    root: str  # the folder holding nav/
    uri: str
    listing: dict[str, int] = field(default_factory=dict)  # relative path -> size
    modified: dict[str, int] = field(default_factory=dict)  # relative path -> mtime, ns

    def exists(self, path: str) -> bool:
        return path in self.listing

    def size(self, path: str) -> int:
        return self.listing[path]

    def read(self, path: str) -> bytes:
        if path not in self.listing:
            raise FileNotFoundError(f"{self.uri_of(path)} is not in the drop")
        with self.filesystem.open_input_stream(f"{self.root}/{path}") as stream:
            return stream.read()

    def uri_of(self, path: str) -> str:
        return f"{self.uri}/{path}"

    @property
    def digest(self) -> str:
        """sha256 of the listing (names, sizes, times): what makes two readings the same drop."""
        text = "\n".join(
            f"{path}\t{size}\t{self.modified.get(path, 0)}"
            for path, size in sorted(self.listing.items())
        )
        return hashlib.sha256(text.encode()).hexdigest()


def read_uri(uri: str) -> bytes:
    """The bytes of one file named by a path, file:// or s3:// URI (products' source_uri)."""
    filesystem, path, _ = open_location(uri)
    with filesystem.open_input_stream(path) as stream:
        return stream.read()


def open_drop(uri: str, **s3_options: Any) -> Drop:
    """List the drop at `uri` (see the module doc for what is listed)."""
    filesystem, root, location = open_location(uri, **s3_options)
    root = root.rstrip("/")
    if root.rsplit("/", 1)[-1] == "nav":
        root, location = root.rsplit("/", 1)[0], location.rstrip("/").rsplit("/", 1)[0]
    top = root
    if filesystem.get_file_info(f"{root}/nav").type == pafs.FileType.Directory:
        top = f"{root}/nav"
    selector = pafs.FileSelector(top, recursive=True, allow_not_found=True)
    listing, modified = {}, {}
    for info in filesystem.get_file_info(selector):
        if info.type == pafs.FileType.File:
            path = info.path[len(root) + 1 :]
            listing[path] = info.size
            modified[path] = info.mtime_ns or 0
            if len(listing) > MAX_FILES:
                raise ValueError(f"{location}: the drop holds more than {MAX_FILES:,} files")
    if not listing:
        raise FileNotFoundError(
            f"{location}: no files (a drop is a folder or s3:// prefix of products: a PRADAN "
            "bundle, a flat folder, a PDS3 volume)"
        )
    return Drop(filesystem, root, location, listing, modified)
