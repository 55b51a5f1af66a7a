"""The quarantine: Parquet rows naming every input a stage refused, and why.

Rows are appended as files under ``quarantine/`` named by their content (rows sorted
first), so adding the same rows again, as a re-run does, writes the same file and adds
no duplicate.
"""

from __future__ import annotations

from collections.abc import Iterable

import pyarrow as pa

from roverpipeline.schemas import QUARANTINE, FileEntry, QuarantineEntry, entries_to_table
from roverpipeline.storage import layout
from roverpipeline.storage.store import ArtifactStore


def append_quarantine(store: ArtifactStore, entries: Iterable[QuarantineEntry]) -> FileEntry | None:
    """Record `entries`; returns the file written, or None when there were none."""
    table = entries_to_table(entries)
    if table.num_rows == 0:
        return None
    return store.put_content_addressed(layout.QUARANTINE, table, QUARANTINE)


def read_quarantine(store: ArtifactStore) -> pa.Table:
    """Every quarantine row in the store."""
    paths = store.list_files(layout.QUARANTINE)
    tables = [store.read_file(path, QUARANTINE.name) for path in paths]
    return pa.concat_tables(tables) if tables else QUARANTINE.stamped_schema.empty_table()
