"""`rover-vision store`: what a store holds (committed artifacts, quarantine, models), its
sweep of what crashed writers left (gc), and its check of committed artifacts against their
manifests (verify).

S3 stores take their endpoint and credentials from the usual AWS variables
(AWS_ENDPOINT_URL, AWS_ACCESS_KEY_ID, ...).
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import asdict
from typing import TYPE_CHECKING, Annotated

import typer
from rich.markup import escape

from roverpipeline.cli.checks import check_store
from roverpipeline.cli.common import Column, JsonFlag, Output, fail

if TYPE_CHECKING:
    from roverpipeline.storage import ArtifactStore
    from roverpipeline.storage.gc import Garbage

app = typer.Typer(
    help="Look inside an artifact store (a folder or s3://bucket/prefix).", no_args_is_help=True
)

StoreArgument = Annotated[str, typer.Argument(help="The store: a folder or s3://bucket/prefix.")]


@contextmanager
def _reading(uri: str) -> Iterator[ArtifactStore]:
    """The store at `uri`, which must exist; whatever fails in opening or reading it (a bad
    URI, unreachable S3, a schema this code does not read) ends the command with its message.
    pyarrow and the store load here, when a command runs, not for `--help`."""
    check_store(uri, must_exist=True)  # a local path at once, before pyarrow loads
    import pyarrow.fs as pafs

    from roverpipeline.storage import IntegrityError, open_store

    try:
        store = open_store(uri)
        if store.filesystem.get_file_info(store.root).type == pafs.FileType.NotFound:
            raise FileNotFoundError(f"{uri}: no store there")
        yield store
    except (ValueError, TypeError, OSError, LookupError, IntegrityError) as err:
        fail(str(err))


CATALOG_COLUMNS = (
    Column("stage", lambda row: row["stage"]),
    Column("key", lambda row: row["key"], min_width=32, no_wrap=True),
    Column("schema", lambda row: f"{row['schema_name']} v{row['schema_version']}"),
    Column("rows", lambda row: str(row["rows"]), "right"),
    Column("files", lambda row: str(row["files"]), "right"),
    Column("created", lambda row: row["created"].isoformat(timespec="seconds")),
)


@app.command("catalog")
def catalog(
    store: StoreArgument,
    stage: Annotated[str | None, typer.Option(help="Only this stage.")] = None,
    as_json: JsonFlag = False,
) -> None:
    """List the committed artifacts: stage, key, schema, rows, files, when."""
    with _reading(store) as opened:
        manifests = opened.catalog(stage).to_pylist()
    rows = [
        {
            "stage": row["stage"],
            "key": row["key"],
            "schema_name": row["schema_name"],
            "schema_version": row["schema_version"],
            "rows": sum(f["rows"] for f in row["files"]),
            "files": len(row["files"]),
            "created": row["created"],
        }
        for row in manifests
    ]
    out = Output(as_json)
    out.put("store", store)
    out.table("artifacts", rows, CATALOG_COLUMNS, f"{len(rows)} committed artifacts in {store}")
    out.done()


QUARANTINE_COLUMNS = (
    Column("time", lambda row: row["time"].isoformat(timespec="seconds")),
    *(
        Column(name, lambda row, name=name: row[name])
        for name in ("stage", "code", "item", "message")
    ),
)


@app.command("quarantine")
def quarantine(store: StoreArgument, as_json: JsonFlag = False) -> None:
    """List quarantined items with their stage, code and message."""
    from roverpipeline.storage import read_quarantine

    with _reading(store) as opened:
        items = read_quarantine(opened)
    rows = [
        {name: row[name] for name in ("time", "stage", "code", "item", "message")}
        for row in items.sort_by("time").to_pylist()
    ]
    counts: dict[str, int] = {}
    for row in rows:
        counts[row["code"]] = counts.get(row["code"], 0) + 1
    out = Output(as_json)
    out.put("store", store)
    out.table("items", rows, QUARANTINE_COLUMNS, f"{len(rows)} quarantined items in {store}")
    out.put("counts_by_code", counts)
    for code, count in counts.items():
        out.show(f"{code}: {count}")
    out.done()


MODEL_COLUMNS = (
    Column("name", lambda row: row["name"]),
    Column("sha256", lambda row: row["sha256"][:16], min_width=16, no_wrap=True),
    Column("rig id", lambda row: row["rig_id"][:16]),
    Column("bytes", lambda row: str(row["onnx_bytes"])),
    Column(
        "metrics", lambda row: ", ".join(f"{k}={v:.4g}" for k, v in sorted(row["metrics"].items()))
    ),
    Column("created", lambda row: row["created"].isoformat(timespec="seconds")),
)


@app.command("models")
def models(
    store: StoreArgument,
    rig: Annotated[str | None, typer.Option(help="Only this rig id.")] = None,
    as_json: JsonFlag = False,
) -> None:
    """List registered models: name, sha256, rig, size, metrics."""
    from roverpipeline.storage import ModelRegistry

    with _reading(store) as opened:
        infos = ModelRegistry(opened).list_models(rig)
    rows = [
        {
            "name": info.name,
            "sha256": info.sha256,
            "rig_id": info.rig_id,
            "onnx_bytes": info.onnx_bytes,
            "metrics": info.metrics,
            "created": info.created,
        }
        for info in infos
    ]
    out = Output(as_json)
    out.put("store", store)
    out.table("models", rows, MODEL_COLUMNS, f"{len(rows)} registered models in {store}")
    out.done()


def _sizes(items: list[Garbage]) -> str:
    return f"{len(items)} files, {sum(item.size for item in items):,} bytes"


@app.command("gc")
def gc(
    store: StoreArgument,
    apply: Annotated[
        bool, typer.Option("--apply", help="Delete the files; without it, only list them.")
    ] = False,
    grace_hours: Annotated[
        float,
        typer.Option(
            min=0, help="Only files older than this: a writer at work has files not yet listed."
        ),
    ] = 24.0,
    as_json: JsonFlag = False,
) -> None:
    """List, or with --apply delete, what crashed writers left: temporaries, data files no
    committed artifact lists, stale claims. What a writer at work has claimed is kept, whatever
    the grace."""
    from datetime import timedelta

    from roverpipeline.storage.gc import find_garbage, remove_garbage

    with _reading(store) as opened:
        garbage = find_garbage(opened, timedelta(hours=grace_hours))
        removed = remove_garbage(opened, garbage) if apply else []
    out = Output(as_json)
    out.put("store", store)
    out.fact(
        "grace_hours",
        grace_hours,
        f"files older than {grace_hours:g} h that no committed artifact lists:",
    )
    out.put("garbage", [_garbage_row(item) for item in garbage])
    for item in garbage:
        when = item.modified.isoformat(timespec="seconds")
        out.show(f"{item.size:>14,}  {when}  {item.kind:<12}  {escape(item.path)}")
    out.put("applied", apply)
    out.put("removed", [item.path for item in removed])
    kept = len(garbage) - len(removed) if apply else 0
    out.put("kept", kept)
    if not apply:
        out.show(f"{_sizes(garbage)} to remove; dry run, --apply removes them")
    else:
        out.show(f"removed {_sizes(removed)}")
    if kept:
        out.show(
            f"{kept} files were written again, committed or claimed by a writer since they were "
            "found, and are kept"
        )
    out.done()


def _garbage_row(item: Garbage) -> dict:
    return {"path": item.path, "kind": item.kind, "bytes": item.size, "modified": item.modified}


@app.command("verify")
def verify(
    store: StoreArgument,
    repair: Annotated[
        bool,
        typer.Option(
            "--repair",
            help="Remove the manifest of each broken artifact, so the next run makes it again.",
        ),
    ] = False,
    as_json: JsonFlag = False,
) -> None:
    """Check every committed artifact's files against its manifest (there, and the sha256 it
    recorded), one line a problem. Artifacts built on a broken one are kept unless their own
    files are broken: the one made again has the key they name. Exit status 0 when the store
    is whole or repaired, 1 when problems remain."""
    from roverpipeline.storage.verify import find_problems
    from roverpipeline.storage.verify import repair as repair_artifacts

    with _reading(store) as opened:
        checked, problems = find_problems(opened)
        removed = repair_artifacts(opened, problems) if repair else []
    out = Output(as_json)
    out.put("store", store)
    out.put("problems", [asdict(problem) for problem in problems])
    for problem in problems:
        out.show(
            f"{problem.stage}/{problem.key}  {escape(problem.path)}  {escape(problem.problem)}"
        )
    broken = len({(problem.stage, problem.key) for problem in problems})
    out.put("checked", checked)
    out.fact("broken", broken, f"{checked} artifacts checked, {broken} broken")
    out.put("removed", [{"stage": stage, "key": key} for stage, key in removed])
    for stage, key in removed:
        out.show(f"removed the manifest of {stage}/{key}: the next run makes it again")
    remaining = [p for p in problems if not p.repairable] if repair else problems
    out.put("remaining", len(remaining))
    if remaining and not repair:
        out.show("--repair removes the broken artifacts' manifests")
    out.done()
    if remaining:
        raise typer.Exit(1)
