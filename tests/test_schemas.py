"""The data contract: artifact keys, schema specs and their checks, and the records."""

from __future__ import annotations

import hashlib
import json
import os
import re
import subprocess
import sys
from dataclasses import FrozenInstanceError
from datetime import date, datetime, timedelta, timezone

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from roverpipeline.schemas import (
    MANIFEST,
    MODEL_REGISTRY,
    PRODUCTS,
    QUARANTINE,
    ArtifactRef,
    FileEntry,
    Manifest,
    QuarantineEntry,
    SchemaError,
    SchemaSpec,
    SchemaVersionError,
    artifact_key,
    canonical_json,
    entries_to_table,
    get_spec,
    register,
)
from roverpipeline.schemas.spec import check_file_schema

PARAMS = {"clip": 2.0, "tiles": [8, 8], "model": {"name": "yolo11n", "size": 480}}
INPUTS = ["a" * 32, "b" * 32]


def test_key_is_sha256_of_the_canonical_json_truncated_to_32_hex() -> None:
    text = (
        '{"inputs":["aaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaa","bbbbbbbbbbbbbbbbbbbbbbbbbbbbbbbb"],'
        '"params":{"clip":2.0,"model":{"name":"yolo11n","size":480},"tiles":[8,8]},'
        '"stage":"enhance","stage_version":1}'
    )
    expected = hashlib.sha256(text.encode()).hexdigest()[:32]
    assert artifact_key("enhance", 1, PARAMS, INPUTS) == expected


def test_key_is_the_same_in_another_process_with_another_hash_seed() -> None:
    code = (
        "import sys, json; from roverpipeline.schemas import artifact_key; "
        "print(artifact_key('enhance', 1, json.loads(sys.argv[1]), json.loads(sys.argv[2])))"
    )
    result = subprocess.run(
        [sys.executable, "-c", code, json.dumps(PARAMS), json.dumps(INPUTS)],
        capture_output=True,
        text=True,
        check=True,
        env={**os.environ, "PYTHONHASHSEED": "12345"},
    )
    assert result.stdout.strip() == artifact_key("enhance", 1, PARAMS, INPUTS)


def test_key_ignores_the_order_of_parameter_names() -> None:
    reordered = {"model": {"size": 480, "name": "yolo11n"}, "tiles": [8, 8], "clip": 2.0}
    assert artifact_key("enhance", 1, reordered, INPUTS) == artifact_key(
        "enhance", 1, PARAMS, INPUTS
    )


@pytest.mark.parametrize(
    ("stage", "version", "params", "inputs"),
    [
        ("detect", 1, PARAMS, INPUTS),
        ("enhance", 2, PARAMS, INPUTS),
        ("enhance", 1, {**PARAMS, "clip": 2.5}, INPUTS),
        ("enhance", 1, {**PARAMS, "model": {"name": "yolo11n", "size": 640}}, INPUTS),
        ("enhance", 1, {**PARAMS, "extra": None}, INPUTS),
        ("enhance", 1, {**PARAMS, "tiles": [8, 8.0]}, INPUTS),
        ("enhance", 1, {**PARAMS, "tiles": [True, 8]}, INPUTS),
        ("enhance", 1, PARAMS, INPUTS[::-1]),
        ("enhance", 1, PARAMS, INPUTS[:1]),
        ("enhance", 1, PARAMS, [*INPUTS, "c" * 32]),
    ],
)
def test_any_change_in_any_part_changes_the_key(
    stage: str, version: int, params: dict, inputs: list[str]
) -> None:
    base = artifact_key("enhance", 1, PARAMS, INPUTS)
    assert artifact_key(stage, version, params, inputs) != base


@pytest.mark.parametrize(
    ("params", "where"),
    [
        ({"ids": {1, 2}}, "params['ids'] is a builtins.set"),
        ({"conf": {"n": np.int64(3)}}, "params['conf']['n'] is a numpy.int64"),
        ({"when": date(2023, 8, 25)}, "params['when'] is a datetime.date"),
        ({"blob": b"x"}, "params['blob'] is a builtins.bytes"),
        ({"scale": float("nan")}, "params['scale'] is nan"),
        ({"list": [1, float("inf")]}, "params['list'][1] is inf"),
        ({"map": {1: "a"}}, "params['map'] has key 1 of type int"),
    ],
)
def test_params_that_are_not_plain_json_are_refused_with_their_place(
    params: dict, where: str
) -> None:
    with pytest.raises(TypeError, match=re.escape(where)):
        artifact_key("enhance", 1, params, INPUTS)


@pytest.mark.parametrize(
    ("stage", "version", "params", "inputs"),
    [
        ("", 1, {}, []),
        ("enhance", "1", {}, []),
        ("enhance", True, {}, []),
        ("enhance", 1, [("a", 1)], []),
        ("enhance", 1, {}, "abc"),
        ("enhance", 1, {}, [1]),
    ],
)
def test_malformed_key_arguments_are_type_errors(
    stage: object, version: object, params: object, inputs: object
) -> None:
    with pytest.raises(TypeError):
        artifact_key(stage, version, params, inputs)  # type: ignore[arg-type]


def test_canonical_json_is_compact_sorted_ascii() -> None:
    assert canonical_json({"b": [1, 2.5], "a": "é"}) == '{"a":"\\u00e9","b":[1,2.5]}'


SPEC = SchemaSpec(
    "test_spec_points",
    1,
    pa.schema(
        [
            pa.field("name", pa.string(), nullable=False),
            pa.field("x", pa.float64()),
            pa.field("n", pa.int64()),
        ]
    ),
)


def test_spec_metadata_names_schema_and_version() -> None:
    assert SPEC.metadata == {
        b"rover_vision.schema_name": b"test_spec_points",
        b"rover_vision.schema_version": b"1",
    }
    assert SPEC.stamped_schema.metadata == SPEC.metadata


def test_conform_orders_columns_and_casts_safely() -> None:
    table = pa.table({"n": pa.array([1], pa.int32()), "x": [0.5], "name": ["p"]})
    conformed = SPEC.conform(table)
    assert conformed.schema.equals(SPEC.stamped_schema, check_metadata=True)
    assert conformed.to_pylist() == [{"name": "p", "x": 0.5, "n": 1}]


@pytest.mark.parametrize(
    ("table", "message"),
    [
        (pa.table({"name": ["p"], "x": [0.5]}), r"missing columns \['n'\]"),
        (pa.table({"name": ["p"], "x": [0.5], "n": [1], "y": [1]}), r"extra columns \['y'\]"),
        (
            pa.table(
                {"name": [None], "x": [0.5], "n": [1]},
                schema=pa.schema([("name", pa.string()), ("x", pa.float64()), ("n", pa.int64())]),
            ),
            "non-nullable",
        ),
        (pa.table({"name": ["p"], "x": [0.5], "n": [1.5]}), "test_spec_points"),
    ],
)
def test_conform_refuses_what_readers_would_misread(table: pa.Table, message: str) -> None:
    with pytest.raises(SchemaError, match=message):
        SPEC.conform(table)


def test_spec_refuses_bad_name_version_or_metadata() -> None:
    with pytest.raises(ValueError, match="name"):
        SchemaSpec("bad name", 1, pa.schema([("a", pa.int64())]))
    with pytest.raises(ValueError, match="version"):
        SchemaSpec("ok", 0, pa.schema([("a", pa.int64())]))
    with pytest.raises(ValueError, match="bare schema"):
        SchemaSpec("ok", 1, pa.schema([("a", pa.int64())], metadata={"k": "v"}))


def test_register_is_idempotent_and_refuses_a_different_definition() -> None:
    assert register(SPEC) is SPEC
    assert register(SchemaSpec(SPEC.name, 1, SPEC.schema)) == SPEC
    with pytest.raises(ValueError, match="already registered"):
        register(SchemaSpec(SPEC.name, 2, SPEC.schema))
    assert get_spec(SPEC.name) == SPEC
    with pytest.raises(SchemaVersionError, match="unknown schema 'no_such_schema'"):
        get_spec("no_such_schema")


def test_the_schemas_of_this_issue_are_registered_at_version_1() -> None:
    for spec in (QUARANTINE, MODEL_REGISTRY, MANIFEST):
        assert get_spec(spec.name) == spec
        assert spec.version == 1
    assert QUARANTINE.schema.names == ["item", "stage", "code", "message", "time"]
    assert QUARANTINE.schema.field("time").type == pa.timestamp("us", tz="UTC")


def _file_schema(spec: SchemaSpec) -> pa.Schema:
    """The schema a reader sees after a Parquet round trip of an empty table of `spec`."""
    sink = pa.BufferOutputStream()
    pq.write_table(spec.stamped_schema.empty_table(), sink)
    return pq.read_schema(pa.BufferReader(sink.getvalue()))


def test_check_accepts_a_file_of_the_known_version() -> None:
    assert check_file_schema(_file_schema(SPEC), "f.parquet") == (SPEC, 1)


def test_check_refuses_another_version_naming_file_schema_and_both_versions() -> None:
    newer = _file_schema(SchemaSpec(SPEC.name, 2, SPEC.schema))
    with pytest.raises(SchemaVersionError) as caught:
        check_file_schema(newer, "store/points/part-1.parquet")
    message = str(caught.value)
    assert "store/points/part-1.parquet" in message
    assert "'test_spec_points'" in message
    assert "version 2 in the file" in message
    assert "this code reads version 1" in message


def test_check_refuses_an_unknown_schema_name() -> None:
    unknown = _file_schema(SchemaSpec("test_never_registered", 3, SPEC.schema))
    with pytest.raises(
        SchemaVersionError,
        match=r"f\.parquet: unknown schema "
        r"'test_never_registered' \(file version 3\); this code reads no version",
    ):
        check_file_schema(unknown, "f.parquet")


def test_check_refuses_a_file_without_a_stamp_or_of_the_wrong_schema_or_columns() -> None:
    with pytest.raises(SchemaVersionError, match="f.parquet: no rover_vision.schema_name"):
        check_file_schema(SPEC.schema, "f.parquet")
    with pytest.raises(SchemaVersionError, match="expected schema 'quarantine'"):
        check_file_schema(_file_schema(SPEC), "f.parquet", expected="quarantine")
    other_columns = pa.schema([("name", pa.string())], metadata=SPEC.metadata)
    with pytest.raises(SchemaError, match="columns do not match"):
        check_file_schema(other_columns, "f.parquet")


# Version 3 of a spec only added columns: "label" in 2, "weight" in 3.
GROWN = SchemaSpec(
    "test_spec_grown",
    3,
    pa.schema(
        [
            pa.field("name", pa.string(), nullable=False),
            pa.field("label", pa.string()),
            pa.field("x", pa.float64()),
            pa.field("weight", pa.float32()),
        ]
    ),
    added=((2, ("label",)), (3, ("weight",))),
)


def _parquet(table: pa.Table, spec: SchemaSpec) -> pa.BufferReader:
    sink = pa.BufferOutputStream()
    pq.write_table(spec.conform(table), sink)
    return pa.BufferReader(sink.getvalue())


def test_a_spec_that_only_added_columns_reads_its_older_files() -> None:
    from roverpipeline.storage.parquet_io import decode

    register(GROWN)
    assert GROWN.readable_versions() == (3, 2, 1)
    first = SchemaSpec(GROWN.name, 1, GROWN.schema_at(1))
    assert first.schema.names == ["name", "x"]
    old = pa.table({"name": ["a", "b"], "x": [1.0, 2.0]})
    table = decode(_parquet(old, first), "old.parquet")
    assert table.schema.names == GROWN.schema.names
    assert table.column("name").to_pylist() == ["a", "b"]
    assert table.column("weight").type == pa.float32()
    assert table.column("label").null_count == table.column("weight").null_count == 2
    projected = decode(_parquet(old, first), "old.parquet", columns=["weight", "x"])
    assert projected.schema.names == ["weight", "x"] and projected.column("x").to_pylist() == [1, 2]
    second = SchemaSpec(GROWN.name, 2, GROWN.schema_at(2))
    with_label = pa.table({"name": ["a"], "label": ["rock"], "x": [1.0]})
    assert decode(_parquet(with_label, second), "f").column("label").to_pylist() == ["rock"]


def test_an_older_file_must_hold_the_columns_of_its_own_version() -> None:
    wrong = SchemaSpec(GROWN.name, 1, GROWN.schema_at(2))  # v1 stamp, v2 columns
    register(GROWN)
    with pytest.raises(SchemaError, match="columns do not match schema 'test_spec_grown' v1"):
        check_file_schema(_file_schema(wrong), "f.parquet")


def test_a_version_that_changed_columns_ends_what_is_read() -> None:
    changed = SchemaSpec("test_spec_changed", 3, GROWN.schema, added=((3, ("weight",)),))
    register(changed)
    assert changed.readable_versions() == (3, 2)
    first = _file_schema(SchemaSpec(changed.name, 1, GROWN.schema_at(1)))
    with pytest.raises(SchemaVersionError, match="this code reads version 2 to 3"):
        check_file_schema(first, "f.parquet")


@pytest.mark.parametrize(
    ("added", "why"),
    [
        (((2, ("name",)),), "not a nullable column"),
        (((2, ("z",)),), "not a nullable column"),
        (((4, ("label",)),), "no version 4"),
    ],
)
def test_added_columns_are_checked(added, why) -> None:
    with pytest.raises(ValueError, match=why):
        SchemaSpec("test_spec_bad", 3, GROWN.schema, added=added)


def test_products_files_of_every_version_stay_readable() -> None:
    """Ingest reads every products file a store holds: each version since 1 only added columns
    (2 the label's camera model, 3 the frame geometry)."""
    assert PRODUCTS.readable_versions() == (3, 2, 1)
    added = set(PRODUCTS.schema.names) - set(PRODUCTS.schema_at(2).names)
    assert added == {"subframe_rect", "scale_factor", "sample_type"}
    assert PRODUCTS.schema.field("subframe_rect").type == pa.list_(pa.int32(), 4)
    v2 = SchemaSpec("products", 2, PRODUCTS.schema_at(2))
    assert check_file_schema(_file_schema(v2), "f.parquet") == (PRODUCTS, 2)


REF = ArtifactRef("detect", "0" * 32, "detections", 1, 12)


def test_ref_round_trips_through_json() -> None:
    assert ArtifactRef.from_dict(json.loads(json.dumps(REF.to_dict()))) == REF


def test_ref_is_frozen_and_checks_its_fields() -> None:
    with pytest.raises(FrozenInstanceError):
        REF.rows = 3  # type: ignore[misc]
    with pytest.raises(TypeError, match="rows must be int"):
        ArtifactRef("detect", "0" * 32, "detections", 1, "12")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="fields are"):
        ArtifactRef.from_dict({**REF.to_dict(), "extra": 1})
    with pytest.raises(ValueError, match="fields are"):
        ArtifactRef.from_dict({"stage": "detect"})


def test_manifest_round_trips_through_parquet() -> None:
    manifest = Manifest(
        stage="detect",
        key="0" * 32,
        schema_name="detections",
        schema_version=1,
        stage_version=3,
        code_version="0.1.0",
        params='{"a":1}',
        inputs=("1" * 32,),
        partition_by=("mission",),
        created=datetime(2026, 1, 2, 3, 4, 5, 6, timezone.utc),
        files=(FileEntry("artifacts/detect/k/data/part-1.parquet", 5, 100, "f" * 64),),
    )
    sink = pa.BufferOutputStream()
    pq.write_table(manifest.to_table(), sink)
    table = pq.read_table(pa.BufferReader(sink.getvalue()))
    assert check_file_schema(table.schema, "m") == (MANIFEST, 1)
    assert Manifest.from_table(table, "m") == manifest
    assert manifest.rows == 5
    assert manifest.ref() == ArtifactRef("detect", "0" * 32, "detections", 1, 5)
    with pytest.raises(SchemaError, match="m: a manifest has one row"):
        Manifest.from_table(pa.concat_tables([table, table]), "m")


def test_quarantine_table_is_the_same_whatever_the_order_of_entries() -> None:
    time = datetime(2026, 1, 1, tzinfo=timezone.utc)
    entries = [
        QuarantineEntry("b.png", "ingest", "bad_label", "no CAHV", time),
        QuarantineEntry("a.png", "ingest", "size", "not 1024x1024", time),
    ]
    assert entries_to_table(entries).equals(entries_to_table(entries[::-1]))
    assert entries_to_table(entries).column("item").to_pylist() == ["a.png", "b.png"]


def test_quarantine_entry_time_defaults_to_now_in_utc() -> None:
    entry = QuarantineEntry("a.png", "ingest", "bad_label", "no CAHV")
    assert entry.time.tzinfo is timezone.utc
    assert datetime.now(timezone.utc) - entry.time < timedelta(minutes=1)
