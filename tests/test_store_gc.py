"""`rover-vision store gc`: what crashed writers leave (temporaries, data files no manifest
lists, stale claims) is listed, and with --apply removed, once older than the grace period;
nothing a committed artifact, the quarantine, the model registry or a writer at work holds is
touched, whatever the grace."""

from __future__ import annotations

import json
import multiprocessing
import os
import time
import uuid
from contextlib import ExitStack
from datetime import date, datetime, timedelta, timezone

import pyarrow as pa
import pyarrow.fs as pafs
import pytest
from typer.testing import CliRunner

from roverpipeline.cli.main import app
from roverpipeline.schemas import ArtifactRef, QuarantineEntry, SchemaSpec, register
from roverpipeline.storage import (
    IMAGE_PARTITIONS,
    ArtifactStore,
    IntegrityError,
    ModelRegistry,
    append_quarantine,
    claims,
    holders,
    layout,
    open_store,
    read_quarantine,
)
from roverpipeline.storage.gc import STALE_CLAIM, Garbage, find_garbage, remove_garbage

ROWS = register(
    SchemaSpec(
        "gc_test_rows",
        1,
        pa.schema(
            [
                pa.field("mission", pa.string(), nullable=False),
                pa.field("instrument", pa.string(), nullable=False),
                pa.field("acquisition_date", pa.date32(), nullable=False),
                pa.field("value", pa.int64()),
            ]
        ),
    )
)
GRACE = timedelta(hours=24)


class _Crash(Exception):
    """What ends a writer before it commits."""


def _rows(start: int, count: int = 4) -> pa.Table:
    return pa.table(
        {
            "mission": ["ch3"] * count,
            "instrument": ["navcam"] * count,
            "acquisition_date": [date(2023, 8, 25 + i % 2) for i in range(count)],
            "value": list(range(start, start + count)),
        }
    )


def _writer(store: ArtifactStore, run: int):
    return store.writer(
        "demo", ROWS, stage_version=1, params={"run": run}, partition_by=IMAGE_PARTITIONS
    )


def _commit(store: ArtifactStore, run: int) -> ArtifactRef:
    with _writer(store, run) as out:
        out.write(_rows(10 * run))
    return out.ref


def _crash_writing(store: ArtifactStore, run: int) -> list[str]:
    """The data files of a writer that crashed before its commit."""
    before = set(_files(store))
    with pytest.raises(_Crash), _writer(store, run) as out:
        out.write(_rows(10 * run, count=1))
        raise _Crash
    return sorted(set(_files(store)) - before)


def _leave_temporary(store: ArtifactStore, folder: str) -> str:
    """A temporary as a local write killed before its rename leaves it."""
    path = f"{folder}/.part-{'0' * 16}.parquet.{uuid.uuid4().hex}.tmp"
    store.filesystem.create_dir(f"{store.root}/{folder}", recursive=True)
    with store.filesystem.open_output_stream(f"{store.root}/{path}") as out:
        out.write(b"PAR1 half a file")
    return path


def _files(store: ArtifactStore) -> dict[str, pafs.FileInfo]:
    selector = pafs.FileSelector(store.root, recursive=True, allow_not_found=True)
    return {
        info.path[len(store.root) + 1 :]: info
        for info in store.filesystem.get_file_info(selector)
        if info.type == pafs.FileType.File
    }


def _fill(store: ArtifactStore) -> tuple[list[ArtifactRef], list[str], list[str]]:
    """Committed artifacts, the quarantine and a model, what crashes left long ago, and
    files of a writer that crashed a moment ago: (committed, old garbage, fresh garbage)."""
    committed = [_commit(store, 1), _commit(store, 2)]
    append_quarantine(store, [QuarantineEntry("nav/a.png", "ingest", "bad_image", "a.png: bad")])
    ModelRegistry(store).register(b"onnx", name="ann", rig_id="f" * 64, card="#", metrics={})
    old = _crash_writing(store, 3)
    old.append(_leave_temporary(store, f"artifacts/demo/{committed[0].key}/data"))
    old.append(_leave_temporary(store, "quarantine"))
    time.sleep(1.1)  # S3 keeps whole seconds: the fresh files must be a second younger
    fresh = _crash_writing(store, 4)
    return committed, sorted(old), fresh


def _between(store: ArtifactStore, old: list[str], fresh: list[str]) -> datetime:
    """A time the old files are past the grace period at, and the fresh ones are not."""
    files = _files(store)
    oldest_fresh = min(files[path].mtime for path in fresh)
    newest_old = max(files[path].mtime for path in old)
    assert newest_old < oldest_fresh
    return newest_old + (oldest_fresh - newest_old) / 2 + GRACE


def test_a_sweep_lists_then_removes_only_old_files_no_manifest_lists(store):
    committed, old, fresh = _fill(store)
    kept = sorted(set(_files(store)) - set(old))
    now = _between(store, old, fresh)
    garbage = find_garbage(store, GRACE, now)
    assert [item.path for item in garbage] == old
    sizes = {path: info.size for path, info in _files(store).items()}
    assert [item.size for item in garbage] == [sizes[path] for path in old]
    assert sorted(_files(store)) == sorted(kept + old)  # finding deletes nothing
    removed = remove_garbage(store, garbage)
    assert [item.path for item in removed] == old
    assert sorted(_files(store)) == kept
    for ref in committed:
        assert store.read_table(ref).num_rows == 4
    assert read_quarantine(store).num_rows == 1
    assert len(ModelRegistry(store).list_models()) == 1
    assert find_garbage(store, GRACE, now) == []


def test_a_file_written_again_after_the_sweep_found_it_is_kept(tmp_path):
    """A re-run after a crash writes the same content-named files, then commits them."""
    store = open_store(str(tmp_path / "store"))
    (orphan,) = _crash_writing(store, 1)
    garbage = find_garbage(store, GRACE, datetime.now(timezone.utc) + 2 * GRACE)
    assert [item.path for item in garbage] == [orphan]
    time.sleep(0.05)  # the re-run comes later, as file times see it
    with _writer(store, 1) as out:  # the same rows the crashed writer wrote
        out.write(_rows(10, count=1))
    assert [entry.path for entry in store.manifest(out.ref).files] == [orphan]
    assert remove_garbage(store, garbage) == []
    assert store.read_table(out.ref).num_rows == 1


def _backdate(store: ArtifactStore, paths: list[str], age: timedelta) -> None:
    when = time.time() - age.total_seconds()
    for path in paths:
        os.utime(f"{store.root}/{path}", (when, when))


def _gc(*args: str):
    return CliRunner().invoke(app, ["store", "gc", *args], terminal_width=250)


def test_the_command_is_a_dry_run_unless_told_to_apply(tmp_path):
    store = open_store(str(tmp_path / "store"))
    committed = _commit(store, 1)
    orphans = _crash_writing(store, 2)
    temporary = _leave_temporary(store, "quarantine")
    _backdate(store, [*orphans, temporary], timedelta(hours=30))
    fresh = _crash_writing(store, 3)
    before = sorted(_files(store))
    listed = _gc(store.uri)
    assert listed.exit_code == 0, listed.output
    for path in [*orphans, temporary]:
        assert path in listed.output
    assert not any(path in listed.output for path in fresh)
    total = sum(info.size for path, info in _files(store).items() if path in orphans)
    total += _files(store)[temporary].size
    assert f"{len(orphans) + 1} files, {total:,} bytes" in listed.output
    assert "dry run" in listed.output and sorted(_files(store)) == before
    removed = _gc(store.uri, "--apply")
    assert removed.exit_code == 0, removed.output
    assert f"removed {len(orphans) + 1} files, {total:,} bytes" in removed.output
    assert sorted(_files(store)) == sorted(set(before) - {*orphans, temporary})
    assert store.read_table(committed).num_rows == 4
    everything = _gc(store.uri, "--apply", "--grace-hours", "0")
    assert everything.exit_code == 0, everything.output
    assert sorted(_files(store)) == sorted(set(before) - {*orphans, temporary, *fresh})


def test_a_negative_grace_is_refused(tmp_path):
    (tmp_path / "store").mkdir()
    result = _gc(str(tmp_path / "store"), "--grace-hours", "-1")
    assert result.exit_code == 2 and "grace-hours" in result.output


def test_a_store_that_is_not_there_is_one_line(tmp_path):
    result = _gc(str(tmp_path / "typo"))
    assert result.exit_code == 2 and "typo: no store there" in result.output
    assert len(result.output.strip().splitlines()) == 1


def _sweep_now(store: ArtifactStore) -> list[Garbage]:
    """`store gc --apply --grace-hours 0`, from code: every file found is past the grace."""
    later = datetime.now(timezone.utc) + timedelta(minutes=1)
    return remove_garbage(store, find_garbage(store, timedelta(0), later))


def _claims(store: ArtifactStore) -> list[str]:
    return sorted(path for path in _files(store) if path.startswith(f"{layout.CLAIMS}/"))


def test_a_sweep_beside_an_open_writer_leaves_its_files_and_the_commit_reads(store):
    """Issue 37: a sweep between a writer's data files and its manifest removed the files,
    the manifest committed them anyway, and every later read failed."""
    with _writer(store, 1) as out:
        out.write(_rows(10))
        written = set(_files(store))
        assert _sweep_now(store) == []
        assert written <= set(_files(store))
    assert store.read_table(out.ref).num_rows == 4
    assert {entry.path for entry in store.manifest(out.ref).files} <= set(_files(store))
    assert _claims(store) == []  # let go at the commit


def test_a_sweep_checks_the_claims_again_at_deletion(store):
    """What a sweep found before a writer claimed its folder is kept while the writer is at
    work, and swept once the writer's manifest does not list it."""
    orphans = _crash_writing(store, 1)
    assert _claims(store) == []  # a writer that fails lets go too
    later = datetime.now(timezone.utc) + timedelta(minutes=1)
    garbage = find_garbage(store, timedelta(0), later)
    assert [item.path for item in garbage] == orphans
    with _writer(store, 1) as out:  # the re-run, with other rows this time
        out.write(_rows(50))
        assert remove_garbage(store, garbage) == []
    assert set(orphans) <= set(_files(store))
    assert [item.path for item in _sweep_now(store)] == orphans
    assert store.read_table(out.ref).num_rows == 4


class _Time:
    """The claims' clock, whose `sleep` ends the sweep the writer waits for at once."""

    def __init__(self, sweep: ExitStack, store: ArtifactStore) -> None:
        self.sweep = sweep
        self.store = store
        self.seen: list[list[str]] = []

    def time(self) -> float:
        return time.time()

    def sleep(self, seconds: float) -> None:
        self.seen.append([path for path in _files(self.store) if layout.is_data_file(path)])
        self.sweep.close()


def test_a_writer_waits_for_a_sweep_under_way_before_it_writes(store, monkeypatch):
    """A sweep that read the claims before the writer claimed its folder may delete there
    until it ends: the writer writes nothing until then."""
    sweep = ExitStack()
    sweep.enter_context(claims.sweeping(store))
    clock = _Time(sweep, store)
    monkeypatch.setattr(claims, "time", clock)
    with _writer(store, 1) as out:
        out.write(_rows(10))
    assert clock.seen == [[]]  # it waited once, with no file written yet
    assert store.read_table(out.ref).num_rows == 4
    assert _claims(store) == []


def _dead_pid() -> int:
    dead = multiprocessing.get_context("spawn").Process(target=time.sleep, args=(0,))
    dead.start()
    dead.join()
    return dead.pid


def _plant_claim(store: ArtifactStore, holder: str, folder: str) -> str:
    path = f"{claims.WRITERS}/{holder}.json"
    store.put_bytes(path, json.dumps({"folder": folder, "files": []}).encode())
    return path


def test_a_dead_writers_claim_protects_nothing_and_is_swept(store):
    orphans = _crash_writing(store, 1)
    folder = orphans[0].split("/data/")[0]
    claim = _plant_claim(store, f"{holders.host()}_{_dead_pid()}_deadbeef0000", folder)
    removed = _sweep_now(store)
    assert sorted(item.path for item in removed) == sorted([claim, *orphans])
    assert {item.kind for item in removed if item.path == claim} == {STALE_CLAIM}
    assert _claims(store) == []


class _Later:
    """The claims' clock an hour on: a claim nobody rewrote since is past its life."""

    def time(self) -> float:
        return time.time() + 3600

    def sleep(self, seconds: float) -> None:
        time.sleep(seconds)


def test_another_hosts_claim_protects_until_it_is_stale(store, monkeypatch):
    orphans = _crash_writing(store, 1)
    folder = orphans[0].split("/data/")[0]
    claim = _plant_claim(store, f"elsewhere_{os.getpid()}_cafe00000000", folder)
    assert _sweep_now(store) == []  # rewritten within stale_s: its holder is at work
    monkeypatch.setattr(claims, "time", _Later())
    removed = _sweep_now(store)
    assert sorted(item.path for item in removed) == sorted([claim, *orphans])


def test_a_commit_whose_file_is_gone_commits_nothing(store):
    """A file gone before the commit (removed by hand, or by a sweep while the writer was
    stopped past its claim's life) fails the commit instead of committing a missing file."""
    gone = pytest.raises(IntegrityError, match="is not committed: 1 of its files")
    with gone, _writer(store, 1) as out:
        out.write(_rows(10, count=1))
        (path,) = [path for path in _files(store) if layout.is_data_file(path)]
        store.filesystem.delete_file(f"{store.root}/{path}")
    assert not store.exists("demo", out.key) and _claims(store) == []
    with _writer(store, 1) as again:
        again.write(_rows(10, count=1))
    assert store.read_table(again.ref).num_rows == 1
