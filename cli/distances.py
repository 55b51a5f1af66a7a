"""`rover-vision build-training-set`: the distance network's labelled keypoints from a drop."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer
from rich.console import Console
from rich.table import Table

from cli.extras import require_train_extra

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


def train_ann(
    store: Annotated[str, typer.Option(help="The store holding the training set.")],
    out: Annotated[
        Path,
        typer.Option(
            help="Where to write the ONNX models and cards (models/ replaces the shipped ones)."
        ),
    ],
    training_set: Annotated[
        str | None, typer.Option(help="The training set's artifact key (default: the newest).")
    ] = None,
    variant: Annotated[
        list[str] | None, typer.Option(help="paper and/or physics (default: both).")
    ] = None,
) -> None:
    """Train the distance network (both variants), score it, write ONNX + card, register it."""
    require_train_extra("train-ann", "torch", "onnx")
    from cli.nightly import prefect_defaults

    prefect_defaults()
    from flows.train_ann import train_networks

    variants = tuple(variant or ("paper", "physics"))
    try:
        with console.status(f"training {', '.join(variants)} on {store}"):
            result = train_networks(
                store=store, training_set=training_set, out=str(out), variants=variants
            )
    except (LookupError, ValueError, TypeError) as err:
        console.print(f"[red]error:[/red] {err}")
        raise typer.Exit(2) from None
    table = Table(title="distance networks, test split, 1-10 m")
    for column in ("variant", "vs CAHV median", "IQR", "vs truth median", "sha256", "current"):
        table.add_column(column, justify="left" if column == "variant" else "right")
    for name, trained in result.items():
        v, t = trained["scores"]["vs_cahv"], trained["scores"]["vs_truth"]
        table.add_row(
            name,
            f"{v['median_cm']:.4f} cm",
            f"{v['iqr_cm'][0]:.4f}-{v['iqr_cm'][1]:.4f} cm",
            f"{t['median_cm']:.4f} cm",
            trained["sha256"][:16],
            "promoted" if trained["promoted"] else "kept the current one",
        )
    console.print(table)


def eval_distances(
    drop: Annotated[str, typer.Option(help="A synthetic drop (folder holding nav/).")],
    truth: Annotated[Path, typer.Option(help="Its truth folder (DROP/truth).")],
    store: Annotated[str, typer.Option(help="The artifact store to run the flows into.")],
    json_out: Annotated[Path, typer.Option("--json", help="Where to write the figures (JSON).")],
    plots: Annotated[
        Path | None, typer.Option(help="Folder for the PNG plots (default: beside the JSON).")
    ] = None,
    ann: Annotated[
        Path | None, typer.Option(help="The paper network (default: the shipped one).")
    ] = None,
    pinn: Annotated[
        Path | None, typer.Option(help="The physics-informed one (default: the shipped one).")
    ] = None,
    pairs: Annotated[
        str,
        typer.Option(
            help="Held-out pairs: 'test' (the drop's test split) or 'all' (a drop the networks never saw)."
        ),
    ] = "test",
) -> None:
    """Score CAHV and both networks on a synthetic drop's held-out pairs (1-10 m)."""
    import json

    from cli.nightly import prefect_defaults
    from rovervision.shipped import shipped_model

    prefect_defaults()
    from flows.nightly import nightly
    from flows.training_set import training_set
    from schemas import ArtifactRef
    from storage import open_store
    from training.distance_plots import plot_error_by_distance, plot_true_vs_predicted
    from training.eval_distances import evaluate

    if pairs not in ("test", "all"):
        console.print(f"[red]error:[/red] --pairs is test or all, not {pairs!r}")
        raise typer.Exit(2)
    try:
        networks = {
            "ann": ann or shipped_model("distance-paper.onnx"),
            "pinn": pinn or shipped_model("distance-physics.onnx"),
        }
        with console.status(f"running the nightly and training-set flows on {drop}"):
            night = nightly(drop=drop, store=store)
            built = training_set(drop=drop, store=store, truth=str(truth))
        summary, arrays = evaluate(
            open_store(store),
            ArtifactRef.from_dict(built["training_set"]),
            ArtifactRef.from_dict(night["objects"]),
            ArtifactRef.from_dict(night["matches"]),
            truth,
            networks,
            ("test",) if pairs == "test" else ("train", "val", "test"),
        )
    except (FileNotFoundError, LookupError, ValueError) as err:
        console.print(f"[red]error:[/red] {err}")
        raise typer.Exit(2) from None
    json_out.parent.mkdir(parents=True, exist_ok=True)
    json_out.write_text(json.dumps(summary, indent=2) + "\n")
    folder = plots or json_out.parent
    folder.mkdir(parents=True, exist_ok=True)
    drawn = [plot_true_vs_predicted(arrays, folder), plot_error_by_distance(arrays, folder)]
    table = Table(title=f"distances on the held-out pairs of {drop}, 1-10 m")
    table.add_column("figure")
    table.add_column("value", justify="right")
    for name, value in summary.items():
        table.add_row(name, str(value if not isinstance(value, float) else f"{value:.4f}"))
    console.print(table)
    console.print(f"scores: {json_out}; plots: {', '.join(str(p) for p in drawn)}")
