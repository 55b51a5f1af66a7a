"""`rover-vision build-training-set`: the distance network's labelled keypoints from a drop."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer
from rich.console import Console
from rich.table import Table

console = Console()


def build_training_set(
    drop: Annotated[str, typer.Option(help="The drop: a folder or s3:// prefix holding nav/.")],
    store: Annotated[str, typer.Option(help="The artifact store: a folder or s3://bucket/prefix.")],
    truth: Annotated[
        Path | None,
        typer.Option(help="A synthetic drop's truth folder: carry true points for evaluation."),
    ] = None,
) -> None:
    """Label whole-frame keypoints of a drop's pairs by CAHV triangulation, split by pair."""
    from cli.nightly import prefect_defaults

    prefect_defaults()
    from flows.training_set import training_set

    try:
        with console.status(f"labelling the keypoints of {drop}"):
            result = training_set(drop=drop, store=store, truth=str(truth) if truth else None)
    except Exception as err:  # noqa: BLE001 - whatever failed the run, say what and exit non-zero
        console.print(f"[red]training set failed:[/red] {type(err).__name__}: {err}")
        raise typer.Exit(1) from None
    table = Table(title=f"training set {result['training_set']['key'][:16]}...")
    for column in ("split", "pairs", "keypoints"):
        table.add_column(column, justify="left" if column == "split" else "right")
    for name, counts in result["splits"].items():
        table.add_row(name, str(counts["pairs"]), str(counts["keypoints"]))
    console.print(table)
    console.print(f"store: {store}")
