"""Quarantine rows in the store: appended as content-named Parquet, read back whole."""

from __future__ import annotations

import re
from datetime import datetime, timezone

import pyarrow as pa
import pytest

from roverpipeline.schemas import QUARANTINE, QuarantineEntry, SchemaSpec, SchemaVersionError
from roverpipeline.storage import ArtifactStore, append_quarantine, read_quarantine

TIME = datetime(2026, 3, 1, 2, 3, 4, 567891, tzinfo=timezone.utc)
BAD_LABEL = QuarantineEntry(
    "nav/data/raw/20230825/a.xml", "ingest", "bad_label", "no Observation_Area", TIME
)
TOO_BIG = QuarantineEntry(
    "nav/data/raw/20230825/b.png", "ingest", "image_size", "4096x4096 exceeds 1024x1024", TIME
)


def test_appended_rows_read_back_with_every_column(store: ArtifactStore) -> None:
    written = append_quarantine(store, [BAD_LABEL, TOO_BIG])
    assert written is not None and written.rows == 2
    assert re.fullmatch(r"quarantine/part-[0-9a-f]{16}\.parquet", written.path)
    table = read_quarantine(store)
    assert table.schema.equals(QUARANTINE.stamped_schema, check_metadata=True)
    assert sorted(table.to_pylist(), key=lambda row: row["item"]) == [
        vars(BAD_LABEL),
        vars(TOO_BIG),
    ]


def test_adding_the_same_rows_again_in_any_order_adds_nothing(store: ArtifactStore) -> None:
    first = append_quarantine(store, [BAD_LABEL, TOO_BIG])
    again = append_quarantine(store, [TOO_BIG, BAD_LABEL])
    assert again == first
    assert store.list_files("quarantine") == [first.path]
    assert read_quarantine(store).num_rows == 2


def test_new_rows_are_appended_beside_the_old(store: ArtifactStore) -> None:
    append_quarantine(store, [BAD_LABEL])
    append_quarantine(store, [TOO_BIG])
    later = QuarantineEntry("c.png", "match", "few_matches", "3 matches, need 4")
    append_quarantine(store, [later])
    assert len(store.list_files("quarantine")) == 3
    assert sorted(read_quarantine(store).column("item").to_pylist()) == [
        "c.png",
        BAD_LABEL.item,
        TOO_BIG.item,
    ]


def test_no_rows_write_nothing_and_an_empty_store_reads_empty(store: ArtifactStore) -> None:
    assert append_quarantine(store, []) is None
    assert store.list_files("quarantine") == []
    empty = read_quarantine(store)
    assert empty.num_rows == 0 and empty.schema.equals(QUARANTINE.stamped_schema)


def test_a_quarantine_file_of_another_version_is_refused(store: ArtifactStore) -> None:
    append_quarantine(store, [BAD_LABEL])
    newer = SchemaSpec("quarantine", 2, QUARANTINE.schema)
    store.put_file(
        "quarantine/part-from-the-future.parquet", pa.Table.from_pylist([vars(TOO_BIG)]), newer
    )
    with pytest.raises(
        SchemaVersionError,
        match=r"part-from-the-future\.parquet: schema "
        "'quarantine' is version 2 in the file, this code reads version 1",
    ):
        read_quarantine(store)
