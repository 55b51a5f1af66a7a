"""One holder at a time of a named lease on a store, for work that reads the store's history
and then writes what depends on it (ingest: which products are new).

A local folder could use a file lock, but a store on S3 offers no atomic create-if-absent
through pyarrow; so the lease is Lamport's bakery algorithm over files, which needs only
that a file written is then listed (S3 has read-after-write consistency). A run announces
itself under ``entering/``, takes a ticket one past the highest it sees under ``tickets/``,
withdraws the announcement, then waits until nobody is entering and no ticket is lower than
its own. Ticket names order by (number, holder), so two runs that took the same number are
still ordered.

A holder that dies leaves its files. On the same host a file whose process is gone is stale
at once; from another host a file is stale once it has not been rewritten for `stale_s`,
which the holder does every `stale_s / 4` while it holds the lease.
"""

from __future__ import annotations

import os
import threading
import time
import uuid
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass

import pyarrow.fs as pafs

from roverpipeline.storage.holders import alive as _alive
from roverpipeline.storage.holders import host as _host
from roverpipeline.storage.store import ArtifactStore

LEASES = "leases"
DEFAULT_STALE_S = 300.0
_SEP = "~"


@dataclass(frozen=True)
class _Entry:
    """A file of the lease: its name, the holder it names, and when it was last written."""

    name: str
    host: str
    pid: int
    modified_s: float

    @property
    def ticket(self) -> tuple[int, str]:
        return _ticket(self.name)


def _ticket(name: str) -> tuple[int, str]:
    """A ticket file's place in the queue: its number, then its holder."""
    number, holder = name.split(_SEP, 1)
    return int(number), holder


class _Lease:
    """The files of one lease on a store, and this process's place in it."""

    def __init__(self, store: ArtifactStore, name: str, stale_s: float) -> None:
        self.fs = store.filesystem
        self.folder = f"{store.root}/{LEASES}/{name}"
        self.stale_s = stale_s
        self.holder = f"{_host()}{_SEP}{os.getpid()}{_SEP}{uuid.uuid4().hex[:12]}"

    def _write(self, path: str) -> None:
        self.fs.create_dir(path.rsplit("/", 1)[0], recursive=True)
        with self.fs.open_output_stream(path) as out:
            out.write(b"")

    def _delete(self, path: str) -> None:
        try:
            self.fs.delete_file(path)
        except FileNotFoundError:
            pass

    def _entries(self, part: str) -> list[_Entry]:
        """The live files under `part`; stale ones are removed as they are found."""
        selector = pafs.FileSelector(f"{self.folder}/{part}", allow_not_found=True)
        try:
            found = self.fs.get_file_info(selector)
        except FileNotFoundError:  # the folder came or went while it was listed: none yet
            found = []
        entries = []
        for info in found:
            if info.type != pafs.FileType.File:
                continue
            fields = info.base_name.split(_SEP)
            if len(fields) < 3 or not fields[-2].isdigit():
                continue  # not a file of this protocol
            entry = _Entry(info.base_name, fields[-3], int(fields[-2]), info.mtime.timestamp())
            if self._stale(entry):
                self._delete(info.path)
                continue
            entries.append(entry)
        return entries

    def _stale(self, entry: _Entry) -> bool:
        if entry.name.endswith(self.holder):
            return False
        if entry.host == _host():
            return not _alive(entry.pid)
        return time.time() - entry.modified_s > self.stale_s

    def take_ticket(self) -> str:
        entering = f"{self.folder}/entering/{self.holder}"
        self._write(entering)
        highest = max((entry.ticket[0] for entry in self._entries("tickets")), default=0)
        ticket = f"{self.folder}/tickets/{highest + 1:012d}{_SEP}{self.holder}"
        self._write(ticket)
        self._delete(entering)
        return ticket

    def my_turn(self, ticket: str) -> bool:
        if any(not e.name.endswith(self.holder) for e in self._entries("entering")):
            return False
        mine = _ticket(ticket.rsplit("/", 1)[1])
        return all(entry.ticket >= mine for entry in self._entries("tickets"))


@contextmanager
def hold(
    store: ArtifactStore,
    name: str,
    *,
    stale_s: float = DEFAULT_STALE_S,
    poll_s: float = 0.2,
) -> Iterator[None]:
    """Hold the lease `name` on `store` for the body of the `with` block, waiting for any
    earlier holder to finish first."""
    lease = _Lease(store, name, stale_s)
    ticket = lease.take_ticket()
    done = threading.Event()

    def keep_fresh() -> None:
        while not done.wait(stale_s / 4):
            lease._write(ticket)

    refresher = threading.Thread(target=keep_fresh, name=f"lease-{name}", daemon=True)
    refresher.start()
    try:
        while not lease.my_turn(ticket):
            time.sleep(poll_s)
        yield
    finally:
        done.set()
        refresher.join()
        lease._delete(ticket)
