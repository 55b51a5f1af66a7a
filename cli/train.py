"""`rover-vision train-detector`: train YOLO11n on a YOLO dataset and export it to ONNX."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer
from rich.console import Console

console = Console()


def train_detector(
    data: Annotated[
        Path, typer.Option(help="A YOLO data.yaml (synthetic export, converted Chang'e, or both).")
    ],
    out: Annotated[Path, typer.Option(help="Folder for the run, its weights and the ONNX export.")],
    epochs: Annotated[int, typer.Option(help="Most epochs (early stopping may end sooner).")] = 100,
    hours: Annotated[float | None, typer.Option(help="Stop after this much training time.")] = None,
    imgsz: Annotated[int, typer.Option(help="Input size.")] = 480,
    batch: Annotated[int, typer.Option(help="Batch size.")] = 16,
    resume: Annotated[Path | None, typer.Option(help="A last.pt to go on from.")] = None,
) -> None:
    """Train the detector from scratch (no pretrained weights), offline, on every core."""
    from tasks.train_detector import DetectorTrainConfig, train

    if not data.is_file():
        console.print(f"[red]error:[/red] {data}: no such data.yaml")
        raise typer.Exit(2)
    conf = DetectorTrainConfig(
        epochs=epochs,
        hours=hours,
        imgsz=imgsz,
        batch=batch,
        resume_from=str(resume) if resume else None,
    )
    with console.status(f"training YOLO11n on {data} (see {out}/run)"):
        try:
            result = train(conf, data, out)
        except RuntimeError as err:
            console.print(f"[red]error:[/red] {err}")
            raise typer.Exit(1) from None
    console.print(f"weights: {result.weights}\nonnx:    {result.onnx}")
    for name, value in sorted(result.metrics.items()):
        console.print(f"  {name}: {value:.4f}")


def convert_coco(
    coco: Annotated[
        Path, typer.Option(help="A COCO export with train/, valid/ and test/ folders.")
    ],
    out: Annotated[Path, typer.Option(help="Where to write the grey YOLO dataset.")],
) -> None:
    """Convert labelled lunar images (COCO) into a grey YOLO dataset with the detector's classes."""
    from tasks.detector_dataset import DROPPED, convert_coco

    try:
        report = convert_coco(coco, out)
    except (FileNotFoundError, ValueError) as err:
        console.print(f"[red]error:[/red] {err}")
        raise typer.Exit(2) from None
    for split, count in report.images.items():
        boxes = ", ".join(f"{n} {c}" for c, n in report.boxes.get(split, {}).items())
        console.print(f"{split}: {count} images; {boxes}")
    console.print(f"dropped: {report.dropped} ({', '.join(DROPPED)} are areas, not objects)")
    console.print(f"data: {out / 'data.yaml'}")
