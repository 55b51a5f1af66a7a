"""`storage.verify`: every committed artifact whose files are missing or not the bytes its
manifest recorded is found, and repair removes its manifest so the next run makes it again;
a broken store is never a dead end."""

from __future__ import annotations

import hashlib

import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from roverpipeline.schemas import MANIFEST, ArtifactRef, SchemaSpec, register
from roverpipeline.schemas.spec import VERSION_KEY
from roverpipeline.storage import ArtifactStore, ArtifactWriter, IntegrityError, layout, open_store
from roverpipeline.storage.verify import MISSING, find_problems, repair
from roverpipeline.synth.generate import SynthOptions
from roverpipeline.tasks import enhance, ingest

ROWS = register(SchemaSpec("verify_test_rows", 1, pa.schema([("value", pa.int64())])))


def _commit(store: ArtifactStore, run: int, inputs: tuple[ArtifactRef, ...] = ()) -> ArtifactRef:
    with store.writer("demo", ROWS, stage_version=1, params={"run": run}, inputs=inputs) as out:
        out.write(pa.table({"value": [run, run + 1]}))
    return out.ref


def _path(store: ArtifactStore, ref: ArtifactRef) -> str:
    (entry,) = store.manifest(ref).files
    return entry.path


def _corrupt(store: ArtifactStore, path: str) -> None:
    full = f"{store.root}/{path}"
    with store.filesystem.open_input_stream(full) as stream:
        data = bytearray(stream.readall())
    data[len(data) // 2] ^= 0xFF
    with store.filesystem.open_output_stream(full) as out:
        out.write(bytes(data))


def _delete(store: ArtifactStore, path: str) -> None:
    store.filesystem.delete_file(f"{store.root}/{path}")


def _found(store: ArtifactStore) -> list[tuple[str, str, str]]:
    _, problems = find_problems(store)
    return [(p.key, p.path, p.problem.split(" ", 1)[0]) for p in problems]


def _sha256(store: ArtifactStore, path: str) -> str:
    with store.filesystem.open_input_stream(f"{store.root}/{path}") as stream:
        return hashlib.sha256(stream.readall()).hexdigest()


def test_a_deleted_and_a_corrupted_file_are_found_and_repaired(store):
    whole, deleted, corrupted = (_commit(store, run) for run in (1, 2, 3))
    gone, bad = _path(store, deleted), _path(store, corrupted)
    recorded = _sha256(store, bad)
    _delete(store, gone)
    _corrupt(store, bad)
    checked, problems = find_problems(store)
    assert checked == 3
    assert sorted((p.stage, p.key, p.path, p.problem) for p in problems) == sorted(
        [
            ("demo", deleted.key, gone, MISSING),
            (
                "demo",
                corrupted.key,
                bad,
                f"sha256 is {_sha256(store, bad)}, its manifest says {recorded}",
            ),
        ]
    )
    removed = repair(store, problems)
    assert sorted(removed) == sorted([("demo", deleted.key), ("demo", corrupted.key)])
    assert store.committed() == [("demo", whole.key)]
    assert find_problems(store) == (1, [])
    assert store.read_table(whole).num_rows == 2


def test_an_artifact_built_on_a_broken_one_is_kept_unless_its_own_files_are_broken(tmp_path):
    """Its inputs' keys name the artifact made again; one listing the broken file (as a stage
    joined from parts does) holds the broken bytes, and goes too."""
    store = open_store(str(tmp_path / "store"))
    base = _commit(store, 1)
    built_on = _commit(store, 2, inputs=(base,))
    with ArtifactWriter(
        store,
        "joined",
        ROWS,
        stage_version=1,
        params={},
        inputs=[base],
        partition_by=(),
        code_version="test",
    ) as joined:
        joined.adopt(store.manifest(base).files)
    _corrupt(store, _path(store, base))
    assert {key for key, _, _ in _found(store)} == {base.key, joined.key}
    removed = repair(store, find_problems(store)[1])
    assert sorted(removed) == sorted([("demo", base.key), ("joined", joined.key)])
    assert store.committed() == [("demo", built_on.key)]
    again = _commit(store, 1)  # the run makes it again, under the key its dependant names
    assert again.key == base.key and store.manifest(built_on).inputs == (base.key,)
    assert find_problems(store) == (2, [])


def test_a_manifest_that_does_not_read_is_found_and_removed(tmp_path):
    store = open_store(str(tmp_path / "store"))
    whole, broken = _commit(store, 1), _commit(store, 2)
    manifest = layout.manifest_path("demo", broken.key)
    (tmp_path / "store" / manifest).write_bytes(b"PAR1 not a manifest")
    with pytest.raises(pa.ArrowInvalid):
        store.catalog()  # what every command listing the store met
    assert _found(store) == [(broken.key, manifest, "manifest")]
    assert repair(store, find_problems(store)[1]) == [("demo", broken.key)]
    assert store.catalog().column("key").to_pylist() == [whole.key]


def test_a_manifest_of_newer_code_is_reported_and_kept(tmp_path):
    store = open_store(str(tmp_path / "store"))
    ref = _commit(store, 1)
    full = tmp_path / "store" / layout.manifest_path("demo", ref.key)
    table = pq.read_table(full)
    metadata = {**table.schema.metadata, VERSION_KEY: str(MANIFEST.version + 1).encode()}
    pq.write_table(table.replace_schema_metadata(metadata), full)
    _, problems = find_problems(store)
    assert [(p.key, p.problem.split(":")[0], p.repairable) for p in problems] == [
        (ref.key, "written by newer code", False)
    ]
    assert repair(store, problems) == [] and full.exists()


def test_repair_checks_again_and_keeps_an_artifact_whole_by_then(tmp_path):
    store = open_store(str(tmp_path / "store"))
    ref = _commit(store, 1)
    path = tmp_path / "store" / _path(store, ref)
    data = path.read_bytes()
    path.unlink()
    _, problems = find_problems(store)
    assert [p.problem for p in problems] == [MISSING]
    path.write_bytes(data)  # written anew, as by a run, before the repair
    assert repair(store, problems) == []
    assert store.read_table(ref).num_rows == 2


@pytest.fixture
def ingested(synth_drop, tmp_path):
    drop = synth_drop(SynthOptions(sites=1, frames=3, seed=2, size=(128, 128)))
    store = open_store(str(tmp_path / "store"))
    return store, ingest.stage.execute(ingest.IngestConfig(), {"drop": str(drop)}, store).outputs[
        "pairs"
    ]


def test_a_stage_run_after_repair_makes_its_artifact_again(ingested):
    store, pairs = ingested
    confs = [enhance.EnhanceConfig(chunk_pairs=1), enhance.EnhanceConfig(clip_limit=3.0)]
    refs = [
        enhance.stage.execute(conf, {"pairs": pairs}, store).outputs["enhanced"] for conf in confs
    ]
    first = store.manifest(refs[0]).files[0].path
    second = store.manifest(refs[1]).files[-1].path
    _delete(store, first)
    _corrupt(store, second)
    checked, problems = find_problems(store)
    assert [(p.key, p.path, p.problem.split(" ", 1)[0]) for p in problems] == sorted(
        [(refs[0].key, first, MISSING), (refs[1].key, second, "sha256")]
    )
    for ref in refs:
        with pytest.raises(IntegrityError, match="missing file|sha256"):
            store.read_table(ref)
    assert sorted(repair(store, problems)) == sorted(("enhance", ref.key) for ref in refs)
    for conf, ref in zip(confs, refs):
        again = enhance.stage.execute(conf, {"pairs": pairs}, store)
        assert not again.reused and again.outputs["enhanced"] == ref  # made again, same key
        assert store.read_table(ref).num_rows == ref.rows
    assert find_problems(store) == (checked, [])
