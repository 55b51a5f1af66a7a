"""Claims: what a writer at work owns in a store, so that a sweep (storage.gc) never removes a
file between its write and the manifest that lists it.

A writer claims its artifact's folder before it writes there: a small file under
``claims/writers/`` naming the folder and, at its commit, the files of other artifacts it
adopted. It is rewritten every `stale_s / 4` while the writer is open and removed once the
writer has committed or failed. A sweep marks itself under ``claims/sweeps/`` (the mark kept
fresh the same way) before it reads the claims, and removes the mark once it has deleted what
it found. A writer, having written its claim, waits for the marks it then sees to go.

Of a writer and a sweep at work together, one therefore sees the other, since each writes its
own file before it reads the other's and a store lists a file once it is written: either the
sweep reads the claim and keeps the folder, or the writer waits for the sweep to end before it
writes a file there. That needs no atomic create-if-absent, so it holds on S3 as on a folder.

A holder that dies leaves its file. One of this host whose process is gone is stale at once,
and any is stale once it has not been rewritten for `stale_s`: a stale file protects nothing,
and a sweep removes it. A claim that does not read keeps the whole store.
"""

from __future__ import annotations

import json
import os
import threading
import time
import uuid
from collections.abc import Iterable, Iterator
from contextlib import contextmanager, suppress
from dataclasses import dataclass, field
from datetime import datetime
from typing import TYPE_CHECKING

import pyarrow.fs as pafs

from roverpipeline.storage import layout
from roverpipeline.storage.holders import alive, host

if TYPE_CHECKING:
    from roverpipeline.storage.store import ArtifactStore

WRITERS = f"{layout.CLAIMS}/writers"
SWEEPS = f"{layout.CLAIMS}/sweeps"
DEFAULT_STALE_S = 300.0
_SEP = "_"


def _holder() -> str:
    """A name of this process's own: host, pid, and a part told apart from its others."""
    return f"{host()}{_SEP}{os.getpid()}{_SEP}{uuid.uuid4().hex[:12]}"


def _stale(name: str, modified_s: float, stale_s: float) -> bool:
    """Whether the claim or mark `name`, last written at `modified_s`, protects nothing."""
    fields = name.removesuffix(".json").split(_SEP)
    here = len(fields) == 3 and fields[0] == host() and fields[1].isdigit()
    if here and not alive(int(fields[1])):
        return True
    return time.time() - modified_s > stale_s


@dataclass(frozen=True)
class Held:
    """The live claims of a store as a sweep reads them, and its stale claims and marks."""

    folders: frozenset[str] = frozenset()  # each ends with "/"
    files: frozenset[str] = frozenset()
    stale: dict[str, datetime] = field(default_factory=dict)  # store path -> last written

    def owns(self, path: str) -> bool:
        """Whether a writer at work owns the store-relative `path`."""
        return path in self.files or any(path.startswith(folder) for folder in self.folders)


def _files(store: ArtifactStore, folder: str) -> list[pafs.FileInfo]:
    """The files of a claims folder, temporaries of writes under way left out."""
    selector = pafs.FileSelector(f"{store.root}/{folder}", allow_not_found=True)
    return [
        info
        for info in store.filesystem.get_file_info(selector)
        if info.type == pafs.FileType.File and not info.base_name.startswith(".")
    ]


def read_claims(store: ArtifactStore, stale_s: float = DEFAULT_STALE_S) -> Held:
    """What the writers at work on `store` own, and which claims and marks are stale."""
    folders: set[str] = set()
    files: set[str] = set()
    stale: dict[str, datetime] = {}
    for folder in (WRITERS, SWEEPS):
        for info in _files(store, folder):
            path = f"{folder}/{info.base_name}"
            if _stale(info.base_name, info.mtime.timestamp(), stale_s):
                stale[path] = info.mtime
            elif folder == WRITERS:
                try:
                    claim = json.loads(store.read_bytes(path))
                    folders.add(f"{claim['folder']}/")
                    files.update(claim["files"])
                except FileNotFoundError:
                    continue  # released since it was listed
                except (ValueError, KeyError, TypeError):
                    folders.add("")  # a claim that does not read keeps everything
    return Held(frozenset(folders), frozenset(files), stale)


def _live_marks(store: ArtifactStore, stale_s: float) -> set[str]:
    return {
        info.base_name
        for info in _files(store, SWEEPS)
        if not _stale(info.base_name, info.mtime.timestamp(), stale_s)
    }


def wait_for_sweeps(store: ArtifactStore, stale_s: float, poll_s: float) -> None:
    """Return once every sweep under way now has ended (or gone stale); a sweep that begins
    later reads the claim written before this was called, so it is not waited for."""
    marks = _live_marks(store, stale_s)
    while marks:
        time.sleep(poll_s)
        marks &= _live_marks(store, stale_s)


class _Kept:
    """A file of the store written now and rewritten every `stale_s / 4` until removed, so
    that it is never stale while its holder is at work."""

    def __init__(self, store: ArtifactStore, path: str, stale_s: float) -> None:
        self._store = store
        self.path = path
        self._stale_s = stale_s
        self._data = b""
        self._lock = threading.Lock()
        self._done = threading.Event()
        self._refresher: threading.Thread | None = None

    def write(self, data: bytes) -> None:
        with self._lock:
            self._data = data
            self._store.put_bytes(self.path, data)
        if self._refresher is None:
            self._refresher = threading.Thread(
                target=self._keep_fresh, name=f"keep-{self.path}", daemon=True
            )
            self._refresher.start()

    def _keep_fresh(self) -> None:
        while not self._done.wait(self._stale_s / 4):
            try:
                with self._lock:
                    self._store.put_bytes(self.path, self._data)
            except OSError:
                continue  # the next round tries again; a commit checks its files anyway

    def remove(self) -> None:
        """Stop rewriting the file and delete it, if it was ever written; one that cannot be
        deleted is left to go stale, which protects nothing, rather than fail its holder."""
        self._done.set()
        if self._refresher is None:
            return  # never written
        self._refresher.join()  # no rewrite may follow the removal
        with suppress(OSError):
            self._store.filesystem.delete_file(f"{self._store.root}/{self.path}")


class Claim:
    """A writer's claim on its artifact folder (see the module doc)."""

    def __init__(
        self,
        store: ArtifactStore,
        folder: str,
        *,
        stale_s: float = DEFAULT_STALE_S,
        poll_s: float = 0.2,
    ) -> None:
        self._store = store
        self.folder = folder
        self._stale_s = stale_s
        self._poll_s = poll_s
        self._file = _Kept(store, f"{WRITERS}/{_holder()}.json", stale_s)

    def take(self, files: Iterable[str] = ()) -> None:
        """Write the claim, naming `files` besides the folder, then wait out the sweeps under
        way, which may have read the claims before this one was there. Called again (at a
        commit) it renews the claim, so the files are owned from then on even if it had gone
        stale."""
        claim = {"folder": self.folder, "files": sorted(set(files))}
        self._file.write(json.dumps(claim).encode())
        wait_for_sweeps(self._store, self._stale_s, self._poll_s)

    def release(self) -> None:
        self._file.remove()


@contextmanager
def sweeping(store: ArtifactStore, stale_s: float = DEFAULT_STALE_S) -> Iterator[None]:
    """Mark a sweep under way for the body of the `with` block: a writer claiming a folder
    meanwhile waits for it to end before writing there."""
    mark = _Kept(store, f"{SWEEPS}/{_holder()}", stale_s)
    mark.write(b"")
    try:
        yield
    finally:
        mark.remove()
