"""`rover-vision eval-detector`: score a detector model on labelled real or synthetic images."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Annotated

import typer
from rich.console import Console
from rich.table import Table

console = Console()

# the four scores of every evaluation JSON, by key, with the names they are printed under
SCORE_NAMES = {
    "map50": "mAP50",
    "map50_95": "mAP50-95",
    "precision": "precision",
    "recall": "recall",
}


def score_cell(value: float | None) -> str:
    """A score to three places; "-" where there is none (NaN, or null from a JSON)."""
    return "-" if value is None or math.isnan(value) else f"{value:.3f}"


def print_scores(scores: dict, title: str) -> None:
    table = Table(title=title)
    for column in ("class", "boxes", *SCORE_NAMES.values()):
        table.add_column(column, justify="left" if column == "class" else "right")
    for name, four in scores["per_class"].items():
        table.add_row(
            name,
            str(scores["n_truth"][name]),
            *(score_cell(four[k]) for k in SCORE_NAMES),
        )
    table.add_row(
        "all",
        str(sum(scores["n_truth"].values())),
        *(score_cell(scores[k]) for k in SCORE_NAMES),
    )
    console.print(table)
    if "by_size" in scores:
        print_size_bands(scores)
    console.print(
        f"precision and recall at score >= {scores['score_threshold']}; "
        f"model sha256 {scores['model_sha256'][:16]}..."
    )


def print_size_bands(scores: dict) -> None:
    """mAP50 by box area at the model input, the bands of scores['size_bands_px2']."""
    table = Table(title="mAP50 by size (box area at the model input)")
    classes = list(scores["per_class"])
    for column in ("size", "px^2", "boxes", "all", *classes):
        table.add_column(column, justify="left" if column == "size" else "right")
    for band, entry in scores["by_size"].items():
        lo, hi = scores["size_bands_px2"][band]
        table.add_row(
            band,
            f"{lo:g}-{hi:g}" if hi is not None else f">= {lo:g}",
            str(entry["n_truth"]),
            score_cell(entry["map50"]),
            *(score_cell(entry["per_class"][c]["map50"]) for c in classes),
        )
    console.print(table)


def eval_detector(
    json_out: Annotated[Path, typer.Option("--json", help="Where to write the scores (JSON).")],
    model: Annotated[
        Path | None, typer.Option(help="The detector ONNX model (default: the shipped one).")
    ] = None,
    coco: Annotated[
        Path | None,
        typer.Option(help="A COCO split folder (_annotations.coco.json beside its images)."),
    ] = None,
    synth: Annotated[
        list[Path] | None,
        typer.Option(help="A `rover-vision synth` output folder (its held-out sites); repeatable."),
    ] = None,
    split: Annotated[str, typer.Option(help="Which split of --synth to score.")] = "test",
    overlay: Annotated[
        Path | None, typer.Option(help="Write each image with true and predicted boxes here.")
    ] = None,
    score_threshold: Annotated[
        float, typer.Option(help="Operating threshold for precision, recall and overlays.")
    ] = 0.25,
    iou: Annotated[
        float | None, typer.Option(help="Class-wise NMS overlap (default: the pipeline's).")
    ] = None,
    threads: Annotated[int, typer.Option(help="onnxruntime threads.")] = 2,
) -> None:
    """Score a detector: mAP50, mAP50-95, precision and recall, overall and per class."""
    from rovervision.detect import NMS_IOU
    from rovervision.shipped import DETECTOR, shipped_model
    from training.eval_detector import coco_images, evaluate_model, json_safe, synth_images

    if (coco is None) == (not synth):
        console.print("[red]error:[/red] give exactly one of --coco DIR and --synth DIR")
        raise typer.Exit(2)
    try:
        model_path = model or shipped_model(DETECTOR)
        images = coco_images(coco) if coco else [i for d in synth for i in synth_images(d, split)]
        with console.status(f"detecting in {len(images)} images"):
            scores = evaluate_model(
                model_path,
                images,
                score_threshold=score_threshold,
                iou_threshold=NMS_IOU if iou is None else iou,
                threads=threads,
                overlay=overlay,
            )
    except (OSError, ValueError) as err:  # a missing or unwritable file, bad input
        console.print(f"[red]error:[/red] {err}")
        raise typer.Exit(2) from None
    data = str(coco) if coco else " + ".join(map(str, synth))
    scores = {**scores, "model": model_path.name, "data": data, "split": split}
    json_out.parent.mkdir(parents=True, exist_ok=True)
    json_out.write_text(json.dumps(json_safe(scores), indent=2, allow_nan=False) + "\n")
    print_scores(scores, f"{model_path.name} on {data}")
    console.print(f"scores: {json_out}" + (f"  overlays: {overlay}" if overlay else ""))
