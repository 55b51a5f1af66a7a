"""`rover-vision store`: what a store holds (committed artifacts, quarantine, models), its
sweep of what crashed writers left (gc), and its check of committed artifacts against their
manifests (verify).

S3 stores take their endpoint and credentials from the usual AWS variables
(AWS_ENDPOINT_URL, AWS_ACCESS_KEY_ID, ...).
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from typing import TYPE_CHECKING, Annotated

import typer
from rich.markup import escape
from rich.table import Table

from cli.checks import check_store
from cli.common import console, fail

if TYPE_CHECKING:
    from storage import ArtifactStore
    from storage.gc import Garbage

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

    from storage import IntegrityError, open_store

    try:
        store = open_store(uri)
        if store.filesystem.get_file_info(store.root).type == pafs.FileType.NotFound:
            raise FileNotFoundError(f"{uri}: no store there")
        yield store
    except (ValueError, TypeError, OSError, LookupError, IntegrityError) as err:
        fail(str(err))


@app.command("catalog")
def catalog(
    store: StoreArgument, stage: Annotated[str | None, typer.Option(help="Only this stage.")] = None
) -> None:
    """List the committed artifacts: stage, key, schema, rows, files, when."""
    with _reading(store) as opened:
        manifests = opened.catalog(stage)
    table = Table(title=f"{manifests.num_rows} committed artifacts in {store}")
    for column in ("stage", "key", "schema", "rows", "files", "created"):
        table.add_column(
            column,
            justify="right" if column in ("rows", "files") else "left",
            min_width=32 if column == "key" else None,
            no_wrap=column == "key",
        )
    for row in manifests.to_pylist():
        table.add_row(
            row["stage"],
            row["key"],
            f"{row['schema_name']} v{row['schema_version']}",
            str(sum(f["rows"] for f in row["files"])),
            str(len(row["files"])),
            row["created"].isoformat(timespec="seconds"),
        )
    console.print(table)


@app.command("quarantine")
def quarantine(store: StoreArgument) -> None:
    """List quarantined items with their stage, code and message."""
    import pyarrow.compute as pc

    from storage import read_quarantine

    with _reading(store) as opened:
        rows = read_quarantine(opened)
    counts = pc.value_counts(rows.column("code")).to_pylist() if rows.num_rows else []
    table = Table(title=f"{rows.num_rows} quarantined items in {store}")
    for column in ("time", "stage", "code", "item", "message"):
        table.add_column(column)
    for row in rows.sort_by("time").to_pylist():
        table.add_row(
            row["time"].isoformat(timespec="seconds"),
            row["stage"],
            row["code"],
            row["item"],
            row["message"],
        )
    console.print(table)
    for count in counts:
        console.print(f"{count['values']}: {count['counts']}")


@app.command("models")
def models(
    store: StoreArgument, rig: Annotated[str | None, typer.Option(help="Only this rig id.")] = None
) -> None:
    """List registered models: name, sha256, rig, size, metrics."""
    from storage import ModelRegistry

    with _reading(store) as opened:
        infos = ModelRegistry(opened).list_models(rig)
    table = Table(title=f"{len(infos)} registered models in {store}")
    for column in ("name", "sha256", "rig id", "bytes", "metrics", "created"):
        table.add_column(
            column, min_width=16 if column == "sha256" else None, no_wrap=column == "sha256"
        )
    for info in infos:
        metrics = ", ".join(f"{k}={v:.4g}" for k, v in sorted(info.metrics.items()))
        table.add_row(
            info.name,
            info.sha256[:16],
            info.rig_id[:16],
            str(info.onnx_bytes),
            metrics,
            info.created.isoformat(timespec="seconds"),
        )
    console.print(table)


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
) -> None:
    """List, or with --apply delete, what crashed writers left: temporaries, data files no
    committed artifact lists, stale claims. What a writer at work has claimed is kept, whatever
    the grace."""
    from datetime import timedelta

    from storage.gc import find_garbage, remove_garbage

    with _reading(store) as opened:
        garbage = find_garbage(opened, timedelta(hours=grace_hours))
        removed = remove_garbage(opened, garbage) if apply else []
    console.print(f"files older than {grace_hours:g} h that no committed artifact lists:")
    for item in garbage:
        when = item.modified.isoformat(timespec="seconds")
        console.print(
            f"{item.size:>14,}  {when}  {item.kind:<12}  {escape(item.path)}", soft_wrap=True
        )
    if not apply:
        console.print(f"{_sizes(garbage)} to remove; dry run, --apply removes them")
        return
    console.print(f"removed {_sizes(removed)}")
    kept = len(garbage) - len(removed)
    if kept:
        console.print(
            f"{kept} files were written again, committed or claimed by a writer since they were "
            "found, and are kept"
        )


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
) -> None:
    """Check every committed artifact's files against its manifest (there, and the sha256 it
    recorded), one line a problem. Artifacts built on a broken one are kept unless their own
    files are broken: the one made again has the key they name. Exit status 0 when the store
    is whole or repaired, 1 when problems remain."""
    from storage.verify import find_problems
    from storage.verify import repair as repair_artifacts

    with _reading(store) as opened:
        checked, problems = find_problems(opened)
        removed = repair_artifacts(opened, problems) if repair else []
    for problem in problems:
        console.print(
            f"{problem.stage}/{problem.key}  {escape(problem.path)}  {escape(problem.problem)}",
            soft_wrap=True,
        )
    broken = len({(problem.stage, problem.key) for problem in problems})
    console.print(f"{checked} artifacts checked, {broken} broken")
    for stage, key in removed:
        console.print(f"removed the manifest of {stage}/{key}: the next run makes it again")
    remaining = [p for p in problems if not p.repairable] if repair else problems
    if remaining:
        if not repair:
            console.print("--repair removes the broken artifacts' manifests")
        raise typer.Exit(1)
