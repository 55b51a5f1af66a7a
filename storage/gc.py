"""Sweeping a store of what crashed writers leave: files no committed artifact lists.

A local write goes through a hidden temporary, renamed when complete, and an artifact's data
files are listed only by the manifest written last; a writer that dies leaves temporaries and
data files no manifest lists, which no reader reads. Two kinds of file are swept, and only
once older than a grace period, since a writer at work has files its manifest does not list
yet: temporaries, anywhere in the store, and files in an artifact's data folder that no
committed manifest lists. The quarantine, the drops' accounts, the model registry and the
run reports (`reports/`) are listed by no manifest and are never swept.

The files are listed before the manifests are read, so a commit between the two keeps its
files; and a file written again after it was found (a re-run writes the same content-named
files) is kept. Emptied folders stay: removing one could race a writer creating it.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from datetime import datetime, timedelta, timezone

import pyarrow.fs as pafs

from storage import layout
from storage.store import ArtifactStore

TEMPORARY = "temporary"  # a write that never reached its rename
UNREFERENCED = "unreferenced"  # a data file no committed manifest lists
DEFAULT_GRACE = timedelta(hours=24)


@dataclass(frozen=True)
class Garbage:
    """A file to sweep: its store-relative path, bytes, when it was last written, and why."""

    path: str
    size: int
    modified: datetime
    kind: str


def _listing(store: ArtifactStore) -> dict[str, pafs.FileInfo]:
    """Every file in the store by its store-relative path."""
    selector = pafs.FileSelector(store.root, recursive=True, allow_not_found=True)
    prefix = f"{store.root}/"
    return {
        info.path[len(prefix) :]: info
        for info in store.filesystem.get_file_info(selector)
        if info.type == pafs.FileType.File
    }


def _referenced(store: ArtifactStore) -> set[str]:
    """The paths every committed manifest lists."""
    return {entry["path"] for row in store.catalog().to_pylist() for entry in row["files"]}


def _kind(path: str, referenced: set[str]) -> str | None:
    if layout.is_temporary(path.rsplit("/", 1)[-1]):
        return TEMPORARY
    if layout.is_data_file(path) and path not in referenced:
        return UNREFERENCED
    return None


def find_garbage(
    store: ArtifactStore, grace: timedelta = DEFAULT_GRACE, now: datetime | None = None
) -> list[Garbage]:
    """The temporaries and unlisted data files of `store` last written over `grace` before
    `now` (the current time by default); finding them deletes nothing."""
    if grace < timedelta(0):
        raise ValueError(f"the grace period must not be negative, got {grace}")
    cutoff = (now or datetime.now(timezone.utc)) - grace
    files = _listing(store)
    referenced = _referenced(store)
    found = []
    for path, info in sorted(files.items()):
        kind = _kind(path, referenced)
        if kind is not None and info.mtime < cutoff:
            found.append(Garbage(path, info.size, info.mtime, kind))
    return found


def remove_garbage(store: ArtifactStore, garbage: Sequence[Garbage]) -> list[Garbage]:
    """Delete the files of `garbage` that are as they were found; returns those deleted."""
    current = _listing(store)
    removed: list[Garbage] = []
    for item in garbage:
        info = current.get(item.path)
        if info is None or info.mtime != item.modified:
            continue  # gone, or written again since
        store.filesystem.delete_file(f"{store.root}/{item.path}")
        removed.append(item)
    return removed
