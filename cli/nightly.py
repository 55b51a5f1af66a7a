"""`rover-vision nightly` and `rover-vision demo`: run the nightly flow on a drop."""

from __future__ import annotations

import os
import tempfile
from pathlib import Path
from typing import Annotated

import typer
from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn
from rich.table import Table

console = Console()


def prefect_defaults() -> None:
    """Quiet, offline, local Prefect unless the user configured one."""
    home = Path(tempfile.gettempdir()) / "rover-vision-prefect"
    os.environ.setdefault("PREFECT_HOME", str(home))
    os.environ.setdefault("PREFECT_SERVER_ANALYTICS_ENABLED", "false")
    os.environ.setdefault("PREFECT_LOGGING_LEVEL", "WARNING")
    os.environ.setdefault("PREFECT_SERVER_EPHEMERAL_STARTUP_TIMEOUT_SECONDS", "90")
    os.environ.setdefault(
        "PREFECT_LOCAL_STORAGE_PATH", str(Path(os.environ["PREFECT_HOME"]) / "results")
    )


def run_nightly(drop: str, store: str, pair_window_s: float, detector: str | None = None) -> dict:
    """Run the flow with a progress bar; returns its result (raises if the run failed)."""
    prefect_defaults()
    from flows.nightly import nightly
    from tasks.progress import add_listener, remove_listener

    columns = (
        TextColumn("{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TimeElapsedColumn(),
    )
    with Progress(*columns, console=console, transient=True) as progress:
        bars: dict[str, int] = {"flow": progress.add_task("starting the nightly flow", total=None)}

        def listen(stage: str, done: int, total: int) -> None:
            if stage not in bars:
                bars[stage] = progress.add_task(progress_label(stage), total=total)
            progress.update(bars[stage], completed=done, total=total)

        add_listener(listen)
        try:
            return nightly(drop=drop, store=store, pair_window_s=pair_window_s, detector=detector)
        finally:
            remove_listener(listen)


def progress_label(stage: str) -> str:
    """A stage's bar names what it counts: ingest reads labels, every later stage pairs."""
    return f"{stage}: {'labels' if stage == 'ingest' else 'pairs'}"


def print_summary(result: dict, store: str) -> None:
    counts = result["counts"]
    title = "nightly run"
    if result["reused"]:
        title = "drop already ingested: nothing written; outcomes of the run that ingested it"
    table = Table(title=title)
    table.add_column("outcome")
    table.add_column("count", justify="right")
    for name in (
        "products_new",
        "products_redelivered",
        "pairs",
        "images_enhanced",
        "detections",
        "matched_keypoints",
        "objects",
    ):
        table.add_row(name.replace("_", " "), str(counts.get(name, 0)))
    for name, count in sorted(counts.items()):
        if name.startswith("quarantined_"):
            table.add_row(f"quarantined: {name[len('quarantined_') :]}", str(count))
    console.print(table)
    console.print(
        f"store: {store}  (products {result['products']['key']}, pairs {result['pairs']['key']})"
    )


def print_detections(result: dict, store: str, limit: int = 15) -> None:
    """The detections table of the run: counts by class, then the highest-scoring boxes."""
    from schemas import ArtifactRef
    from storage import open_store

    table = open_store(store).read_table(ArtifactRef.from_dict(result["detections"])).to_pylist()
    if not table:
        console.print("detections: none")
        return
    by_class: dict[str, int] = {}
    for row in table:
        by_class[row["class"]] = by_class.get(row["class"], 0) + 1
    shown = sorted(table, key=lambda row: -row["score"])[:limit]
    view = Table(
        title=f"detections: {len(table)} ("
        + ", ".join(f"{n} {c}" for c, n in sorted(by_class.items()))
        + f"); the {len(shown)} highest scores"
    )
    for column in ("pair", "side", "class", "score", "box x0 y0 x1 y1 (px)"):
        view.add_column(column, justify="right" if column == "score" else "left")
    for row in shown:
        box = " ".join(f"{row[k]:.0f}" for k in ("x0", "y0", "x1", "y1"))
        view.add_row(row["pair_id"], row["side"], row["class"], f"{row['score']:.2f}", box)
    console.print(view)
    console.print(f"model sha256 {table[0]['model_sha256'][:16]}...")


def print_objects(result: dict, store: str, limit: int = 15) -> None:
    """The objects table of the run (nearest first) and its rejection counts."""
    from schemas import ArtifactRef
    from storage import open_store

    opened = open_store(store)
    objects = opened.read_table(ArtifactRef.from_dict(result["objects"])).to_pylist()
    refused: dict[str, int] = {}
    for row in opened.read_table(ArtifactRef.from_dict(result["match_rejections"])).to_pylist():
        refused[row["reason"]] = refused.get(row["reason"], 0) + row["objects"]
    shown = sorted(objects, key=lambda row: row["range_m"])[:limit]
    view = Table(title=f"objects: {len(objects)} with a distance; the {len(shown)} nearest")
    for column in ("pair", "class", "score", "range m", "IQR m", "X Y Z (rig, m)", "kp", "method"):
        view.add_column(column, justify="left" if column in ("pair", "class") else "right")
    for row in shown:
        xyz = " ".join(f"{row[k]:.2f}" for k in ("x_m", "y_m", "z_m"))
        view.add_row(
            row["pair_id"].split("+")[0],
            row["class"],
            f"{row['score']:.2f}",
            f"{row['range_m']:.3f}",
            f"{row['range_q25_m']:.2f}-{row['range_q75_m']:.2f}",
            xyz,
            str(row["n_keypoints"]),
            row["method"],
        )
    console.print(view)
    dropped = ", ".join(f"{n} {reason.replace('_', ' ')}" for reason, n in sorted(refused.items()))
    console.print(f"objects dropped before triangulation: {dropped or 'none'}")


def nightly(
    drop: Annotated[
        str,
        typer.Argument(help="The drop: a folder or s3:// prefix that holds nav/ (or nav/ itself)."),
    ],
    store: Annotated[
        str, typer.Option("--store", help="The artifact store: a folder or s3://bucket/prefix.")
    ],
    pair_window_s: Annotated[
        float, typer.Option(help="Longest left-to-right delay of a stereo pair, seconds.")
    ] = 120.0,
    detector: Annotated[
        Path | None, typer.Option(help="A detector ONNX model (default: the shipped one).")
    ] = None,
) -> None:
    """Run the nightly flow on a drop: ingest (products, pairs, quarantine), enhance, detect,
    match and triangulate (each object's distance)."""
    try:
        result = run_nightly(drop, store, pair_window_s, str(detector) if detector else None)
    except Exception as err:  # noqa: BLE001 - whatever failed the run, say what and exit non-zero
        console.print(f"[red]nightly run failed:[/red] {type(err).__name__}: {err}")
        raise typer.Exit(1) from None
    print_summary(result, store)


def demo(
    out: Annotated[
        Path, typer.Option("--out", help="Where to put the demo drop and store.")
    ] = Path("rover-vision-demo"),
    seed: Annotated[int, typer.Option(help="Seed of the generated drop.")] = 0,
) -> None:
    """Generate a small synthetic drop and run the nightly flow on it."""
    from synth.generate import SynthOptions, generate

    drop, store = out / "drop", out / "store"
    if not (drop / "nav" / "bundle.xml").exists():
        with console.status("rendering a synthetic drop (1 site, 3 stereo pairs)"):
            generate(drop, SynthOptions(sites=1, frames=3, seed=seed, preview=True))
    console.print(
        f"drop:  {drop / 'nav'}  (truth in {drop / 'truth'}, preview {drop / 'preview.png'})"
    )
    try:
        result = run_nightly(str(drop), str(store), 120.0)
    except Exception as err:  # noqa: BLE001 - as in nightly
        console.print(f"[red]nightly run failed:[/red] {type(err).__name__}: {err}")
        raise typer.Exit(1) from None
    print_summary(result, str(store))
    print_detections(result, str(store))
    print_objects(result, str(store))
    console.print(f"inspect: rover-vision store catalog {store}")
