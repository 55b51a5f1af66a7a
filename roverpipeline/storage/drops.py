"""An archive drop to read: whatever local folder or s3:// prefix the user points at.

A PRADAN bundle is read as its `nav/` folder, whether the caller named `nav/` or the folder
holding it (beside which a synthetic drop keeps its truth), and its paths start with
``nav/``. Any other folder (a flat folder of products, a PDS3 volume, sub-folders to any
depth) is read whole, its paths relative to it.

A local drop is listed without following links out of it: a link whose target lies outside
the listed folder, or that leads nowhere, is left out of the listing with the reason, and so
are links to folders, which are never followed: a folder inside the drop is listed under its
own path already (and an ancestor would be a loop). A link to a file inside the drop is
listed, as a second name of that file, because a label may name its image by that name; a
product's file reached by both names makes the product come twice, and ingest keeps one.
Pipes, sockets and devices are left out too, never opened. S3 listings hold no links.

A local file name may be any bytes but "/" and NUL: a name that is not UTF-8 is held as
`os.fsdecode` gives it (its undecodable bytes as surrogate escapes), so it is listed, hashed
and read as the file system spells it, and `shown` writes it for tables and messages.
"""

from __future__ import annotations

import hashlib
import os
import stat
from dataclasses import dataclass, field
from typing import Any

import pyarrow.fs as pafs

from roverpipeline.storage.uri import open_location

MAX_FILES = 1_000_000


@dataclass
class Drop:
    """Read access to one drop's files (the DropFiles protocol of rovervision.archive)."""

    filesystem: pafs.FileSystem
    root: str  # the folder holding nav/
    uri: str
    listing: dict[str, int] = field(default_factory=dict)  # relative path -> size
    modified: dict[str, int] = field(default_factory=dict)  # relative path -> mtime, ns
    # relative path -> (reason code, message) of each entry not listed (a link, a pipe)
    left_out: dict[str, tuple[str, str]] = field(default_factory=dict)

    def exists(self, path: str) -> bool:
        return path in self.listing

    def size(self, path: str) -> int:
        return self.listing[path]

    def read(self, path: str) -> bytes:
        if path not in self.listing:
            raise FileNotFoundError(f"{self.uri_of(path)} is not in the drop")
        # as bytes: pyarrow encodes a str path as strict UTF-8
        with self.filesystem.open_input_stream(_name_bytes(f"{self.root}/{path}")) as stream:
            return stream.read()

    def uri_of(self, path: str) -> str:
        """Where a file of the drop is, as tables and messages show it (see `shown`)."""
        return shown(f"{self.uri}/{path}")

    @property
    def digest(self) -> str:
        """sha256 of the listing (names, sizes, times) and of what it left out, and why: what
        makes two readings the same drop."""
        lines = [
            f"{path}\t{size}\t{self.modified.get(path, 0)}"
            for path, size in sorted(self.listing.items())
        ]
        lines += [f"{path}\t{code}\t{why}" for path, (code, why) in sorted(self.left_out.items())]
        return hashlib.sha256(_name_bytes("\n".join(lines))).hexdigest()


def is_utf8(name: str) -> bool:
    """Whether a listed name is UTF-8 on its file system (a name that is not holds surrogate
    escapes), so that a table can name the file for a later stage to read."""
    try:
        name.encode()
    except UnicodeEncodeError:
        return False
    return True


def shown(name: str) -> str:
    """A name as tables and messages write it: a UTF-8 name as it is, each byte of one that is
    not UTF-8 as a \\xNN escape (b"notes-\\xff.txt" as notes-\\xff.txt), so a reader can
    tell the file's own bytes; the surrogates `os.fsdecode` holds them as cannot be written."""
    return _name_bytes(name).decode(errors="backslashreplace")


def _name_bytes(name: str) -> bytes:
    """A name's bytes on its file system (the inverse of `os.fsdecode` on POSIX)."""
    return name.encode(errors="surrogateescape")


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
    if isinstance(filesystem, pafs.LocalFileSystem):
        listing = _LocalListing(root, top, location)
    else:
        listing = _Listing(location)
        for info in filesystem.get_file_info(
            pafs.FileSelector(top, recursive=True, allow_not_found=True)
        ):
            if info.type == pafs.FileType.File:
                listing.add(info.path[len(root) + 1 :], info.size, info.mtime_ns or 0)
    if not listing.sizes:
        left_out = "".join(f"; {why}" for _, why in sorted(listing.left_out.values())[:1])
        raise FileNotFoundError(
            f"{location}: no files (a drop is a folder or s3:// prefix of products: a PRADAN "
            f"bundle, a flat folder, a PDS3 volume){left_out}"
        )
    return Drop(filesystem, root, location, listing.sizes, listing.times, listing.left_out)


class _Listing:
    """The files of a drop, by path relative to its root, as they are found."""

    def __init__(self, location: str) -> None:
        self.location = location
        self.sizes: dict[str, int] = {}
        self.times: dict[str, int] = {}
        self.left_out: dict[str, tuple[str, str]] = {}

    def add(self, path: str, size: int, mtime_ns: int) -> None:
        self.sizes[path], self.times[path] = size, mtime_ns
        self._check_count()

    def leave_out(self, path: str, code: str, message: str) -> None:
        self.left_out[path] = (code, message)
        self._check_count()

    def _check_count(self) -> None:
        if len(self.sizes) + len(self.left_out) > MAX_FILES:
            raise ValueError(f"{self.location}: the drop holds more than {MAX_FILES:,} files")


class _LocalListing(_Listing):
    """A local folder's files, walked without following a link to a folder or out of it."""

    def __init__(self, root: str, top: str, location: str) -> None:
        super().__init__(location)
        self._skip = len(root) + 1
        self._inside = os.path.realpath(top)
        if os.path.lexists(top):
            self._walk(top)

    def _walk(self, top: str) -> None:
        folders = [top]
        while folders:
            with os.scandir(folders.pop()) as entries:
                for entry in entries:
                    if entry.is_dir(follow_symlinks=False):
                        folders.append(entry.path)
                    else:
                        self._add_entry(entry)

    def _add_entry(self, entry: os.DirEntry) -> None:
        path = entry.path[self._skip :]
        refusal = _link_refusal(entry.path, path, self._inside) if entry.is_symlink() else None
        if refusal is not None:
            self.leave_out(path, *refusal)
            return
        status = entry.stat()  # of a link's target: a file inside the drop
        if stat.S_ISREG(status.st_mode):
            self.add(path, status.st_size, status.st_mtime_ns)
        else:
            self.leave_out(path, "not_a_file", f"{path}: a pipe, socket or device, never read")


def _link_refusal(full: str, path: str, inside: str) -> tuple[str, str] | None:
    """Why the link `full` (drop path `path`) is not followed, or None for a link to a file
    inside the folder `inside`."""
    target = os.readlink(full)
    resolved = os.path.realpath(full)
    if os.path.commonpath([resolved, inside]) != inside:
        return "link_outside_drop", f"{path}: a link to {target}, outside the drop, not followed"
    if not os.path.exists(full):
        return "broken_link", f"{path}: a link to {target}, which leads to no file"
    if os.path.isdir(full):
        return "folder_link", f"{path}: a link to the folder {target}, not followed"
    return None
