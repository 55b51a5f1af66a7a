"""The artifact store, on a local folder and on S3: commit protocol, reads, checks, URIs."""

from __future__ import annotations

import hashlib
import json
import multiprocessing
import re
from datetime import date, datetime, timezone
from pathlib import Path
from typing import TYPE_CHECKING, Any

import pyarrow as pa
import pyarrow.fs as pafs
import pyarrow.parquet as pq
import pytest

import rovervision
from roverpipeline.schemas import (
    MANIFEST,
    ArtifactRef,
    SchemaError,
    SchemaSpec,
    SchemaVersionError,
    register,
)
from roverpipeline.storage import (
    IMAGE_PARTITIONS,
    ArtifactNotFoundError,
    ArtifactStore,
    IntegrityError,
    open_store,
)

if TYPE_CHECKING:
    from conftest import S3Server

POINTS = register(
    SchemaSpec(
        "test_store_points",
        1,
        pa.schema(
            [
                pa.field("mission", pa.string(), nullable=False),
                pa.field("instrument", pa.string(), nullable=False),
                pa.field("acquisition_date", pa.date32(), nullable=False),
                pa.field("item", pa.string(), nullable=False),
                pa.field("distance", pa.float64()),
            ]
        ),
    )
)
PARAMS = {"threshold": 0.25, "classes": ["crater", "rock"]}


def chunk(start: int, rows: int = 6) -> pa.Table:
    """Rows over two acquisition dates and two instruments, so they span partitions."""
    return pa.table(
        {
            "mission": ["ch3"] * rows,
            "instrument": ["navcam" if i % 3 else "hazcam" for i in range(start, start + rows)],
            "acquisition_date": [date(2023, 8, 25 + i % 2) for i in range(start, start + rows)],
            "item": [f"pair-{i:03d}" for i in range(start, start + rows)],
            "distance": [0.5 * i for i in range(start, start + rows)],
        }
    )


def rows_of(table: pa.Table) -> list[dict[str, Any]]:
    return sorted(table.to_pylist(), key=lambda row: row["item"])


def commit(
    store: ArtifactStore,
    *tables: pa.Table,
    stage: str = "detect",
    params: dict[str, Any] = PARAMS,
    partition_by: tuple[str, ...] = IMAGE_PARTITIONS,
    inputs: tuple[str, ...] = ("1" * 32,),
) -> ArtifactRef:
    with store.writer(
        stage, POINTS, stage_version=1, params=params, inputs=inputs, partition_by=partition_by
    ) as out:
        for table in tables:
            out.write(table)
    return out.ref


def raw_bytes(store: ArtifactStore, path: str) -> bytes:
    with store.filesystem.open_input_stream(f"{store.root}/{path}") as stream:
        return stream.readall()


def overwrite(store: ArtifactStore, path: str, data: bytes) -> None:
    """Put bytes at `path` behind the store's back, as a careless copy or a bad disk would."""
    full = f"{store.root}/{path}"
    store.filesystem.create_dir(full.rsplit("/", 1)[0], recursive=True)
    with store.filesystem.open_output_stream(full) as out:
        out.write(data)


def all_files(store: ArtifactStore) -> list[str]:
    selector = pafs.FileSelector(store.root, recursive=True, allow_not_found=True)
    return sorted(
        info.path
        for info in store.filesystem.get_file_info(selector)
        if info.type == pafs.FileType.File
    )


def test_committed_artifact_reads_back_every_row_of_every_chunk(store: ArtifactStore) -> None:
    ref = commit(store, chunk(0), chunk(6))
    assert ref.rows == 12
    assert (ref.stage, ref.schema_name, ref.schema_version) == ("detect", POINTS.name, 1)
    assert rows_of(store.read_table(ref)) == rows_of(pa.concat_tables([chunk(0), chunk(6)]))
    assert store.read_table(ref).schema.equals(POINTS.stamped_schema, check_metadata=True)
    assert store.read_table(ref, columns=["item"]).column_names == ["item"]


def test_files_are_hive_partitioned_content_named_and_keep_their_partition_columns(
    store: ArtifactStore,
) -> None:
    ref = commit(store, chunk(0))
    paths = [entry.path for entry in store.manifest(ref).files]
    pattern = (
        rf"artifacts/detect/{ref.key}/data/mission=ch3/instrument=(navcam|hazcam)/"
        r"acquisition_date=2023-08-2[56]/part-[0-9a-f]{16}\.parquet"
    )
    assert len(paths) == 4 and all(re.fullmatch(pattern, path) for path in paths)
    for path in paths:
        data = raw_bytes(store, path)
        assert path.endswith(f"part-{hashlib.sha256(data).hexdigest()[:16]}.parquet")
        table = pq.read_table(pa.BufferReader(data))
        assert table.schema.metadata[b"rover_vision.schema_name"] == POINTS.name.encode()
        assert table.schema.metadata[b"rover_vision.schema_version"] == b"1"
        folder = dict(part.split("=") for part in path.split("/")[4:7])
        assert set(table.column("instrument").to_pylist()) == {folder["instrument"]}
        assert {str(d) for d in table.column("acquisition_date").to_pylist()} == {
            folder["acquisition_date"]
        }


def test_manifest_is_one_parquet_row_recording_how_the_artifact_was_made(
    store: ArtifactStore,
) -> None:
    before = datetime.now(timezone.utc)
    ref = commit(store, chunk(0))
    manifest = store.manifest(ref)
    assert (manifest.stage, manifest.key) == (ref.stage, ref.key)
    assert (manifest.schema_name, manifest.schema_version) == (POINTS.name, 1)
    assert manifest.code_version == rovervision.__version__
    assert manifest.stage_version == 1
    assert json.loads(manifest.params) == PARAMS
    assert manifest.params == '{"classes":["crater","rock"],"threshold":0.25}'
    assert manifest.inputs == ("1" * 32,)
    assert manifest.partition_by == IMAGE_PARTITIONS
    assert before <= manifest.created <= datetime.now(timezone.utc)
    for entry in manifest.files:
        data = raw_bytes(store, entry.path)
        assert (entry.bytes, entry.sha256) == (len(data), hashlib.sha256(data).hexdigest())
    raw = pq.read_table(
        pa.BufferReader(raw_bytes(store, f"artifacts/detect/{ref.key}/_manifest.parquet"))
    )
    assert raw.num_rows == 1
    assert raw.schema.metadata[b"rover_vision.schema_name"] == b"manifest"
    assert raw.column("files").to_pylist()[0][0].keys() == {"path", "rows", "bytes", "sha256"}


def test_nothing_is_visible_before_the_commit(store: ArtifactStore) -> None:
    with store.writer("detect", POINTS, stage_version=1, params=PARAMS) as out:
        out.write(chunk(0))
        assert not out.committed
        assert not store.exists("detect", out.key)
        assert store.catalog().num_rows == 0
        with pytest.raises(ArtifactNotFoundError, match=f"detect/{out.key}"):
            store.ref("detect", out.key)
        with pytest.raises(RuntimeError, match="not committed yet"):
            out.ref  # noqa: B018
    assert store.exists("detect", out.key) and store.exists(out.ref)


def test_an_exception_commits_nothing_and_a_rerun_finishes_the_job(store: ArtifactStore) -> None:
    with (
        pytest.raises(KeyError),
        store.writer("detect", POINTS, stage_version=1, params=PARAMS) as out,
    ):
        out.write(chunk(0))
        raise KeyError("crash in the middle")
    assert not out.committed and not store.exists("detect", out.key)
    assert not any(path.endswith(".tmp") for path in all_files(store))
    ref = commit(store, chunk(6), partition_by=(), inputs=())
    assert ref.key == out.key
    assert len(store.list_files(f"artifacts/detect/{ref.key}/data")) == 2  # one left unlisted
    assert rows_of(store.read_table(ref)) == rows_of(chunk(6))


def test_recommitting_changes_nothing_and_writes_nothing(store: ArtifactStore) -> None:
    ref = commit(store, chunk(0))
    manifest, files = store.manifest(ref), all_files(store)
    with store.writer(
        "detect",
        POINTS,
        stage_version=1,
        params=PARAMS,
        inputs=["1" * 32],
        partition_by=IMAGE_PARTITIONS,
    ) as again:
        assert again.committed and again.ref == ref
        again.write(chunk(100))
    assert again.ref == ref
    assert store.manifest(ref) == manifest
    assert all_files(store) == files
    with pytest.raises(RuntimeError, match="closed"):
        again.write(chunk(0))
    with pytest.raises(RuntimeError, match="closed"), again:
        pass


def test_key_follows_params_inputs_and_stage_version(store: ArtifactStore) -> None:
    first = commit(store, chunk(0))
    assert commit(store, chunk(0), params={**PARAMS, "threshold": 0.5}).key != first.key
    assert commit(store, chunk(0), inputs=("2" * 32,)).key != first.key
    assert commit(store, chunk(0), inputs=(first,)).key != first.key  # refs are taken as keys
    with store.writer("detect", POINTS, stage_version=2, params=PARAMS, inputs=["1" * 32]) as out:
        pass
    assert out.key != first.key


def test_a_committed_key_refuses_a_writer_with_another_schema_version(
    store: ArtifactStore,
) -> None:
    commit(store, chunk(0))
    newer = SchemaSpec(POINTS.name, 2, POINTS.schema)
    with pytest.raises(SchemaVersionError, match="bump the stage version"):
        store.writer("detect", newer, stage_version=1, params=PARAMS, inputs=["1" * 32])


def test_an_artifact_with_no_rows_commits_and_reads_empty(store: ArtifactStore) -> None:
    ref = commit(store)
    assert ref.rows == 0 and store.manifest(ref).files == ()
    assert store.read_table(ref).schema.equals(POINTS.stamped_schema)
    assert store.read_table(ref).num_rows == 0


def test_a_ref_survives_json_on_its_way_to_another_task(store: ArtifactStore) -> None:
    ref = commit(store, chunk(0))
    travelled = ArtifactRef.from_dict(json.loads(json.dumps(ref.to_dict())))
    assert store.read_table(travelled).num_rows == 6


def test_catalog_lists_committed_artifacts_only(store: ArtifactStore) -> None:
    assert store.catalog().schema.equals(MANIFEST.stamped_schema)
    a = commit(store, chunk(0), stage="detect")
    b = commit(store, chunk(0), stage="match")
    with (
        pytest.raises(ValueError),
        store.writer("enhance", POINTS, stage_version=1, params={}) as out,
    ):
        out.write(chunk(0))
        raise ValueError("never committed")
    catalog = store.catalog()
    assert catalog.select(["stage", "key"]).to_pylist() == [
        {"stage": "detect", "key": a.key},
        {"stage": "match", "key": b.key},
    ]
    assert store.catalog("match").column("key").to_pylist() == [b.key]
    assert store.catalog("enhance").num_rows == 0


def test_a_changed_file_fails_its_sha256_check(store: ArtifactStore) -> None:
    ref = commit(store, chunk(0), partition_by=())
    (entry,) = store.manifest(ref).files
    forged = pa.BufferOutputStream()
    pq.write_table(POINTS.conform(chunk(50)), forged)
    overwrite(store, entry.path, forged.getvalue().to_pybytes())
    with pytest.raises(IntegrityError, match=re.escape(f"{entry.path}: sha256 is")):
        store.read_table(ref)
    assert rows_of(store.read_table(ref, verify=False)) == rows_of(chunk(50))


def test_a_row_count_unlike_the_manifest_is_refused_even_unverified(store: ArtifactStore) -> None:
    ref = commit(store, chunk(0), partition_by=())
    (entry,) = store.manifest(ref).files
    shorter = pa.BufferOutputStream()
    pq.write_table(POINTS.conform(chunk(0, rows=2)), shorter)
    overwrite(store, entry.path, shorter.getvalue().to_pybytes())
    with pytest.raises(IntegrityError, match="2 rows, its manifest says 6"):
        store.read_table(ref, verify=False)


def test_a_missing_listed_file_is_an_integrity_error_naming_it(store: ArtifactStore) -> None:
    ref = commit(store, chunk(0))
    entry = store.manifest(ref).files[0]
    store.filesystem.delete_file(f"{store.root}/{entry.path}")
    with pytest.raises(IntegrityError, match=re.escape(f"{entry.path}: no such file")):
        store.read_table(ref)


def test_a_file_of_another_schema_version_is_refused_naming_it(store: ArtifactStore) -> None:
    ref = commit(store, chunk(0), partition_by=())
    (entry,) = store.manifest(ref).files
    store.put_file(entry.path, chunk(0), SchemaSpec(POINTS.name, 2, POINTS.schema))
    with pytest.raises(SchemaVersionError) as caught:
        store.read_table(ref, verify=False)
    assert str(caught.value) == (
        f"{store.describe(entry.path)}: schema 'test_store_points' is version 2 in the file, "
        "this code reads version 1"
    )


def test_an_artifact_committed_by_newer_code_is_refused_naming_its_manifest(
    store: ArtifactStore,
) -> None:
    with store.writer(
        "detect", SchemaSpec(POINTS.name, 3, POINTS.schema), stage_version=1, params={}
    ) as out:
        out.write(chunk(0))
    with pytest.raises(
        SchemaVersionError,
        match=re.escape(
            f"detect/{out.key}/_manifest.parquet: schema 'test_store_points' is version 3 in "
            "the manifest, this code reads version 1"
        ),
    ):
        store.read_table(out.ref)


def test_a_manifest_copied_to_another_key_is_refused(store: ArtifactStore) -> None:
    ref = commit(store, chunk(0))
    elsewhere = f"artifacts/detect/{'e' * 32}/_manifest.parquet"
    overwrite(store, elsewhere, raw_bytes(store, f"artifacts/detect/{ref.key}/_manifest.parquet"))
    with pytest.raises(IntegrityError, match=f"manifest is for detect/{ref.key}, not detect/"):
        store.manifest("detect", "e" * 32)


def test_a_failed_local_write_leaves_no_temporary_file(tmp_path: Path) -> None:
    store = open_store(str(tmp_path))
    (tmp_path / "quarantine" / "blocked.parquet").mkdir(parents=True)
    with pytest.raises(OSError):
        store.put_file("quarantine/blocked.parquet", chunk(0), POINTS)
    assert [path.name for path in (tmp_path / "quarantine").iterdir()] == ["blocked.parquet"]


def test_an_artifact_is_addressed_by_a_ref_or_by_stage_and_key(store: ArtifactStore) -> None:
    ref = commit(store, chunk(0))
    assert store.exists(ref) and store.exists("detect", ref.key)
    assert store.ref("detect", ref.key) == ref
    with pytest.raises(TypeError, match="not both"):
        store.exists(ref, ref.key)
    with pytest.raises(TypeError, match="needs a key"):
        store.exists("detect")


def test_missing_artifact_error_names_stage_key_and_store(store: ArtifactStore) -> None:
    missing = ArtifactRef("detect", "f" * 32, POINTS.name, 1, 0)
    with pytest.raises(
        ArtifactNotFoundError,
        match=f"no committed artifact detect/{'f' * 32} in {re.escape(store.uri)}",
    ):
        store.read_table(missing)
    assert not store.exists(missing)


@pytest.mark.parametrize(
    ("table", "options", "error", "message"),
    [
        (chunk(0).drop_columns(["distance"]), {}, SchemaError, "missing columns"),
        (chunk(0), {"partition_by": ("site",)}, ValueError, "'site' is not in schema"),
        (
            chunk(0).set_column(
                0, pa.field("mission", pa.string()), pa.array([None] * 6, pa.string())
            ),
            {"partition_by": ("mission",)},
            SchemaError,
            "non-nullable",
        ),
        (chunk(0), {"stage": "../escape"}, ValueError, "stage '../escape' must match"),
        (chunk(0), {"inputs": "abc"}, TypeError, "got the str 'abc'"),
    ],
)
def test_bad_writes_are_refused_clearly(
    store: ArtifactStore, table: pa.Table, options: dict[str, Any], error: type, message: str
) -> None:
    options = {"stage": "detect", **options}
    with (
        pytest.raises(error, match=re.escape(message)),
        store.writer(spec=POINTS, stage_version=1, params={}, **options) as out,
    ):
        out.write(table)


def test_a_null_partition_value_is_refused(store: ArtifactStore) -> None:
    nullable = SchemaSpec("test_store_nullable", 1, pa.schema([("site", pa.string())]))
    out = store.writer("detect", nullable, stage_version=1, params={}, partition_by=("site",))
    with pytest.raises(ValueError, match="partition column 'site' has a null value"), out:
        out.write(pa.table({"site": ["a", None]}))
    assert not store.exists("detect", out.key)


def race(uri: str, barrier: Any, results: Any) -> None:
    """One of two processes committing the same artifact at the same moment."""
    store = open_store(uri)
    with store.writer(
        "detect", POINTS, stage_version=1, params=PARAMS, partition_by=IMAGE_PARTITIONS
    ) as out:
        out.write(chunk(0))
        barrier.wait()
        out.write(chunk(6))
        barrier.wait()
    results.put(out.ref.to_dict())


def test_two_processes_committing_one_key_end_with_one_whole_artifact(tmp_path: Path) -> None:
    uri = str(tmp_path / "store")
    context = multiprocessing.get_context("spawn")
    barrier, results = context.Barrier(2, timeout=60), context.Queue()
    workers = [context.Process(target=race, args=(uri, barrier, results)) for _ in range(2)]
    for worker in workers:
        worker.start()
    refs = [results.get(timeout=60) for _ in workers]
    for worker in workers:
        worker.join(timeout=60)
        assert worker.exitcode == 0
    assert refs[0] == refs[1]
    store = open_store(uri)
    ref = ArtifactRef.from_dict(refs[0])
    manifest = store.manifest(ref)
    for entry in manifest.files:
        assert hashlib.sha256(raw_bytes(store, entry.path)).hexdigest() == entry.sha256
    assert not [path for path in all_files(store) if path.endswith(".tmp")]
    assert rows_of(store.read_table(ref)) == rows_of(pa.concat_tables([chunk(0), chunk(6)]))
    assert store.catalog().num_rows == 1


def test_open_store_on_a_folder_path_or_file_uri(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    folder = tmp_path / "lake"
    ref = commit(open_store(str(folder)), chunk(0))
    assert open_store(folder.as_uri()).exists(ref)
    monkeypatch.chdir(tmp_path)
    relative = open_store("lake")
    assert relative.root == folder.as_posix() and relative.exists(ref)
    assert isinstance(relative.filesystem, pafs.LocalFileSystem)


@pytest.mark.parametrize(
    ("uri", "options", "error", "message"),
    [
        ("gs://bucket/lake", {}, ValueError, "unsupported scheme 'gs'"),
        ("s3:///lake", {}, ValueError, "names no bucket"),
        ("s3://bucket/lake?endpoint_override=x", {}, ValueError, "as keywords"),
        ("file://elsewhere/lake", {}, ValueError, "another host"),
        ("", {}, ValueError, "store URI is empty"),
        ("some/folder", {"region": "us-east-1"}, TypeError, "apply to s3:// stores only"),
        ("s3://bucket/lake", {"no_such_option": 1}, TypeError, "bad S3 option"),
    ],
)
def test_bad_store_uris_are_refused_naming_them(
    uri: str, options: dict[str, Any], error: type, message: str
) -> None:
    with pytest.raises(error, match=re.escape(message)):
        open_store(uri, **options)


def test_s3_store_uri_and_root(s3_server: S3Server) -> None:
    bucket = s3_server.bucket
    store = open_store(f"s3://{bucket}/nightly/", **s3_server.options)
    assert (store.uri, store.root) == (f"s3://{bucket}/nightly", f"{bucket}/nightly")
    assert isinstance(store.filesystem, pafs.S3FileSystem)


def test_s3_endpoint_and_keys_from_the_environment(
    s3_server: S3Server, monkeypatch: pytest.MonkeyPatch
) -> None:
    credentials = s3_server.credentials
    monkeypatch.setenv("AWS_ACCESS_KEY_ID", credentials["access_key"])
    monkeypatch.setenv("AWS_SECRET_ACCESS_KEY", credentials["secret_key"])
    monkeypatch.setenv("AWS_DEFAULT_REGION", credentials["region"])
    monkeypatch.setenv("AWS_ENDPOINT_URL", "http://127.0.0.1:9")  # the S3-specific one wins
    monkeypatch.setenv("AWS_ENDPOINT_URL_S3", s3_server.url)
    uri = s3_server.uri()
    ref = commit(open_store(uri), chunk(0))
    assert open_store(uri, **s3_server.options).read_table(ref).num_rows == 6


def test_explicit_endpoint_beats_the_environment_which_can_be_ignored(
    s3_server: S3Server, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("AWS_ENDPOINT_URL", "http://127.0.0.1:9")
    assert not open_store(s3_server.uri(), **s3_server.options).exists("detect", "0" * 32)
    monkeypatch.setenv("AWS_IGNORE_CONFIGURED_ENDPOINT_URLS", "true")
    credentials = s3_server.credentials
    plain = pafs.S3FileSystem(**credentials, allow_delayed_open=True)
    assert open_store(f"s3://{s3_server.bucket}/x", **credentials).filesystem.equals(plain)
