"""Sweeping a store of what crashed writers leave: files no committed artifact lists.

A local write goes through a hidden temporary, renamed when complete, and an artifact's data
files are listed only by the manifest written last; a writer that dies leaves temporaries and
data files no manifest lists, which no reader reads. Three kinds of file are swept, and only
once older than a grace period: temporaries, anywhere in the store; files in an artifact's
data folder that no committed manifest lists; and the claims of writers (and marks of sweeps)
that are stale, their holder gone. The quarantine, the drops' accounts, the model registry
and the run reports (`reports/`) are listed by no manifest and are never swept.

A writer at work has files its manifest does not list yet, and owns them by a claim on its
artifact's folder (storage.claims): a sweep keeps whatever a live claim owns, whatever the
grace. A sweep marks itself before it deletes and reads the claims and manifests again
after marking, so every file is checked at its deletion against every writer: one that
claimed before the mark is read, one that claims after it waits for the sweep to end. The
files are listed before the claims, and the claims before the manifests, so a writer that
commits and lets go meanwhile is seen by one or the other. A file written again after it was
found (a re-run writes the same content-named files) is kept. Emptied folders stay: removing
one could race a writer creating it.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass
from datetime import datetime, timedelta, timezone

import pyarrow.fs as pafs

from roverpipeline.storage import claims, layout
from roverpipeline.storage.store import ArtifactStore

TEMPORARY = "temporary"  # a write that never reached its rename
UNREFERENCED = "unreferenced"  # a data file no committed manifest lists
STALE_CLAIM = "stale_claim"  # the claim of a writer, or mark of a sweep, that is gone
DEFAULT_GRACE = timedelta(hours=24)
BATCH_S = 30.0  # a sweep marks itself anew this often, so a writer waits for it no longer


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


def _kind(
    path: str, info: pafs.FileInfo, held: claims.Held, referenced: set[str], stale_s: float
) -> str | None:
    """Why the file at `path` is garbage now, or None: what the claims and manifests read
    last say of it."""
    if path in held.stale:
        return STALE_CLAIM
    if held.owns(path):
        return None
    if layout.is_temporary(path.rsplit("/", 1)[-1]):
        if path.startswith(f"{layout.CLAIMS}/"):  # a claim's write: only once it is stale
            fresh = time.time() - info.mtime.timestamp() <= stale_s
            return None if fresh else TEMPORARY
        return TEMPORARY
    if layout.is_data_file(path) and path not in referenced:
        return UNREFERENCED
    return None


def find_garbage(
    store: ArtifactStore,
    grace: timedelta = DEFAULT_GRACE,
    now: datetime | None = None,
    stale_s: float = claims.DEFAULT_STALE_S,
) -> list[Garbage]:
    """The temporaries, unlisted data files and stale claims of `store` last written over
    `grace` before `now` (the current time by default) that no live claim owns; finding them
    deletes nothing."""
    if grace < timedelta(0):
        raise ValueError(f"the grace period must not be negative, got {grace}")
    cutoff = (now or datetime.now(timezone.utc)) - grace
    files = _listing(store)
    held = claims.read_claims(store, stale_s)
    referenced = _referenced(store)
    found = []
    for path, info in sorted(files.items()):
        kind = _kind(path, info, held, referenced, stale_s)
        if kind is not None and info.mtime < cutoff:
            found.append(Garbage(path, info.size, info.mtime, kind))
    return found


def remove_garbage(
    store: ArtifactStore, garbage: Sequence[Garbage], stale_s: float = claims.DEFAULT_STALE_S
) -> list[Garbage]:
    """Delete the files of `garbage` that are garbage still, of the same kind and as they were
    found, checked after the sweep has marked itself (see the module doc); returns those
    deleted. A long sweep goes in rounds of `BATCH_S`, each marked and checked anew."""
    removed: list[Garbage] = []
    left = list(reversed(garbage))
    while left:
        with claims.sweeping(store, stale_s):
            current = _listing(store)
            held = claims.read_claims(store, stale_s)
            referenced = _referenced(store)
            ends = time.monotonic() + BATCH_S
            while left and time.monotonic() < ends:
                item = left.pop()
                info = current.get(item.path)
                if info is None or info.mtime != item.modified:
                    continue  # gone, or written again since
                if _kind(item.path, info, held, referenced, stale_s) != item.kind:
                    continue  # claimed or committed since
                try:
                    store.filesystem.delete_file(f"{store.root}/{item.path}")
                except FileNotFoundError:
                    continue
                removed.append(item)
    return removed
